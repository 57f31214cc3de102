"""Goal predicates: does one world state satisfy a subtask's goal?

Pure functions of :class:`~comani.sim.state.WorldState` plus the static collision boxes
(:class:`~comani.sim.state.EntityGeometry`), so they run on hand-made states in tests and on stored
episodes without MuJoCo. Every answer is a :class:`Verdict` that says *which* condition failed and
carries the measured numbers, because "failed" alone cannot be debugged from a results table.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from comani.checkers.thresholds import THRESHOLDS, Thresholds
from comani.sim.rotations import quat_to_matrix
from comani.sim.state import TABLE, EntityGeometry, Pose, WorldState
from comani.tasks.registry import Subtask
from comani.tasks.vocabulary import Action, Entity, Modifier

GRIPPER = str(Entity.GRIPPER)


@dataclass(frozen=True)
class Verdict:
    """A judged condition: the outcome, the reason (the failing condition when not ok) and the
    measured values it was decided on."""

    ok: bool
    reason: str
    values: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, object]:
        return {"ok": self.ok, "reason": self.reason,
                "values": {k: round(float(v), 5) for k, v in self.values.items()}}


# ------------------------------------------------------------------------------------------------
# Geometry helpers
# ------------------------------------------------------------------------------------------------

_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])


def box_corners(pose: Pose, geom: EntityGeometry) -> np.ndarray:
    """(8, 3) world corners of an entity's collision box."""
    local = geom.center + _CORNER_SIGNS * geom.half_extents
    return local @ quat_to_matrix(pose.quat).T + pose.pos


def box_center(pose: Pose, geom: EntityGeometry) -> np.ndarray:
    """World position of the collision box's centre (not the body origin, which can be offset)."""
    return quat_to_matrix(pose.quat) @ geom.center + pose.pos


def relative_rotation(initial: Pose, current: Pose) -> np.ndarray:
    """World-frame rotation that takes the initial orientation to the current one."""
    return quat_to_matrix(current.quat) @ quat_to_matrix(initial.quat).T


def signed_yaw(initial: Pose, current: Pose) -> float:
    """Twist of the relative rotation about world +z (swing-twist split), in (-pi, pi]; positive
    is counter-clockwise seen from above. Robust to a small tilt, unlike Euler angles."""
    r = relative_rotation(initial, current)
    yaw = 2.0 * math.atan2(r[1, 0] - r[0, 1], 1.0 + np.trace(r))
    return math.remainder(yaw, 2.0 * math.pi)


def tilt(initial: Pose, current: Pose) -> float:
    """Angle between the body axis that was vertical at the start and world +z now."""
    r = relative_rotation(initial, current)
    return math.acos(float(np.clip(r[2, 2], -1.0, 1.0)))


#: Beyond this tilt from the reference the twist about +z is ill-defined (it flips near a half
#: turn of tilt), so a path that tilted further falls back to the final pose's wrapped twist.
YAW_MAX_DEFINED_TILT = math.pi / 2


class TwistAccumulator:
    """The turn about world +z since a reference pose, unwrapped step by step.

    Each step's twist is taken relative to the *reference* (swing-twist split of the rotation
    from the reference), and consecutive twists are unwrapped, so a large turn never wraps
    (5.6 rad clockwise reads -5.6) and the answer depends only on where the object ended up and
    how many times it went round: wobbling the tilt direction in circles without spinning the
    object reads 0, where summing each step's own twist would accumulate the geometric phase
    (2 pi (1 - cos tilt) per loop).
    """

    def __init__(self, reference: Pose) -> None:
        self.reference = reference
        self._twist = 0.0  # the last step's twist, in (-pi, pi]
        self._unwrapped = 0.0
        self._defined = True

    def update(self, pose: Pose) -> float:
        twist = signed_yaw(self.reference, pose)
        if tilt(self.reference, pose) > YAW_MAX_DEFINED_TILT:
            self._defined = False
        self._unwrapped += math.remainder(twist - self._twist, 2.0 * math.pi)
        self._twist = twist
        return self.value

    @property
    def value(self) -> float:
        return self._unwrapped if self._defined else self._twist


