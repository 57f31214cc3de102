"""What a failed episode achieved instead: the goals of the instructions next to its own.

The benchmark's question is whether a policy follows the instruction or a visual shortcut. A
failed "Put the bowl to the right of the stove." that ended with the bowl *on* the stove did
what it saw done with that pair, not what it was told. For every failed put or sweep this
re-judges the record's final state (``result["final_world"]``, against the run's initial state
from its scene set) by the goals of its neighbours: the **other modifier** with the same patient
and target, the same modifier with **another target**, and **another patient** moved there (the
wrong object; with the initial state, an object that did not move meets no placement goal).
It uses the run's own predicates (``comani.checkers.goal_satisfied``, with the packaged
collision boxes, ``comani.sim.geometry_data``) but not what needs the trajectory (at rest, the
action's consistency), so it says where things ended, not how they got there.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import pandas as pd

from comani.tasks import Action, Entity, Modifier, Subtask, Suite, all_tasks, get_task
from comani.tasks.ids import CodeId
from comani.tasks.leakage import Graph

OTHER_MODIFIER = "other modifier"
OTHER_TARGET = "other target"
OTHER_PATIENT = "other patient"
NEITHER = "none of them"
KINDS = (OTHER_MODIFIER, OTHER_TARGET, OTHER_PATIENT, NEITHER)

#: Every entity some CoMani task places things on or beside, and every one it moves there.
TARGETS = tuple(sorted({s.target for t in all_tasks() for s in t.subtasks if s.target},
                       key=lambda e: e.value))
PATIENTS = tuple(sorted({s.patient for t in all_tasks() for s in t.subtasks if s.target},
                        key=lambda e: e.value))


def neighbours(subtask: Subtask) -> list[tuple[str, Subtask]]:
    """The instructions next to ``subtask``'s: (kind, subtask) for the other modifier with its
    patient and target, its modifier with each other target, and each other patient with its
    modifier and target (the wrong object moved there). None for a rotate."""
    if subtask.action is Action.ROTATE or subtask.target is None:
        return []
    out = [(OTHER_MODIFIER, Subtask(subtask.action, modifier, subtask.patient, subtask.target,
                                    instruction=""))
           for modifier in Modifier if modifier is not subtask.modifier]
    out += [(OTHER_TARGET, Subtask(subtask.action, subtask.modifier, subtask.patient, target,
                                   instruction=""))
            for target in TARGETS if target not in (subtask.target, subtask.patient)]
    out += [(OTHER_PATIENT, Subtask(subtask.action, subtask.modifier, patient, subtask.target,
                                    instruction=""))
            for patient in PATIENTS if patient not in (subtask.target, subtask.patient)]
    return out


def achieved_instead(subtask: Subtask, final_world: Mapping[str, Any],
                     initial_poses: Mapping[Entity, Any] | None = None) -> list[tuple[str, str]]:
    """(kind, graph) of every neighbour whose goal ``final_world`` (a record's) satisfies."""
    from comani.checkers import goal_satisfied
    from comani.sim.geometry_data import load_geometry
    from comani.sim.state import WorldState

    end = WorldState.from_dict(dict(final_world))
    start = None
    if initial_poses is not None:  # where the run started: placement goals check against it
        start = WorldState(step=0, poses=dict(initial_poses), knob_angle=end.knob_angle,
                           eef=end.eef, gripper_opening=end.gripper_opening)
    geometry = load_geometry()
    return [(kind, str(Graph.of(other))) for kind, other in neighbours(subtask)
            if goal_satisfied(other, end, geometry, initial=start).ok]


def instead_rows(episodes: pd.DataFrame) -> pd.DataFrame:
    """One row per failed atomic put or sweep of ``episodes`` (:func:`comani.metrics.load_runs`):
    run, suite, split, task and which neighbours' goals its final state met (``kind``: the
    first of :data:`KINDS` it met; ``met``: every neighbour met, "; "-joined)."""
    from comani.sim.scene_sets import SceneFileError, load_scene_set

    columns = ["run", "suite", "split", "paper_index", "task", "kind", "met"]
    if episodes.empty or "final_world" not in episodes:
        return pd.DataFrame(columns=columns)
    failed = episodes[~episodes["success"].astype(bool) & episodes["error"].isna()
                      & episodes["final_world"].notna()]
    shipped: dict[Suite, tuple[Any, str] | None] = {}  # each suite's scene set and its digest

    def initial_poses(suite: Suite, scenes: Any, init_index: int) -> Mapping[Entity, Any] | None:
        """The run's initial state, when it started from the shipped scene set."""
        if suite not in shipped:
            try:
                found = load_scene_set(suite)
                shipped[suite] = (found, found.digest())
            except SceneFileError:
                shipped[suite] = None
        known = shipped[suite]
        if known is None or scenes != known[1] or not 0 <= init_index < len(known[0]):
            return None
        return known[0].state(init_index).poses

    rows = []
    for _, episode in failed.iterrows():
        suite = Suite(episode["suite"])
        task = get_task(suite, CodeId(suite, int(episode["code_id"])))
        if task.is_sequence or task.subtasks[0].target is None:  # a rotate has no neighbours
            continue
        initial = initial_poses(suite, episode.get("scenes"), int(episode["init_index"]))
        met = achieved_instead(task.subtasks[0], episode["final_world"], initial)
        kinds = {kind for kind, _ in met}
        rows.append({"run": episode["run"], "suite": task.suite.value,
                     "split": task.split.value, "paper_index": task.paper_index.value,
                     "task": str(Graph.of(task.subtasks[0])),
                     "kind": next((k for k in KINDS if k in kinds), NEITHER),
                     "met": "; ".join(graph for _, graph in met)})
    return pd.DataFrame(rows, columns=columns)


def instead_counts(rows: pd.DataFrame) -> pd.DataFrame:
    """Failed puts and sweeps per run, suite and kind (:data:`KINDS`), ID and OOD apart."""
    counts = (rows.assign(n=1).pivot_table(index=["run", "suite", "kind"], columns="split",
                                           values="n", aggfunc="sum", fill_value=0)
              .reindex(columns=["id", "ood"], fill_value=0).reset_index())
    order = {kind: i for i, kind in enumerate(KINDS)}
    return counts.sort_values(["run", "suite", "kind"], key=lambda c: c.map(order)
                              if c.name == "kind" else c, kind="stable").reset_index(drop=True)
