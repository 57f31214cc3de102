"""Action-consistency checkers: was the goal reached *by the instructed action*?

CoMani-Act pairs put and sweep on the same object, target and goal, so the final state alone
cannot tell them apart; ACSR also requires the trajectory to show the action: lifting and carrying
(put), pushing along the support (sweep), turning the instructed way (rotate). These are pure
functions of a recorded ``list[WorldState]`` and the collision geometry.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from comani.checkers.predicates import GRIPPER, Verdict, goal_satisfied, signed_yaw, tilt
from comani.checkers.thresholds import THRESHOLDS, Thresholds
from comani.sim.state import EntityGeometry, WorldState
from comani.tasks.registry import Subtask
from comani.tasks.vocabulary import Action, Entity


@dataclass(frozen=True)
class EpisodeVerdict:
    """The judgement of one (sub)task execution. ``success`` is ACSR's (goal AND action);
    ``sr`` is the plain success rate's (final goal only)."""

    success: bool
    goal: Verdict
    action: Verdict
    reason: str

    @property
    def sr(self) -> bool:
        return self.goal.ok

    def to_dict(self) -> dict[str, object]:
        return {"success": self.success, "sr": self.sr, "reason": self.reason,
                "goal": self.goal.to_dict(), "action": self.action.to_dict()}


def _rise(trajectory: Sequence[WorldState], patient: Entity) -> np.ndarray:
    """Height of the patient above where it started, per step."""
    z0 = trajectory[0].poses[patient].pos[2]
    return np.array([s.poses[patient].pos[2] - z0 for s in trajectory])


def _initial_supports(trajectory: Sequence[WorldState], patient: Entity) -> set[str]:
    """What the patient stood on at the start (the table, or an object in a sequence)."""
    first = trajectory[0]
    return {b if a == patient.value else a for a, b in first.contacts
            if patient.value in (a, b) and GRIPPER not in (a, b)}


def _horizontal(a: WorldState, b: WorldState, patient: Entity) -> float:
    return float(np.linalg.norm(b.poses[patient].pos[:2] - a.poses[patient].pos[:2]))


def put_consistent(trajectory: Sequence[WorldState], patient: Entity,
                   th: Thresholds = THRESHOLDS) -> Verdict:
    """Lifted clear of its support by ``put_min_lift`` and carried ``put_min_carry`` while up."""
    rise = _rise(trajectory, patient)
    supports = _initial_supports(trajectory, patient)
    off_support = np.array([not any(s.touching(patient, sup) for sup in supports)
                            for s in trajectory])
    lifted = np.flatnonzero(off_support & (rise >= th.put_min_lift))
    clear_rise = float(rise[off_support].max()) if off_support.any() else 0.0
    values = {"max_rise_off_support": clear_rise, "max_rise": float(rise.max())}
    if lifted.size == 0:
        return Verdict(False, f"{patient.phrase} was never lifted clear of its support "
                              f"(rose {clear_rise:.3f} m off it, need {th.put_min_lift}): "
                              "not a put", values)
    carried = _horizontal(trajectory[lifted[0]], trajectory[lifted[-1]], patient)
    values["carried"] = carried
    if carried < th.put_min_carry:
        return Verdict(False, f"{patient.phrase} was lifted but carried only {carried:.3f} m "
                              f"(need {th.put_min_carry})", values)
    return Verdict(True, f"{patient.phrase} lifted {clear_rise:.3f} m and carried "
                         f"{carried:.3f} m", values)


def sweep_consistent(trajectory: Sequence[WorldState], patient: Entity,
                     th: Thresholds = THRESHOLDS) -> Verdict:
    """Stayed on the support (never rose more than ``sweep_max_lift``) and was pushed at least
    ``sweep_min_push``."""
    rise = _rise(trajectory, patient)
    pushed = _horizontal(trajectory[0], trajectory[-1], patient)
    values = {"max_rise": float(rise.max()), "pushed": pushed}
    if rise.max() > th.sweep_max_lift:
        step = trajectory[int(rise.argmax())].step
        return Verdict(False, f"{patient.phrase} was lifted {rise.max():.3f} m at step {step} "
                              f"(max {th.sweep_max_lift}): carried, not swept", values)
    if pushed < th.sweep_min_push:
        return Verdict(False, f"{patient.phrase} was pushed only {pushed:.3f} m "
                              f"(need {th.sweep_min_push})", values)
    return Verdict(True, f"{patient.phrase} swept {pushed:.3f} m along the surface", values)