def non_finite(state: WorldState) -> str | None:
    """What in ``state`` is NaN or infinite (a diverged simulation), or None: every rule is a
    comparison, and a comparison with NaN is False, so a NaN pose would pass them all."""
    for entity, pose in state.poses.items():
        if not (np.all(np.isfinite(pose.pos)) and np.all(np.isfinite(pose.quat))):
            return f"the {entity.phrase}'s pose"
    if not (math.isfinite(state.knob_angle) and math.isfinite(state.gripper_opening)
            and np.all(np.isfinite(state.eef.pos))):
        return "the knob angle, gripper opening or gripper pose"
    return None


def _require(geometry: Mapping[Entity, EntityGeometry], state: WorldState, *entities: Entity
             ) -> None:
    for entity in entities:
        if entity not in geometry:
            raise KeyError(f"no collision geometry for {entity.value}; pass env.geometry, "
                           f"which has {sorted(e.value for e in geometry)}")
        if entity not in state.poses:
            raise KeyError(f"world state has no pose for {entity.value}; it has "
                           f"{sorted(e.value for e in state.poses)}")


def rotation_angle(a: Pose, b: Pose) -> float:
    """Angle of the rotation between two orientations (any axis), in [0, pi]."""
    r = relative_rotation(a, b)
    return math.acos(float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)))


def _horizontal_shift(entity: Entity, initial: WorldState, state: WorldState,
                      geometry: Mapping[Entity, EntityGeometry]) -> float:
    """How far the entity's box centre moved horizontally from ``initial`` to ``state``."""
    before = box_center(initial.poses[entity], geometry[entity])
    after = box_center(state.poses[entity], geometry[entity])
    return float(np.linalg.norm(after[:2] - before[:2]))


def _judges_motion(initial: WorldState | None, state: WorldState) -> bool:
    """The rules that compare two moments apply only when there are two: judged at the reference
    state itself (as scene generation does) a goal is only the spatial relation."""
    return initial is not None and initial.step != state.step


def _speeds(entity: Entity, state: WorldState, previous: WorldState | None,
            th: Thresholds) -> tuple[float, float] | None:
    """(linear m/s, angular rad/s) of the entity between the previous and this step."""
    if previous is None or entity not in previous.poses:
        return None
    elapsed = max(state.step - previous.step, 1) * th.control_dt
    before, now = previous.poses[entity], state.poses[entity]
    return (float(np.linalg.norm(now.pos - before.pos)) / elapsed,
            rotation_angle(before, now) / elapsed)


def _referred_as_instructed(patient: Entity, target: Entity, state: WorldState,
                            geometry: Mapping[Entity, EntityGeometry],
                            initial: WorldState | None, th: Thresholds,
                            values: dict[str, float],
                            episode_start: WorldState | None = None) -> str | None:
    """The goal is about the patient, relative to the target where it stood: the target may not
    have been moved there, and the patient must have moved. Given the episode's first state
    when it is not ``initial`` (a sequence's later subtask), the target's shift since then is
    measured too (a value, not yet a rule)."""
    if not _judges_motion(initial, state):
        return None
    assert initial is not None
    if episode_start is not None and episode_start.step != initial.step:
        values["target_shift_since_episode_start"] = _horizontal_shift(
            target, episode_start, state, geometry)
    target_shift = _horizontal_shift(target, initial, state, geometry)
    patient_shift = _horizontal_shift(patient, initial, state, geometry)
    values.update(target_shift=target_shift, patient_shift=patient_shift)
    if target_shift > th.target_max_displacement:
        return (f"the {target.phrase} was moved {target_shift:.3f} m (max "
                f"{th.target_max_displacement}): the goal refers to the {target.phrase} where it "
                "stood")
    if patient_shift < th.patient_min_displacement:
        return (f"{patient.phrase} moved only {patient_shift:.3f} m (need "
                f"{th.patient_min_displacement}): it was not brought there")
    return None


