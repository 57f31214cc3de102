"""Per-episode definitions, per-task rates and task-weighted means, as in the paper.

Rates are fractions in [0, 1] (tables turn them into percentages) and a mean over tasks weights
every task equally. CoMani-Seq has two SR_3 definitions, kept apart by name:
:func:`sr_k_ordered_prefix` (the first k subtasks completed in order, the paper's stated SR_k)
and :func:`sr_3_final_goals` (every subtask goal holds at the end; what the paper's GraphPoint
SR_3 cells report).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import pandas as pd

from comani.errors import CoManiValueError
from comani.tasks import Split, Suite, Task, suite_tasks

#: Per-task metric columns of :func:`task_metrics`, in display order.
TASK_METRICS = ("sr", "acsr", "sr_2_ordered_prefix", "sr_3_ordered_prefix", "sr_3_final_goals",
                "pr")
#: Which metrics are per-episode booleans (Wilson intervals make sense for these).
BINARY_METRICS = frozenset(TASK_METRICS) - {"pr"}
#: Aggregate columns: atomic suites split ID/OOD; CoMani-Seq groups by OOD subtask count.
ATOMIC_AGGREGATES = ("mean_id", "mean_ood")
SEQ_AGGREGATES = ("all", "ood_0", "ood_1", "ood_2")


# --------------------------------------------------------------------------------------------
# Per-episode definitions
# --------------------------------------------------------------------------------------------


def ordered_prefix_length(completed_steps: Sequence[int | None]) -> int:
    """How many leading subtasks were completed in order.

    Subtask i counts only if it and all before it have a completion step and the steps never go
    backwards, so completing step 3 before step 2 does not count as a 3-step prefix.
    """
    length, last = 0, -math.inf
    for step in completed_steps:
        if step is None or step < last:
            break
        length, last = length + 1, step
    return length


#: How a subtask ended, for :func:`switch_audit`, with what each label means. SS is judged by
#: the three progress outcomes: only "early, acting" is a switch that cut real work short.
SWITCH_OUTCOMES: dict[str, str] = {
    "on time": "progress switch after the subtask's goal held",
    "early, acting": "progress switch before the goal held, the action check already passed "
                     "(e.g. the patient lifted and carried for a put)",
    "early, stalled": "progress switch before the goal held, the action check not passed "
                      "either (for a put: the patient never lifted and carried)",
    "goal (ES)": "environment switch: the goal held",
    "budget": "the subtask's step budget ran out",
    "error": "the policy or the simulator raised",
}


def classify_switches(result: Mapping[str, Any]) -> list[str]:
    """One :data:`SWITCH_OUTCOMES` label per recorded switch event of an episode result."""
    subtasks = result.get("subtasks") or []
    on_time, acting, stalled, goal, budget, error = SWITCH_OUTCOMES
    labels = []
    for event in result.get("switch_events") or []:
        cause, index = event.get("cause"), event.get("subtask")
        sub = subtasks[index] if isinstance(index, int) and index < len(subtasks) else {}
        if cause == "progress":
            done = sub.get("completed_step")
            if done is not None and done <= event.get("step", done):
                labels.append(on_time)
            else:
                labels.append(acting if (sub.get("action") or {}).get("ok") else stalled)
        else:
            labels.append({"goal": goal, "budget": budget}.get(cause, error))
    return labels


def sr_k_ordered_prefix(episodes: pd.DataFrame, k: int) -> pd.Series:
    """Per episode: were subtasks 1..k all completed, in order? (The paper's SR_k.)"""
    return episodes["ordered_prefix"] >= k


def sr_3_final_goals(episodes: pd.DataFrame) -> pd.Series:
    """Per episode: does every subtask goal hold at the end? (The paper's GraphPoint SR_3.)

    It differs from ``sr_k_ordered_prefix(episodes, 3)`` when a later subtask undoes an earlier
    goal (counted by ordered prefix, not here) or when goals end up true out of order.
    """
    return episodes["final_goals"].astype(bool)


def prefix_disagreements(episodes: pd.DataFrame) -> pd.DataFrame:
    """Episodes whose runner-recorded ``ordered_prefix`` differs from their completed steps.

    The runner counts the prefix from the order in which subtasks first completed, this module
    from the steps of subtasks 1..k; they differ only when a later subtask's goal first held
    between two earlier completions. Tables report the count so the two never disagree silently.
    """
    recorded = episodes["recorded_prefix"]
    mask = recorded.notna() & (recorded != episodes["ordered_prefix"])
    return episodes[mask]


def progress(episodes: pd.DataFrame) -> pd.Series:
    """Per episode: fraction of the ordered subtask prefix completed (PR averages this)."""
    return episodes["ordered_prefix"] / episodes["n_subtasks"]


# --------------------------------------------------------------------------------------------
# Per-task rates and means over tasks
# --------------------------------------------------------------------------------------------


def task_metrics(episodes: pd.DataFrame) -> pd.DataFrame:
    """One row per (run, suite, task): episodes, errors and every rate in :data:`TASK_METRICS`.

    SR_k and PR are only defined for sequences; they are NaN for atomic tasks.
    """
    per_episode = episodes.assign(
        sr=episodes["success"].astype(float),
        acsr=episodes["acsr"].astype(float),
        sr_2_ordered_prefix=sr_k_ordered_prefix(episodes, 2).astype(float),
        sr_3_ordered_prefix=sr_k_ordered_prefix(episodes, 3).astype(float),
        sr_3_final_goals=sr_3_final_goals(episodes).astype(float),
        pr=progress(episodes),
        errors=episodes["error"].notna() & (episodes["error"].astype(str) != ""),
    )
    keys = ["run", "suite", "paper_index"]
    table = per_episode.groupby(keys, sort=False).agg(
        code_id=("code_id", "first"),
        task=("task", "first"),
        split=("split", "first"),
        ood_count=("ood_count", "first"),
        episodes=("success", "size"),
        errors=("errors", "sum"),
        **{m: (m, "mean") for m in TASK_METRICS},
    ).reset_index()
    atomic = table["suite"] != Suite.SEQ.value
    seq_only = ["sr_2_ordered_prefix", "sr_3_ordered_prefix", "sr_3_final_goals", "pr"]
    table.loc[atomic, seq_only] = math.nan
    return table.sort_values([*keys[:2], "paper_index"], kind="stable", ignore_index=True)


def aggregate_groups(suite: Suite) -> dict[str, tuple[Task, ...]]:
    """Aggregate name -> the tasks it averages, from the registry (never from the records)."""
    tasks = suite_tasks(suite)
    if suite is Suite.SEQ:
        groups = {"all": tasks}
        groups.update({f"ood_{k}": tuple(t for t in tasks if t.ood_count == k) for k in range(3)})
        return groups
    return {f"mean_{s.value}": tuple(t for t in tasks if t.split is s) for s in Split}


def aggregate_means(task_table: pd.DataFrame, metric: str) -> pd.DataFrame:
    """Task-weighted means per run: ID/OOD for Mod/Act; All and 0/1/2-OOD groups for Seq.

    Columns: run, suite, aggregate, value, tasks (present), expected (in the group). A mean over
    fewer tasks than ``expected`` is partial; tables mark it.
    """
    if metric not in TASK_METRICS:
        raise CoManiValueError(
            f"unknown metric {metric!r}; choose one of: {', '.join(TASK_METRICS)}"
        )
    rows = []
    for (run, suite_name), table in task_table.groupby(["run", "suite"], sort=False):
        for name, tasks in aggregate_groups(Suite(suite_name)).items():
            wanted = {t.paper_index.value for t in tasks}
            values = table[table["paper_index"].isin(wanted)][metric].dropna()
            rows.append({
                "run": run, "suite": suite_name, "aggregate": name,
                "value": values.mean() if len(values) else math.nan,
                "tasks": len(values), "expected": len(wanted),
            })
    return pd.DataFrame(rows, columns=["run", "suite", "aggregate", "value", "tasks", "expected"])


def aggregate_names(suite: Suite | str) -> tuple[str, ...]:
    return SEQ_AGGREGATES if Suite.parse(suite) is Suite.SEQ else ATOMIC_AGGREGATES


def switch_audit(episodes: pd.DataFrame) -> pd.DataFrame:
    """Per run: how many subtasks ended each way (:data:`SWITCH_OUTCOMES`), for the sequence
    episodes - answers whether self-switching lost episodes by advancing too early."""
    part = episodes[episodes["suite"] == Suite.SEQ.value]
    rows = []
    for run, group in part.groupby("run", sort=False):
        labels = [label for labels in group["switches"] for label in labels]
        counts = {outcome: labels.count(outcome) for outcome in SWITCH_OUTCOMES}
        rows.append({"run": run, "episodes": len(group), **counts})
    return pd.DataFrame(rows, columns=["run", "episodes", *SWITCH_OUTCOMES])
