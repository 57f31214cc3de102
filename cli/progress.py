"""The rich renderer of :mod:`comani.progress`: library code reports, the CLI draws.

Each command picks its columns (:func:`evaluate_columns`, ...); the bars made by one
:func:`rich_progress` share one live display, started with the first bar and stopped when the
last one closes (generation draws one row per task).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from comani.progress import ProgressBar, ProgressFactory


def _columns(description: str, *fields: str, eta: str = "ETA",
             after: tuple[str, ...] = ()) -> tuple[Any, ...]:
    """The layout every command shares: description, bar, done/total, the command's own
    ``fields`` (rich format strings), elapsed time, ETA, then ``after``."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return (TextColumn(description), BarColumn(), MofNCompleteColumn(),
            *(TextColumn(f) for f in fields), TimeElapsedColumn(), TextColumn(eta),
            TimeRemainingColumn(), *(TextColumn(f) for f in after))


def evaluate_columns() -> tuple[Any, ...]:
    """Episodes, episodes/min, ETA and the running success rate."""
    return _columns("[bold]{task.description}", "{task.fields[rate]}",
                    after=("SR {task.fields[sr]}",))


def generate_columns() -> tuple[Any, ...]:
    """Demos per task, the generation success rate and the attempts so far."""
    return _columns("{task.description}", "gen. success {task.fields[rate]:>4}",
                    "({task.fields[tries]} tries)")


def train_columns() -> tuple[Any, ...]:
    """Steps, the last logged loss and the step rate."""
    return _columns("[bold]{task.description}", "loss {task.fields[loss]}",
                    "{task.fields[rate]}", eta="eta")


def rich_progress(columns: Callable[[], tuple[Any, ...]], console: Any | None = None
                  ) -> ProgressFactory:
    """A factory of bars drawn with rich in ``columns`` on ``console`` (default: stdout)."""
    display = _Display(columns, console)
    return lambda: _RichBar(display)


class _Display:
    """One rich ``Progress`` live display, running while any of its bars is open."""

    def __init__(self, columns: Callable[[], tuple[Any, ...]], console: Any | None) -> None:
        self.columns = columns
        self.console = console
        self.progress: Any = None
        self.open_bars = 0

    def add(self, total: int, description: str, completed: int, fields: dict[str, Any]) -> Any:
        if self.progress is None:
            from rich.progress import Progress

            extra = {} if self.console is None else {"console": self.console}
            self.progress = Progress(*self.columns(), **extra)
            self.progress.start()
        self.open_bars += 1
        return self.progress.add_task(description, total=total, completed=completed, **fields)

    def release(self) -> None:
        self.open_bars -= 1
        if self.open_bars == 0 and self.progress is not None:
            self.progress.stop()
            self.progress = None


class _RichBar(ProgressBar):
    def __init__(self, display: _Display) -> None:
        self.display = display
        self.task: Any = None

    def start(self, total: int, description: str, *, completed: int = 0,
              **fields: Any) -> None:
        self.task = self.display.add(total, description, completed, fields)

    def advance(self, n: int = 1, **fields: Any) -> None:
        if self.task is not None:
            self.display.progress.update(self.task, advance=n, **fields)

    def close(self) -> None:
        if self.task is not None:
            self.task = None
            self.display.release()
