"""The rich renderer of :mod:`comani.progress`: library code reports, the CLI draws.

Each command picks its columns (:func:`evaluate_columns`, ...); the bars made by one
:func:`rich_progress` share one live display, started with the first bar and stopped when the
last one closes (generation draws one row per task).
"""

from __future__ import annotations

import time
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


#: Seconds between the plain progress lines written where no terminal shows a live bar.
LINE_INTERVAL_S = 60.0


def rich_progress(columns: Callable[[], tuple[Any, ...]], console: Any | None = None
                  ) -> ProgressFactory:
    """A factory of bars drawn with rich in ``columns`` on ``console`` (default: stdout).

    Where the console is not a terminal (a log file, ``nohup``, CI) a live bar would show
    nothing until the end, so each bar writes a plain line instead, every
    :data:`LINE_INTERVAL_S` seconds and when it completes."""
    from rich.console import Console

    console = console if console is not None else Console()
    if not console.is_terminal:
        return lambda: _LineBar(console)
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


class _LineBar(ProgressBar):
    """A bar as occasional plain lines: done/total, its display fields, elapsed and ETA."""

    def __init__(self, console: Any) -> None:
        self.console = console
        self.total, self.done, self.description, self.fields = 0, 0, "", {}
        self.resumed_at = 0  # steps already done when the bar started (a resumed run)
        self.started = self.last_line = 0.0

    def start(self, total: int, description: str, *, completed: int = 0,
              **fields: Any) -> None:
        self.total, self.done, self.fields = total, completed, dict(fields)
        self.resumed_at = completed
        self.description = description
        self.started = self.last_line = time.monotonic()

    def advance(self, n: int = 1, **fields: Any) -> None:
        self.done += n
        self.fields.update(fields)
        now = time.monotonic()
        if (n and self.done >= self.total) or now - self.last_line >= LINE_INTERVAL_S:
            self.last_line = now
            self._write(now)

    def _write(self, now: float) -> None:
        elapsed = now - self.started
        share = self.done / self.total if self.total else 1.0
        # the rate of this run only: a resumed run's earlier steps took none of its time
        done_here = self.done - self.resumed_at
        eta = (f", ETA {_clock(elapsed * (self.total - self.done) / done_here)}"
               if done_here > 0 and share < 1 else "")
        fields = "".join(f", {key} {value}" for key, value in self.fields.items()
                         if str(value))
        self.console.print(f"{self.description}: {self.done}/{self.total} ({100 * share:.0f}%)"
                           f"{fields}, {_clock(elapsed)} elapsed{eta}", markup=False,
                           highlight=False)

    def close(self) -> None:
        pass


def _clock(seconds: float) -> str:
    minutes, secs = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}"
