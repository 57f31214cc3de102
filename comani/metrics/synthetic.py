"""Synthetic runs with exact rates, for tests, docs and demos.

Records are built with the record's own constructor (:meth:`EpisodeRecord.for_task`) and written
with its writer, so a synthetic run has the layout and fields of an evaluated one.
"""

from __future__ import annotations

import json
import random
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from comani.episode_records import EPISODES_FILE, RUN_FILE, EpisodeRecord, write_records
from comani.tasks import Suite, Task, suite_tasks


def synthetic_episode(
    task: Task,
    init_index: int,
    *,
    policy: str = "synthetic",
    switch: str = "es",
    variant: str | None = None,
    completed_steps: Sequence[int | None] | None = None,
    goals_at_end: Sequence[bool] | None = None,
    success: bool | None = None,
    acsr: bool | None = None,
) -> EpisodeRecord:
    """One episode's record; by default a clean success of every subtask."""
    count = len(task.subtasks)
    steps = list(completed_steps) if completed_steps is not None else [
        100 * (i + 1) for i in range(count)
    ]
    goals = list(goals_at_end) if goals_at_end is not None else [s is not None for s in steps]
    final = all(goals) if success is None else success
    result = {
        "success": final,
        "acsr": final if acsr is None else acsr,
        "subtasks": [
            {"completed_step": s, "goal_at_end": g} for s, g in zip(steps, goals, strict=True)
        ],
        "error": None,
        "steps": max((s for s in steps if s is not None), default=0) + 10,
        "wall_time": 1.0,
    }
    return EpisodeRecord.for_task(task, init_index, policy=policy, switch=switch,
                                  variant=variant, result=result, wall_time=1.0)


def synthetic_run(
    suite: Suite | str,
    rates: float | Mapping[int, float],
    *,
    episodes_per_task: int = 10,
    policy: str = "synthetic",
    switch: str = "es",
    variant: str | None = None,
    seed: int = 0,
) -> list[EpisodeRecord]:
    """Records with an exact success rate per task (``rates`` keyed by paper index).

    The first ``round(rate * n)`` initial states of a task succeed; failures of a sequence stop
    after 0, 1 or 2 subtasks in turn. Records come out in code-ID order and shuffled within it
    (with ``seed``), the way a runner iterating over code IDs would write them.
    """
    records = []
    tasks = sorted(suite_tasks(suite), key=lambda t: t.code_id.value)
    for task in tasks:
        rate = rates if isinstance(rates, float | int) else rates.get(task.paper_index.value, 0.0)
        wins = round(rate * episodes_per_task)
        count = len(task.subtasks)
        for init in range(episodes_per_task):
            done = count if init < wins else init % count
            steps = [100 * (i + 1) if i < done else None for i in range(count)]
            records.append(synthetic_episode(task, init, policy=policy, switch=switch,
                                             variant=variant, completed_steps=steps))
    random.Random(seed).shuffle(records)
    records.sort(key=lambda r: r.code_id)
    return records


def write_run(run_dir: str | Path, records: Iterable[EpisodeRecord | Mapping[str, Any]],
              config: Mapping[str, Any] | None = None) -> Path:
    """Write ``episodes.jsonl`` (and ``run.json`` if given) the way the runner lays them out.

    ``records`` may hold plain dicts too, for tests that write a deliberately broken record.
    """
    run_dir = Path(run_dir)
    write_records(run_dir / EPISODES_FILE, records)
    if config is not None:
        (run_dir / RUN_FILE).write_text(json.dumps(dict(config), indent=2), "utf-8")
    return run_dir
