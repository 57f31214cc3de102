"""Progress that library code reports and the front end draws.

Generation, evaluation and training report through a :class:`ProgressBar`: ``start(total,
description)``, ``advance(n, **fields)`` (``fields`` are display strings such as a rate or a
success rate), ``close()``. They never import a terminal library; the CLI passes a renderer
(``cli/progress.py`` draws them with rich), or installs one for code that has no argument for it
(:func:`use_progress`). Without one, nothing is drawn.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class ProgressBar(Protocol):
    """One bar (one row of a display): a count towards a total, with named display fields."""

    def start(self, total: int, description: str, *, completed: int = 0,
              **fields: Any) -> None: ...

    def advance(self, n: int = 1, **fields: Any) -> None:
        """Count ``n`` more done (0: only update ``fields``)."""

    def close(self) -> None: ...


#: Makes a new bar per call: evaluate and train use one, generate one per task.
ProgressFactory = Callable[[], ProgressBar]


class NoProgress:
    """A bar that draws nothing (library calls, tests, ``--no-progress``)."""

    def start(self, total: int, description: str, *, completed: int = 0,
              **fields: Any) -> None:
        pass

    def advance(self, n: int = 1, **fields: Any) -> None:
        pass

    def close(self) -> None:
        pass


_installed: ProgressFactory = NoProgress


def installed_progress() -> ProgressFactory:
    """The renderer :func:`use_progress` installed (by default one that draws nothing)."""
    return _installed


@contextmanager
def use_progress(factory: ProgressFactory | None) -> Iterator[None]:
    """Draw the progress of library calls made inside the block with ``factory`` (a CLI command
    wraps its work in this when the call chain has no progress argument, e.g. training)."""
    global _installed
    before = _installed
    _installed = factory or NoProgress
    try:
        yield
    finally:
        _installed = before


def resolve_progress(progress: bool | ProgressFactory | None) -> ProgressFactory | None:
    """A ``progress=`` argument of a convenience function as a factory: False draws nothing,
    True or None use the installed renderer (returned as None), a factory is itself."""
    if progress is False:
        return NoProgress
    return None if progress is True else progress


@contextmanager
def progress_bar(factory: ProgressFactory | None, total: int, description: str, *,
                 completed: int = 0, **fields: Any) -> Iterator[ProgressBar]:
    """A started bar from ``factory`` (None: the installed renderer), closed on exit."""
    bar = (factory or installed_progress())()
    bar.start(total, description, completed=completed, **fields)
    try:
        yield bar
    finally:
        bar.close()
