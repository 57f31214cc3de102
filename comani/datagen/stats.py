"""Generation statistics: ``<name>.stats.json`` next to every generated dataset.

Counts come from the demo part files themselves (each part records how many attempts its slot
took), so the numbers survive a crash and a resume exactly as the demos do.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


def stats_path(dataset_path: str | os.PathLike) -> Path:
    """``datasets/mod.hdf5`` -> ``datasets/mod.stats.json``."""
    path = Path(dataset_path)
    return path.with_name(f"{path.stem}.stats.json")


@dataclass
class TaskStats:
    """Attempts and successes of one task."""

    suite: str
    paper_index: int
    code_id: int
    instruction: str
    attempts: int = 0
    successes: int = 0
    #: worker-seconds spent on this task's attempts (kept and failed)
    seconds: float = 0.0
    #: seconds by phase (physics, observation, points, rendering, ...), summed over attempts
    timing: dict[str, float] = field(default_factory=dict)
    failures: dict[str, int] = field(default_factory=dict)

    @property
    def success_rate(self) -> float:
        return self.successes / self.attempts if self.attempts else 0.0

    def add(self, attempts: int, successes: int, seconds: float,
            timing: Mapping[str, float] | None = None,
            failures: Mapping[str, int] | None = None) -> None:
        self.attempts += attempts
        self.successes += successes
        self.seconds += seconds
        for key, value in (timing or {}).items():
            self.timing[key] = self.timing.get(key, 0.0) + float(value)
        for key, value in (failures or {}).items():
            self.failures[key] = self.failures.get(key, 0) + int(value)

    def to_dict(self) -> dict[str, Any]:
        return {
            "suite": self.suite, "paper_index": self.paper_index, "code_id": self.code_id,
            "instruction": self.instruction, "attempts": self.attempts,
            "successes": self.successes, "generation_success_rate": round(self.success_rate, 4),
            "worker_seconds": round(self.seconds, 2),
            "demos_per_worker_minute": round(60.0 * self.successes / self.seconds, 3)
            if self.seconds else None,
            "timing_seconds": {k: round(v, 2) for k, v in sorted(self.timing.items())},
            "failure_reasons": dict(sorted(self.failures.items())),
        }


def build_stats(tasks: Iterable[TaskStats], *, wall_seconds: float, workers: int,
                run_successes: int, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The stats document; demos/min is measured on this run's wall clock (new demos only)."""
    rows = list(tasks)
    attempts = sum(t.attempts for t in rows)
    successes = sum(t.successes for t in rows)
    out: dict[str, Any] = {
        "tasks": [t.to_dict() for t in rows],
        "attempts": attempts,
        "successes": successes,
        "generation_success_rate": round(successes / attempts, 4) if attempts else None,
        "worker_seconds": round(sum(t.seconds for t in rows), 2),
        "last_run": {
            "wall_seconds": round(wall_seconds, 2),
            "workers": workers,
            "new_demos": run_successes,
            "demos_per_minute": round(60.0 * run_successes / wall_seconds, 3)
            if wall_seconds > 0 else None,
        },
    }
    out.update(extra or {})
    return out


def write_stats(dataset_path: str | os.PathLike, stats: Mapping[str, Any]) -> Path:
    """Write atomically (a crash never leaves half a JSON file)."""
    path = stats_path(dataset_path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(stats, indent=2) + "\n")
    os.replace(tmp, path)
    return path