def _released_and_resting(patient: Entity, state: WorldState, previous: WorldState | None,
                          upright: WorldState | None, th: Thresholds,
                          values: dict[str, float]) -> str | None:
    """The shared tail of the placement goals: released, put down upright (given ``upright``,
    a state in which the patient stood upright) and at rest; the failing condition, or None."""
    if state.touched_by_robot(patient):
        return f"{patient.phrase} is still held by (or touching) the gripper"
    if upright is not None and patient in upright.poses:
        tipped = tilt(upright.poses[patient], state.poses[patient])
        values["tilt"] = tipped
        if tipped > th.place_max_tilt:
            return (f"{patient.phrase} is tilted {math.degrees(tipped):.1f} deg (max "
                    f"{math.degrees(th.place_max_tilt):.0f}): not put down upright")
    speeds = _speeds(patient, state, previous, th)
    if speeds is not None:
        speed, spin = speeds
        values.update(speed=speed, angular_speed=spin)
        if speed > th.rest_max_speed:
            return (f"{patient.phrase} is still moving ({speed:.3f} m/s > "
                    f"{th.rest_max_speed} m/s)")
        if spin > th.rest_max_angular_speed:
            return (f"{patient.phrase} is still turning or tipping ({spin:.2f} rad/s > "
                    f"{th.rest_max_angular_speed} rad/s)")
    return None


# ------------------------------------------------------------------------------------------------
# The predicates
# ------------------------------------------------------------------------------------------------

def on(patient: Entity, target: Entity, state: WorldState,
       geometry: Mapping[Entity, EntityGeometry], previous: WorldState | None = None,
       th: Thresholds = THRESHOLDS, initial: WorldState | None = None,
       episode_start: WorldState | None = None) -> Verdict:
    """The patient rests on the target's top surface: above the target (not under it), its
    bottom near the target's top, its centre over the target's top footprint, touching it and
    not the table, released, upright (relative to ``episode_start``, else ``initial``) and at
    rest; and (given ``initial``) brought there, not the target brought to it."""
    _require(geometry, state, patient, target)
    p_pose, t_pose = state.poses[patient], state.poses[target]
    p_geom, t_geom = geometry[patient], geometry[target]
    p_z = box_corners(p_pose, p_geom)[:, 2]
    t_z = box_corners(t_pose, t_geom)[:, 2]
    bottom, top = float(p_z.min()), float(t_z.max())
    centre = box_center(p_pose, p_geom)
    # The patient's centre in the target's body frame, relative to the target box's centre.
    local = quat_to_matrix(t_pose.quat).T @ (centre - t_pose.pos) - t_geom.center
    slack = t_geom.half_extents[:2] - th.on_footprint_inset - np.abs(local[:2])
    values = {"gap": bottom - top, "footprint_slack": float(slack.min()),
              "local_x": float(local[0]), "local_y": float(local[1]),
              "above_target_centre": float(centre[2] - box_center(t_pose, t_geom)[2])}
    gap = values["gap"]
    if gap > th.on_max_gap_above:
        return Verdict(False, f"{patient.phrase} is {gap:.3f} m above the {target.phrase} top "
                              f"(max {th.on_max_gap_above})", values)
    if gap < -th.on_max_sink:
        return Verdict(False, f"{patient.phrase} bottom is {-gap:.3f} m below the "
                              f"{target.phrase} top (max {th.on_max_sink}): beside it, not on it",
                       values)
    if slack.min() < 0:
        return Verdict(False, f"{patient.phrase} centre is {-slack.min():.3f} m outside the "
                              f"{target.phrase} top footprint", values)
    if values["above_target_centre"] < th.on_min_above_target_centre:
        return Verdict(False, f"the {target.phrase} is on the {patient.phrase}, not the other "
                              f"way round ({patient.phrase} centre "
                              f"{values['above_target_centre']:+.3f} m from the "
                              f"{target.phrase}'s, need >= {th.on_min_above_target_centre})",
                       values)
    if not state.touching(patient, target):
        return Verdict(False, f"{patient.phrase} is not in contact with the {target.phrase}",
                       values)
    if state.touching(patient, TABLE):
        return Verdict(False, f"{patient.phrase} touches the table: it does not rest on the "
                              f"{target.phrase}", values)
    failure = (_referred_as_instructed(patient, target, state, geometry, initial, th, values,
                                       episode_start)
               or _released_and_resting(patient, state, previous, episode_start or initial,
                                        th, values))
    if failure:
        return Verdict(False, failure, values)
    return Verdict(True, f"{patient.phrase} rests on the {target.phrase}", values)