def rotate_consistent(trajectory: Sequence[WorldState], patient: Entity,
                      th: Thresholds = THRESHOLDS) -> Verdict:
    """Turned counter-clockwise ("right") past the threshold; an object must also stay down
    (``rotate_max_lift``) and upright (``rotate_max_tilt``) throughout."""
    first, last = trajectory[0], trajectory[-1]
    if patient is Entity.STOVE_KNOB:
        turned = float(last.knob_angle - first.knob_angle)
        values = {"turned": turned, "final_angle": float(last.knob_angle)}
        if turned <= 0:
            return Verdict(False, f"knob turned {turned:+.2f} rad: the wrong way (right = "
                                  "counter-clockwise, positive)", values)
        if last.knob_angle < th.knob_min_angle:
            return Verdict(False, f"knob turned right but only to {last.knob_angle:.2f} rad "
                                  f"(need {th.knob_min_angle})", values)
        return Verdict(True, f"knob turned {turned:.2f} rad counter-clockwise", values)
    yaw = signed_yaw(first.poses[patient], last.poses[patient])
    rise = _rise(trajectory, patient)
    max_tilt = max(tilt(first.poses[patient], s.poses[patient]) for s in trajectory)
    values = {"yaw": yaw, "max_rise": float(rise.max()), "max_tilt": max_tilt}
    if yaw <= 0:
        return Verdict(False, f"{patient.phrase} turned {yaw:+.2f} rad: the wrong way (right = "
                              "counter-clockwise, positive)", values)
    if yaw < th.rotate_min_yaw:
        return Verdict(False, f"{patient.phrase} turned only {yaw:.2f} rad "
                              f"(need {th.rotate_min_yaw})", values)
    if rise.max() > th.rotate_max_lift:
        return Verdict(False, f"{patient.phrase} was lifted {rise.max():.3f} m while turning "
                              f"(max {th.rotate_max_lift})", values)
    if max_tilt > th.rotate_max_tilt:
        return Verdict(False, f"{patient.phrase} tipped {math.degrees(max_tilt):.1f} deg while "
                              f"turning (max {math.degrees(th.rotate_max_tilt):.0f})", values)
    return Verdict(True, f"{patient.phrase} turned {yaw:.2f} rad counter-clockwise in place",
                   values)


_CHECKERS = {Action.PUT: put_consistent, Action.SWEEP: sweep_consistent,
             Action.ROTATE: rotate_consistent}


def action_consistent(subtask: Subtask, trajectory: Sequence[WorldState],
                      th: Thresholds = THRESHOLDS) -> Verdict:
    """Does the trajectory exhibit the subtask's action type?"""
    if not trajectory:
        raise ValueError("cannot judge an empty trajectory: record at least the reset state")
    return _CHECKERS[subtask.action](trajectory, subtask.patient, th)


def judge(subtask: Subtask, trajectory: Sequence[WorldState],
          geometry: Mapping[Entity, EntityGeometry], th: Thresholds = THRESHOLDS
          ) -> EpisodeVerdict:
    """Final goal (on the last state, relative to the first) and action consistency."""
    if not trajectory:
        raise ValueError("cannot judge an empty trajectory: record at least the reset state")
    previous = trajectory[-2] if len(trajectory) > 1 else None
    goal = goal_satisfied(subtask, trajectory[-1], geometry, initial=trajectory[0],
                          previous=previous, th=th)
    action = action_consistent(subtask, trajectory, th)
    success = goal.ok and action.ok
    if success:
        reason = f"{goal.reason}; {action.reason}"
    elif not goal.ok:
        reason = f"goal not met: {goal.reason}"
    else:
        reason = f"goal met but not by a {subtask.action.value}: {action.reason}"
    return EpisodeVerdict(success, goal, action, reason)
