"""Why an episode failed, in a few classes a reader can act on.

A success rate says how often; this says what went wrong, from what every record already holds
(the checkers' verdicts and measurements, comani.tasks): whether the policy never moved the
patient (a grasp or reach failure), moved it without the instructed action (a push instead of a
put), reached the goal by another action (counted by SR, rejected by ACSR), or did the action
and missed the relation. ``comani failures RUN`` tabulates them; the reasons are the checkers'
own sentences with their numbers taken out, so that alike failures group together.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

import pandas as pd

#: The classes, in the order tables list them. ``None`` is a success under ACSR.
WRONG_ACTION = "goal met by another action"
UNTOUCHED = "patient never moved"
NOT_LIFTED = "moved, never lifted"
MISSED = "acted, goal missed"
UNDONE = "all steps done, a goal undone later"
NOT_JUDGED = "not judged"
CLASSES = (UNTOUCHED, NOT_LIFTED, MISSED, WRONG_ACTION, UNDONE, NOT_JUDGED)
#: What counts as moving the patient (the checkers' own "patient never moved" margin, and the
#: noise floor of a turn), when a record carries no thresholds of its own.
DEFAULT_MIN_MOVE_M = 0.03
DEFAULT_TURN_NOISE_RAD = 0.05
DEFAULT_PUT_MIN_LIFT_M = 0.03

_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def reason_pattern(reason: str) -> str:
    """A checker's sentence with its numbers replaced by ``#``: "bowl is 0.220 m in front of the
    plate (max 0.08)" and "bowl is 0.398 m ..." are one kind of miss."""
    return _NUMBER.sub("#", reason or "").strip()


def classify_failure(result: Mapping[str, Any]) -> tuple[str | None, str]:
    """``(class, reason)`` of one episode's result: ``(None, "")`` for an ACSR success.

    The episode's first subtask that did not succeed decides (in CoMani-Seq the reason then
    says which step, ``"step 2: ..."``); its checkers' measurements say whether the patient was
    moved at all and, for a put, lifted.
    """
    subtasks: Sequence[Mapping[str, Any]] = result.get("subtasks") or []
    if result.get("success") and result.get("acsr"):
        return None, ""
    thresholds = result.get("thresholds") or {}
    failing = next(((i, s) for i, s in enumerate(subtasks) if not s.get("success")), None)
    if failing is None:  # every step succeeded, yet the episode did not: a goal came undone
        return UNDONE, reason_pattern(str(result.get("reason", "")))
    index, subtask = failing
    step = f"step {index + 1}: " if len(subtasks) > 1 else ""
    goal = subtask.get("goal") or {}
    action = subtask.get("action") or {}
    if not goal and not action:
        return NOT_JUDGED, step + reason_pattern(str(subtask.get("reason", "")))
    if goal.get("ok"):  # the goal holds, the instructed action was not what reached it
        return WRONG_ACTION, step + reason_pattern(str(action.get("reason", "")))
    values = action.get("values") or {}
    reason = step + reason_pattern(str(goal.get("reason", "")))
    if not _moved(values, thresholds):
        return UNTOUCHED, reason
    lift = thresholds.get("put_min_lift", DEFAULT_PUT_MIN_LIFT_M)
    if "carried" in values and float(values.get("max_rise", 0.0)) < lift:
        return NOT_LIFTED, reason
    return MISSED, reason


def _moved(values: Mapping[str, Any], thresholds: Mapping[str, Any]) -> bool:
    """Did the patient move at all? Puts and sweeps measure its path, rotations its yaw and
    translation, the knob its turn."""
    min_move = float(thresholds.get("patient_min_displacement", DEFAULT_MIN_MOVE_M))
    noise = float(thresholds.get("turn_noise", DEFAULT_TURN_NOISE_RAD))
    if "path" in values:
        return float(values["path"]) >= min_move
    if "turned" in values:
        return abs(float(values["turned"])) >= noise
    if "yaw" in values:
        return (abs(float(values["yaw"])) >= noise
                or float(values.get("max_translation", 0.0)) >= min_move)
    return True  # nothing measured the motion: do not claim it never moved


def failure_counts(episodes: pd.DataFrame) -> pd.DataFrame:
    """Per run and suite, how many episodes ended in each class, by split: columns ``run``,
    ``suite``, ``failure``, ``id``, ``ood``, ``episodes`` (all of the run's in that suite, the
    denominator) and ``share`` of them. Classes that did not occur are left out."""
    rows = []
    for (run, suite), part in episodes.groupby(["run", "suite"], sort=False):
        failed = part[part["failure"].notna()]
        for name in CLASSES:
            hit = failed[failed["failure"] == name]
            if hit.empty:
                continue
            rows.append({"run": run, "suite": suite, "failure": name,
                         "id": int((hit["split"] == "id").sum()),
                         "ood": int((hit["split"] == "ood").sum()),
                         "episodes": len(part), "share": len(hit) / len(part)})
    return pd.DataFrame(rows, columns=["run", "suite", "failure", "id", "ood", "episodes",
                                       "share"])


def top_reasons(episodes: pd.DataFrame, per_class: int = 3) -> pd.DataFrame:
    """The ``per_class`` commonest reasons of each run's failure classes: columns ``run``,
    ``suite``, ``failure``, ``reason``, ``count`` and ``tasks`` (the paper indices it hit)."""
    rows = []
    failed = episodes[episodes["failure"].notna()]
    for (run, suite, name), part in failed.groupby(["run", "suite", "failure"], sort=False):
        for reason, hit in sorted(part.groupby("failure_reason"), key=lambda kv: -len(kv[1])
                                  )[:per_class]:
            rows.append({"run": run, "suite": suite, "failure": name, "reason": reason,
                         "count": len(hit),
                         "tasks": sorted(int(i) for i in hit["paper_index"].unique())})
    return pd.DataFrame(rows, columns=["run", "suite", "failure", "reason", "count", "tasks"])