def right_of(patient: Entity, target: Entity, state: WorldState,
             geometry: Mapping[Entity, EntityGeometry], previous: WorldState | None = None,
             th: Thresholds = THRESHOLDS, initial: WorldState | None = None,
             episode_start: WorldState | None = None) -> Verdict:
    """The patient rests on the table to the right (-y) of the target: its centre beyond the
    target's right edge by a margin but within a maximum distance, roughly level in x, touching
    the table, released, upright (relative to ``episode_start``, else ``initial``) and at rest;
    and (given ``initial``) brought there, not the target brought to it."""
    _require(geometry, state, patient, target)
    centre = box_center(state.poses[patient], geometry[patient])
    t_corners = box_corners(state.poses[target], geometry[target])
    right_edge = float(t_corners[:, 1].min())  # right = -y: the smallest y of the target
    x_lo, x_hi = float(t_corners[:, 0].min()), float(t_corners[:, 0].max())
    beyond = right_edge - float(centre[1])
    x_out = max(x_lo - float(centre[0]), float(centre[0]) - x_hi, 0.0)
    values = {"beyond_right_edge": beyond, "x_outside_target": x_out}
    if beyond < th.right_min_margin:
        side = "left of" if beyond < 0 else "not far enough right of"
        return Verdict(False, f"{patient.phrase} centre is {side} the {target.phrase}'s right "
                              f"edge ({beyond:+.3f} m, need >= {th.right_min_margin})", values)
    if beyond > th.right_max_distance:
        return Verdict(False, f"{patient.phrase} is {beyond:.3f} m right of the {target.phrase} "
                              f"(max {th.right_max_distance}): too far to be beside it", values)
    if x_out > th.right_x_slack:
        return Verdict(False, f"{patient.phrase} is {x_out:.3f} m in front of/behind the "
                              f"{target.phrase} (max {th.right_x_slack}): not level with it",
                       values)
    if not state.touching(patient, TABLE):
        return Verdict(False, f"{patient.phrase} is not resting on the table", values)
    failure = (_referred_as_instructed(patient, target, state, geometry, initial, th, values,
                                       episode_start)
               or _released_and_resting(patient, state, previous, episode_start or initial,
                                        th, values))
    if failure:
        return Verdict(False, failure, values)
    return Verdict(True, f"{patient.phrase} rests right of the {target.phrase}", values)


def knob_turned_right(state: WorldState, th: Thresholds = THRESHOLDS) -> Verdict:
    """The stove knob's hinge is at or past the threshold (positive = CCW about +z)."""
    angle = float(state.knob_angle)
    values = {"knob_angle": angle}
    if angle >= th.knob_min_angle:
        return Verdict(True, f"knob at {angle:.2f} rad >= {th.knob_min_angle}", values)
    way = " (turned the wrong way)" if angle < -th.turn_noise else ""
    return Verdict(False, f"knob at {angle:+.2f} rad, needs >= {th.knob_min_angle}{way}", values)


