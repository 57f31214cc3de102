"""Action-consistency checkers: was the goal reached *by the instructed action*?

CoMani-Act pairs put and sweep on the same object, target and goal, so the final state alone
cannot tell them apart; ACSR also requires the trajectory to show what the action physically is:
a put carries (lifted, held between the fingers, mostly off its support), a sweep pushes (in
contact with its support and the gripper, not held), a rotation turns the instructed way in place
(the twist since the start, unwrapped step by step). These are pure
functions of a recorded ``list[WorldState]`` and the collision geometry.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from comani.checkers.predicates import (
    GRIPPER,
    Verdict,
    goal_satisfied,
    integrated_yaw,
    non_finite,
    tilt,
)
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
            if patient.value in (a, b) and GRIPPER not in (a, b) and "robot" not in (a, b)}


def _horizontal(a: WorldState, b: WorldState, patient: Entity) -> float:
    return float(np.linalg.norm(b.poses[patient].pos[:2] - a.poses[patient].pos[:2]))


@dataclass(frozen=True)
class _Path:
    """The patient's horizontal path, step by step, with what it touched on each step (a step
    counts as touching when either of its two states shows the contact)."""

    xy: np.ndarray  # (n, 2) horizontal position per state
    length: np.ndarray  # (n-1,) horizontal distance covered per step
    on_support: np.ndarray  # (n-1,) bool: touching an initial support
    held: np.ndarray  # (n-1,) bool: between the fingers, fingers apart
    pushed: np.ndarray  # (n-1,) bool: touching the fingers or another robot link

    @property
    def total(self) -> float:
        return float(self.length.sum())

    def share(self, mask: np.ndarray) -> float:
        """Share of the path covered on the steps in ``mask`` (0 for a path of length 0)."""
        total = self.total
        return float(self.length[mask].sum()) / total if total > 0 else 0.0

    def covered(self, mask: np.ndarray) -> float:
        return float(self.length[mask].sum())

    def net(self, mask: np.ndarray) -> float:
        """Net horizontal displacement summed over the maximal runs of steps in ``mask``
        (back-and-forth jitter within a run cancels)."""
        total, k = 0.0, 0
        while k < mask.size:
            if not mask[k]:
                k += 1
                continue
            end = k
            while end < mask.size and mask[end]:
                end += 1
            total += float(np.linalg.norm(self.xy[end] - self.xy[k]))
            k = end
        return total


def _held(trajectory: Sequence[WorldState], patient: Entity, th: Thresholds) -> np.ndarray:
    """Per state: the patient between the fingers, the fingers apart (a grasp)."""
    return np.array([patient.value in s.pinched and s.gripper_opening >= th.grasp_min_opening
                     for s in trajectory])


def _path(trajectory: Sequence[WorldState], patient: Entity, th: Thresholds) -> _Path:
    supports = _initial_supports(trajectory, patient)
    xy = np.array([s.poses[patient].pos[:2] for s in trajectory])
    length = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    rise = _rise(trajectory, patient)
    on = np.array([abs(r) <= th.support_max_rise or any(s.touching(patient, sup)
                                                        for sup in supports)
                   for s, r in zip(trajectory, rise, strict=True)])
    held = _held(trajectory, patient, th)
    pushed = np.array([s.touched_by_robot(patient) for s in trajectory])

    def either(flags: np.ndarray) -> np.ndarray:
        return flags[:-1] | flags[1:]

    return _Path(xy, length, either(on), either(held), either(pushed))


def put_consistent(trajectory: Sequence[WorldState], patient: Entity,
                   th: Thresholds = THRESHOLDS) -> Verdict:
    """A put carries: lifted clear of its support by ``put_min_lift`` and carried
    ``put_min_carry`` while up; most of its path (``put_min_carried_share``) off the support and
    held between the fingers, little of it (``put_max_slide``) sliding along the support, and
    most of its net displacement (``put_min_held_carry_share``) made lifted in the fingers."""
    rise = _rise(trajectory, patient)
    supports = _initial_supports(trajectory, patient)
    off_support = np.array([not any(s.touching(patient, sup) for sup in supports)
                            for s in trajectory])
    lifted = np.flatnonzero(off_support & (rise >= th.put_min_lift))
    clear_rise = float(rise[off_support].max()) if off_support.any() else 0.0
    path = _path(trajectory, patient, th)
    off = ~path.on_support
    carried_share = path.share(off)
    slide = path.net(path.on_support)
    off_length = path.covered(off)
    held_share = path.covered(off & path.held) / off_length if off_length > 0 else 0.0
    carried = _horizontal(trajectory[lifted[0]], trajectory[lifted[-1]], patient) \
        if lifted.size else 0.0
    # Carried in the fingers: from the first to the last state lifted, off the support *and*
    # held. Net distances, against the net displacement: shaking the object in the air while
    # held adds path, not carry, so it cannot dilute a throw or a push on top of the target.
    held_lifted = np.flatnonzero(off_support & (rise >= th.put_min_lift)
                                 & _held(trajectory, patient, th))
    held_carry = _horizontal(trajectory[held_lifted[0]], trajectory[held_lifted[-1]], patient) \
        if held_lifted.size else 0.0
    displacement = _horizontal(trajectory[0], trajectory[-1], patient)
    held_carry_share = held_carry / displacement if displacement > 0 else 1.0
    values = {"max_rise_off_support": clear_rise, "max_rise": float(rise.max()),
              "carried": carried, "path": path.total, "carried_share": carried_share,
              "slide": slide, "held_share_off_support": held_share, "held_carry": held_carry,
              "displacement": displacement, "held_carry_share": held_carry_share}
    if lifted.size == 0:
        return Verdict(False, f"{patient.phrase} was never lifted clear of its support "
                              f"(rose {clear_rise:.3f} m off it, need {th.put_min_lift}): "
                              "not a put", values)
    if carried < th.put_min_carry:
        return Verdict(False, f"{patient.phrase} was lifted but carried only {carried:.3f} m "
                              f"(need {th.put_min_carry})", values)
    if carried_share < th.put_min_carried_share:
        return Verdict(False, f"only {off_length:.3f} m of the {patient.phrase}'s "
                              f"{path.total:.3f} m path was off its support ({carried_share:.0%}, "
                              f"need {th.put_min_carried_share:.0%}): pushed, not carried",
                       values)
    if slide > th.put_max_slide:
        return Verdict(False, f"{patient.phrase} slid {slide:.3f} m along its support (max "
                              f"{th.put_max_slide}): pushed, not carried", values)
    if held_share < th.put_min_held_share:
        return Verdict(False, f"{patient.phrase} was held between the fingers for only "
                              f"{held_share:.0%} of its {off_length:.3f} m off its support "
                              f"(need {th.put_min_held_share:.0%}): thrown or knocked, not "
                              "carried", values)
    if held_carry_share < th.put_min_held_carry_share:
        return Verdict(False, f"{patient.phrase} was carried in the fingers {held_carry:.3f} m "
                              f"of its {displacement:.3f} m displacement ({held_carry_share:.0%}, "
                              f"need {th.put_min_held_carry_share:.0%}): the rest was thrown or "
                              "pushed, not carried", values)
    return Verdict(True, f"{patient.phrase} lifted {clear_rise:.3f} m and carried "
                         f"{carried:.3f} m", values)


def sweep_consistent(trajectory: Sequence[WorldState], patient: Entity,
                     th: Thresholds = THRESHOLDS) -> Verdict:
    """A sweep pushes the patient along its support: it never rises more than
    ``sweep_max_lift``, makes ``sweep_min_support_share`` of its displacement in contact with
    the support and at most ``sweep_max_held_share`` held between the fingers, is moved in
    contact with the gripper (``sweep_min_pushed_share`` of its path) and ends
    ``sweep_min_push`` from its start."""
    rise = _rise(trajectory, patient)
    pushed = _horizontal(trajectory[0], trajectory[-1], patient)
    path = _path(trajectory, patient, th)
    # Off the support and held are measured as net displacements (each run of such steps from
    # its first state to its last) against the net displacement: back-and-forth pushing on the
    # table adds path, so path shares could be diluted until a carry or a drag fit under them.
    off_support = path.net(~path.on_support)
    held = path.net(path.held)
    support_share = 1.0 - off_support / pushed if pushed > 0 else 1.0
    held_share = held / pushed if pushed > 0 else 0.0
    pushed_share = path.share(path.pushed)
    values = {"max_rise": float(rise.max()), "pushed": pushed, "path": path.total,
              "support_share": support_share, "held_share": held_share,
              "pushed_share": pushed_share, "off_support": off_support, "held": held}
    if support_share < th.sweep_min_support_share:
        return Verdict(False, f"{patient.phrase} was carried {off_support:.3f} m of its "
                              f"{pushed:.3f} m displacement off its support "
                              f"({1 - support_share:.0%}, max "
                              f"{1 - th.sweep_min_support_share:.0%}): not a sweep", values)
    if rise.max() > th.sweep_max_lift:
        step = trajectory[int(rise.argmax())].step
        return Verdict(False, f"{patient.phrase} was lifted {rise.max():.3f} m at step {step} "
                              f"(max {th.sweep_max_lift}): carried, not swept", values)
    if held_share > th.sweep_max_held_share:
        return Verdict(False, f"{patient.phrase} was held between the fingers for "
                              f"{held:.3f} m of its {pushed:.3f} m displacement "
                              f"({held_share:.0%}, max {th.sweep_max_held_share:.0%}): dragged "
                              "in a grasp, not a sweep", values)
    if pushed < th.sweep_min_push:
        return Verdict(False, f"{patient.phrase} was pushed only {pushed:.3f} m "
                              f"(need {th.sweep_min_push})", values)
    if pushed_share < th.sweep_min_pushed_share:
        return Verdict(False, f"only {path.covered(path.pushed):.3f} m of the "
                              f"{patient.phrase}'s {path.total:.3f} m path was in contact with "
                              f"the gripper ({pushed_share:.0%}, need "
                              f"{th.sweep_min_pushed_share:.0%}): not pushed by it", values)
    return Verdict(True, f"{patient.phrase} swept {pushed:.3f} m along the surface", values)


def rotate_consistent(trajectory: Sequence[WorldState], patient: Entity,
                      th: Thresholds = THRESHOLDS) -> Verdict:
    """Turned counter-clockwise ("right") past the threshold, the signed angle integrated step by
    step (no wrap-around); an object must also turn in place: stay down (``rotate_max_lift``),
    upright (``rotate_max_tilt``) and near where it stood (``rotate_max_translation``)."""
    first, last = trajectory[0], trajectory[-1]
    if patient is Entity.STOVE_KNOB:
        turned = float(sum(math.remainder(b.knob_angle - a.knob_angle, 2 * math.pi)
                           for a, b in itertools.pairwise(trajectory)))
        values = {"turned": turned, "final_angle": float(last.knob_angle)}
        if turned < -th.turn_noise:
            return Verdict(False, f"knob turned {turned:+.2f} rad: the wrong way (right = "
                                  "counter-clockwise, positive)", values)
        if turned < th.turn_noise:
            return Verdict(False, f"knob not turned ({turned:+.2f} rad)", values)
        if last.knob_angle < th.knob_min_angle:
            return Verdict(False, f"knob turned right but only to {last.knob_angle:.2f} rad "
                                  f"(need {th.knob_min_angle})", values)
        return Verdict(True, f"knob turned {turned:.2f} rad counter-clockwise", values)
    yaw = integrated_yaw(trajectory, patient)
    rise = _rise(trajectory, patient)
    max_tilt = max(tilt(first.poses[patient], s.poses[patient]) for s in trajectory)
    translation = max(_horizontal(first, s, patient) for s in trajectory)
    values = {"yaw": yaw, "max_rise": float(rise.max()), "max_tilt": max_tilt,
              "max_translation": translation}
    if yaw < -th.turn_noise:
        return Verdict(False, f"{patient.phrase} turned {yaw:+.2f} rad: the wrong way (right = "
                              "counter-clockwise, positive)", values)
    if yaw < th.rotate_min_yaw:
        return Verdict(False, f"{patient.phrase} turned only {yaw:+.2f} rad "
                              f"(need {th.rotate_min_yaw})", values)
    if translation > th.rotate_max_translation:
        return Verdict(False, f"{patient.phrase} was carried {translation:.3f} m while turning "
                              f"(max {th.rotate_max_translation}): not turned in place", values)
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
          geometry: Mapping[Entity, EntityGeometry], th: Thresholds = THRESHOLDS,
          episode_start: WorldState | None = None) -> EpisodeVerdict:
    """Final goal (on the last state, relative to the first) and action consistency.

    ``episode_start``: the episode's first state when that is not the trajectory's first (a
    sequence's later subtask): where the patient stood upright (:func:`goal_satisfied`). A
    trajectory with a NaN or infinite value anywhere is judged a failure of both.
    """
    if not trajectory:
        raise ValueError("cannot judge an empty trajectory: record at least the reset state")
    for state in trajectory:
        broken = non_finite(state)
        if broken:
            failed = Verdict(False, f"{broken} is not finite at step {state.step}: the "
                                    "simulation diverged")
            return EpisodeVerdict(False, failed, failed, f"goal not met: {failed.reason}")
    previous = trajectory[-2] if len(trajectory) > 1 else None
    turned = integrated_yaw(trajectory, subtask.patient) \
        if subtask.action is Action.ROTATE and subtask.patient is not Entity.STOVE_KNOB else None
    goal = goal_satisfied(subtask, trajectory[-1], geometry, initial=trajectory[0],
                          previous=previous, th=th, turned=turned,
                          episode_start=episode_start)
    action = action_consistent(subtask, trajectory, th)
    success = goal.ok and action.ok
    if success:
        reason = f"{goal.reason}; {action.reason}"
    elif not goal.ok:
        reason = f"goal not met: {goal.reason}"
    else:
        reason = f"goal met but not by a {subtask.action.value}: {action.reason}"
    return EpisodeVerdict(success, goal, action, reason)
