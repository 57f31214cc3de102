"""Typed task identifiers.

The paper numbers tasks in Table I (the *paper index*); the original code and its result files use
a different *code/evaluation ID*. Mixing the two silently corrupts a results table, so neither is
ever a bare ``int``: both carry their suite and their kind, compare unequal to each other and to
plain integers, and print with their kind (``mod:3``, ``mod code:5``).
"""

from __future__ import annotations

from dataclasses import dataclass

from comani.tasks.vocabulary import Suite


@dataclass(frozen=True, order=True)
class PaperIndex:
    """A task's index in the paper's Table I: what users read and type."""

    suite: Suite
    value: int

    def __post_init__(self) -> None:
        _check(self.suite, self.value)

    def __str__(self) -> str:
        return f"{self.suite.value}:{self.value}"

    def __index__(self) -> int:
        raise TypeError("PaperIndex is not an int; use .value where a number is really meant")


@dataclass(frozen=True, order=True)
class CodeId:
    """A task's code/evaluation ID (the original implementation's numbering)."""

    suite: Suite
    value: int

    def __post_init__(self) -> None:
        _check(self.suite, self.value)

    def __str__(self) -> str:
        return f"{self.suite.value} code:{self.value}"

    def __index__(self) -> int:
        raise TypeError("CodeId is not an int; use .value where a number is really meant")


def _check(suite: Suite, value: int) -> None:
    if not isinstance(suite, Suite):
        raise TypeError(f"suite must be a Suite, got {suite!r}")
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"task number must be an int, got {value!r}")