def object_turned_right(patient: Entity, state: WorldState, initial: WorldState,
                        th: Thresholds = THRESHOLDS, turned: float | None = None,
                        previous: WorldState | None = None) -> Verdict:
    """The object turned counter-clockwise (about +z, from above) by at least the threshold, is
    not tilted beyond the maximum, and is at rest (a cheese flicked into a spin, or still being
    turned, has not been rotated yet; whether the gripper still holds it is not judged, as in
    the paper's goal). ``turned`` is the twist since ``initial`` unwrapped step by step
    (:func:`integrated_yaw`: a 5.6 rad clockwise turn is -5.6, not +0.7); without it the
    wrapped difference between the two poses is used."""
    yaw = signed_yaw(initial.poses[patient], state.poses[patient]) if turned is None else turned
    tipped = tilt(initial.poses[patient], state.poses[patient])
    values = {"yaw": yaw, "tilt": tipped}
    if tipped > th.rotate_max_tilt:
        return Verdict(False, f"{patient.phrase} tilted {math.degrees(tipped):.1f} deg "
                              f"(max {math.degrees(th.rotate_max_tilt):.0f})", values)
    if yaw < th.rotate_min_yaw:
        way = " (turned the wrong way)" if yaw < -th.turn_noise else ""
        return Verdict(False, f"{patient.phrase} yaw {yaw:+.2f} rad, needs >= "
                              f"{th.rotate_min_yaw}{way}", values)
    speeds = _speeds(patient, state, previous, th)
    if speeds is not None:
        speed, spin = speeds
        values.update(speed=speed, angular_speed=spin)
        if speed > th.rest_max_speed or spin > th.rest_max_angular_speed:
            return Verdict(False, f"{patient.phrase} is still moving or turning ({speed:.3f} "
                                  f"m/s, {spin:.2f} rad/s; at rest is <= {th.rest_max_speed} "
                                  f"m/s and {th.rest_max_angular_speed} rad/s)", values)
    return Verdict(True, f"{patient.phrase} turned {yaw:.2f} rad counter-clockwise", values)


def integrated_yaw(trajectory: Sequence[WorldState], entity: Entity) -> float:
    """The entity's turn about +z from the trajectory's first state to its last, unwrapped step
    by step (:class:`TwistAccumulator`): no wrap-around, whatever the turn, and no credit for
    wobbling."""
    if not trajectory:
        return 0.0
    twist = TwistAccumulator(trajectory[0].poses[entity])
    for state in trajectory[1:]:
        twist.update(state.poses[entity])
    return twist.value


def goal_satisfied(subtask: Subtask, state: WorldState,
                   geometry: Mapping[Entity, EntityGeometry], initial: WorldState | None = None,
                   previous: WorldState | None = None, th: Thresholds = THRESHOLDS,
                   turned: float | None = None, episode_start: WorldState | None = None
                   ) -> Verdict:
    """The one entry point: does ``state`` satisfy ``subtask``'s goal?

    ``initial`` (the subtask's first state) is needed for rotating an object, whose goal is
    relative to where it started, and enables the placement goals' checks against it (upright,
    target not moved, patient moved; the last two only when ``state`` is a later step);
    ``episode_start`` (the episode's first state, in a sequence) is where every patient stood
    upright, when that is not ``initial`` (a bottle knocked over by an earlier subtask and put
    on the cabinet lying down is not put down upright); ``previous`` (the step before)
    enables the at-rest check, which is skipped without it; ``turned`` is the object's yaw
    since ``initial``, unwrapped step by step (:func:`integrated_yaw`). A state with a NaN or
    infinite value satisfies no goal.
    """
    broken = non_finite(state)
    if broken:
        return Verdict(False, f"{broken} is not finite at step {state.step}: the simulation "
                              "diverged")
    if subtask.action is Action.ROTATE:
        if subtask.modifier is not Modifier.RIGHT:
            raise ValueError(f"rotate supports only 'right', got {subtask.modifier.value}")
        if subtask.patient is Entity.STOVE_KNOB:
            return knob_turned_right(state, th)
        if initial is None:
            raise ValueError(f"rotating the {subtask.patient.phrase} is judged against its "
                             "reset pose: pass initial=<the subtask's first WorldState>")
        return object_turned_right(subtask.patient, state, initial, th, turned, previous)
    assert subtask.target is not None  # guaranteed by Subtask for put/sweep
    relation = on if subtask.modifier is Modifier.ON else right_of
    return relation(subtask.patient, subtask.target, state, geometry, previous, th, initial,
                    episode_start)
