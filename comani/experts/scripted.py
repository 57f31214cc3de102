"""Scripted experts: privileged-state policies for every CoMani atomic subtask.

They read what the protocol hands a policy that declares privileged state (``object_poses``
and ``object_names``, besides ``eef_pos``/``eef_quat``; never ``env.geometry``; their runs are
marked privileged) plus per-entity collision boxes measured once from the simulator
(:data:`ENTITY_BOXES`; ``tests/test_experts.py`` checks them against the model).
This module is the segment machine and the plans; the grasp tables and object geometry are
in :mod:`comani.experts.grasps`, sweep path planning in :mod:`comani.experts.sweep_paths`.

A subtask is a fixed sequence of *segments* (approach, grasp, carry, release, ...). Each segment
is planned from the observation at the moment it starts, relative to one object (MimicGen's
object-centric subtask segments), and emitted in chunks that never cross a segment boundary. The
executed segments are logged in :attr:`ScriptedExpert.segments` so collected demos can be split
into source segments, and ``progress`` is the current phase's position in the plan (it reaches
1.0, and so passes SS's 0.9, only once the plan has finished).
"""

from __future__ import annotations

from collections.abc import Generator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from comani.checkers.predicates import box_center, box_corners
from comani.experts.grasps import (
    ENTITY_BOXES,
    GRASPS,
    KNOB_ACROSS_AXIS,
    KNOB_HANDLE,
    ROBOT_BASE_XY,
    closest_heading,
    footprint_clearance,
    grasp_offset,
    grasp_pose,
    grip_heading,
    half_along,
    nominal_hang,
    object_poses,
)
from comani.experts.motion import (
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
    hold,
    line,
    tcp_rotation,
    tcp_yaw,
    top_down,
)
from comani.experts.sweep_paths import (
    nearest_right_of_spot,
    push_path,
    right_of_spares,
)
from comani.sim.state import Pose
from comani.tasks.registry import Subtask
from comani.tasks.vocabulary import Action, Entity, Modifier

#: Motion speeds, metres per 20 Hz control step (0.32 m/s travel, 0.1 m/s near objects).
TRAVEL_STEP = 0.016
FINE_STEP = 0.005
#: ... slow only over this distance next to the object; turning at most this (rad) per step.
FINE_ZONE = 0.04
TURN_STEP = 0.08
#: Steps to hold still at the end of a motion so the controller catches up.
SETTLE_STEPS = 3
#: Before grasping or releasing, wait (up to SETTLE_CHUNKS x SETTLE_STEPS) until the TCP is
#: this close to where it was sent.
REACH_TOLERANCE = 0.006
SETTLE_CHUNKS = 6
#: Steps to close or open the gripper.
GRIPPER_STEPS = 8
#: ... after which, when grasping, hold (up to SETTLE_CHUNKS x SETTLE_STEPS) until the fingers
#: close by less than this per SETTLE_STEPS: they lag their set point, and lifting while they
#: still close pinches the bowl's thin rim off-centre, so it slips out.
GRIP_STILL = 0.001
#: Height above the grasp/place pose from which to descend, and the carry clearance.
APPROACH_HEIGHT = 0.10
#: A grasp is approached from at least this high above the table (the home pose is 0.5 m up):
#: a TCP that starts lower first rises straight up to it, crosses at that height and only then
#: descends. In a sequence a subtask starts where the last one let go, ~0.12 m above the table;
#: the straight approach to the next patient from there swept the arm's links into the stove
#: and stuck there for the rest of the budget, and the bottle stayed on the table (issue 14's
#: "beside the wooden cabinet" failures). From the home pose it never fires.
APPROACH_FROM_HEIGHT = 0.40
CARRY_CLEARANCE = 0.06
#: Objects within this distance of the carry path (beyond the held object's radius) set its
#: height.
CARRY_CORRIDOR = 0.06
#: Height the object is dropped from when placed (its bottom above the support).
PLACE_DROP = 0.008
#: The release is planned with the patient's bottom PLACE_DROP above the target's box top, but
#: the plate is a dish: a bowl rests on its floor, 1.2 cm below that top. The rim-pinched bowl
#: hangs ~15 deg tilted, and in CoMani-Seq sequence 2, inits 11 and 13 (issue 14) its low edge
#: still hung a few mm above the floor, touching nothing but the fingers: as they opened it
#: stayed hooked on the outer one, was dragged 3.4 cm along with it, lifted 9 cm by the retreat
#: and fell across the plate's rim, tilted 14.9 deg. So the bowl is lowered on, PRESS_STEP per
#: step in chunks of PRESS_CHUNK, until it descends less than PRESS_FOLLOW of what the TCP did
#: (its support holds it; in init 11 the plate met it 5 mm lower), at most PRESS_MAX further.
PRESS_STEP = 0.002
PRESS_CHUNK = 2
PRESS_FOLLOW = 0.5
PRESS_MAX = 0.03
#: "Right of" placement: distance from the target's right edge to the patient's near side.
RIGHT_GAP = 0.03
#: ... and the farthest the TCP should be from the robot's base (table plane) when it sets the
#: patient down there: further out, lowering to the table stretches the elbow past the arm's
#: longest reach (joint 4 past -0.47 rad, where the shoulder-wrist distance peaks at 0.719 m)
#: into the over-extended branch. There any pull inwards straightens the elbow further, into
#: its -0.07 rad limit, and the arm can no longer come back in: after "bowl right of the stove"
#: set down 0.78 m out (CoMani-Seq sequence 5, init 17) the next approach stopped 20 cm short
#: of the wine bottle for the rest of the budget (issue 14).
PLACE_MAX_REACH = 0.74
#: Rotations: how far to turn (the goal is >= 0.5 rad) and the cheese's lift while turning.
TURN_ANGLE = 0.9
TURN_STEPS = 36
TURN_LIFT = 0.015
#: Sweeping: pusher height above the table per patient, its stand-off behind the patient, the
#: push speed and how close to the goal counts as arrived.
#: (The finger collision meshes reach 1.1 cm below the TCP: lower, they drag on the table.)
PUSH_HEIGHT: dict[Entity, float] = {Entity.BOWL: 0.022, Entity.CREAM_CHEESE: 0.013}
PUSH_STANDOFF = 0.025
#: How far past the patient's near face the pusher is commanded (the controller's spring).
PUSH_LEAD = 0.035
#: Half the thickness of the closed fingers in the push direction.
FINGER_HALF_WIDTH = 0.012
#: Pushing: how far ahead on the leg the pusher aims, the turn (rad) beyond which it goes round
#: to re-approach, and the height it hovers at while doing so.
PUSH_LOOKAHEAD = 0.05
PUSH_REAIM_TURN = np.radians(35.0)
PUSH_HOVER = 0.05
#: A leg has stalled when the object advanced less than this over that many chunks; the
#: pusher then re-plans from where the object is, at most PUSH_REPLANS times.
PUSH_STALL_DISTANCE = 0.01
PUSH_STALL_CHUNKS = 6
PUSH_REPLANS = 2
#: ... and so does one whose closed fingers (1 mm apart) have spread past this: the object's edge
#: is wedged between the fingertips. Its fingers are then opened where they are, to let go of it,
#: before backing off: CoMani-Act task 6, init 23 (issue 14) pushed the cream cheese on wedged
#: for 5.5 cm (the fingers spread to 5 mm), past the checker's 10% held share, and the closed
#: back-off dragged it onto its side. A wedged edge holds the fingers up (the TCP rode up to
#: 1 cm above the leg's other pushes), so only a spread with the TCP above push height counts:
#: fingertips that drag on the table spread too, with the TCP pressed below it (Act 5, init 0),
#: and so do fingers that came down on another object's rim before the push (Act 5, init 10:
#: the bowl's; only fingers closed when the leg began count); letting go there used up the
#: re-plans. The cheese only (the bowl is pushed at its wall, 2.2 cm up).
PUSH_WEDGE_OPENING = 0.002
#: ... and so does one the object has slid this far off (sideways): pushed off-centre it turns
#: and runs away from the pusher, which lags the controller and can no longer steer it back.
PUSH_MAX_DRIFT = 0.05
#: How far the pusher backs off, against the push, before lifting away from the object.
PUSH_BACKOFF = 0.04
#: Steps between re-aims while pushing.
PUSH_CHUNK = 3
PUSH_TOLERANCE = 0.012
#: After its last leg the object must lie this far inside the "right of" bounds, else the
#: pusher re-plans (a pushed object drifts sideways; the leg only tracks progress along itself).
PUSH_ACCEPT_SPARE = 0.015
MAX_PUSH_CHUNKS = 80
#: Retries of a grasp that did not lift the object.
GRASP_RETRIES = 2
#: Actions per ``infer`` call (the rollout executes a whole chunk).
CHUNK_SIZE = 10


#: The phases of each plan, in order: ``progress`` is the current phase's index over their
#: number (so it stays below SS's 0.9 until the plan has finished, then reads 1.0).
PUT_PHASES = ("approach", "descend", "grasp", "lift", "carry", "lower", "release", "retreat")
SWEEP_PHASES = ("rise", "approach", "descend", "push", "release", "retreat")
KNOB_PHASES = ("approach", "descend", "grasp", "turn", "release", "retreat")
TURN_PHASES = ("approach", "descend", "grasp", "lift", "turn", "lower", "release", "retreat")


@dataclass(frozen=True)
class Segment:
    """One executed piece of a subtask: the action index range it covers (from the subtask's
    start) and the object the motion is relative to (MimicGen's source-segment annotation)."""

    name: str
    relative_to: Entity | None
    start: int
    end: int

    def to_dict(self) -> dict[str, object]:
        return {"name": self.name, "relative_to": self.relative_to.value if self.relative_to
                else None, "start": self.start, "end": self.end}


def _opening(obs: Mapping[str, Any]) -> float:
    """The observed fingertip distance (m)."""
    return float(np.ravel(obs["gripper_opening"])[0])


def _raised(point: np.ndarray, height: float) -> np.ndarray:
    return np.asarray(point, dtype=float) + np.array([0.0, 0.0, height])


def _steps(distance: float, per_step: float) -> int:
    return max(int(np.ceil(distance / per_step)), 1)


class ScriptedExpert:
    """A :class:`comani.protocol.Policy` that solves one subtask from privileged state."""

    #: The simulator's object poses (privileged: its runs are marked so, an oracle's).
    observation_keys: frozenset[str] = frozenset({"object_poses", "object_names"})
    control = "absolute"

    def __init__(self, chunk_size: int = CHUNK_SIZE) -> None:
        self.chunk_size = chunk_size
        self.graph: Subtask | None = None
        self.segments: list[Segment] = []
        self._plan: Generator | None = None
        self._queue: list[np.ndarray] = []
        self._emitted = 0
        self._phases: tuple[str, ...] = ()
        self._phase = 0
        self._finished = False
        self._last_obs: Mapping[str, Any] | None = None
        self._wedged = False

    # ------------------------------------------------------------------ Policy protocol
    def reset(self, instruction: str, graph: Subtask) -> None:
        if graph.action is not Action.ROTATE and graph.patient not in GRASPS:
            raise ValueError(f"the scripted expert cannot move the {graph.patient.phrase}")
        self.graph = graph
        self.segments = []
        self._plan = None
        self._queue = []
        self._emitted = 0
        self._phase = 0
        self._finished = False
        self._wedged = False

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        if self.graph is None:
            raise RuntimeError("call reset(instruction, graph) before infer")
        if not self._queue and not self._finished:
            self._next_segment(obs)
        if not self._queue:  # finished: stay where we are, gripper open
            rotation = tcp_rotation(obs)
            return {"actions": hold(np.asarray(obs["eef_pos"]), rotation, GRIPPER_OPEN, 1),
                    "progress": 1.0}
        chunk, self._queue = self._queue[: self.chunk_size], self._queue[self.chunk_size:]
        self._emitted += len(chunk)
        return {"actions": np.stack(chunk), "progress": self.progress}

    @property
    def progress(self) -> float:
        """Fraction of the plan's segments finished (privileged, so SS can be exercised)."""
        if self._finished:
            return 1.0
        return self._phase / max(len(self._phases), 1)

    # ------------------------------------------------------------------ segment machinery
    def _next_segment(self, obs: Mapping[str, Any]) -> None:
        while not self._queue:
            try:
                if self._plan is None:
                    self._plan = self._make_plan(obs)
                    item = next(self._plan)
                else:
                    item = self._plan.send(obs)
            except StopIteration:
                self._finished = True
                return
            name, relative_to, actions = item
            if name in self._phases:  # a retry goes back to an earlier phase
                self._phase = self._phases.index(name)
            actions = list(np.atleast_2d(actions))
            self.segments.append(Segment(name, relative_to, self._emitted,
                                         self._emitted + len(actions)))
            self._queue = actions

    def _make_plan(self, obs: Mapping[str, Any]) -> Generator:
        graph = self.graph
        assert graph is not None
        if graph.action is Action.ROTATE:
            if graph.patient is Entity.STOVE_KNOB:
                self._phases = KNOB_PHASES
                return self._turn_knob(obs)
            self._phases = TURN_PHASES
            return self._turn_object(obs, graph.patient)
        if graph.action is Action.SWEEP:
            self._phases = SWEEP_PHASES
            return self._sweep(obs, graph.patient, graph.target, graph.modifier)
        self._phases = PUT_PHASES
        return self._put(obs, graph.patient, graph.target, graph.modifier)

    # ------------------------------------------------------------------ geometry
    def _placement(self, obs: Mapping[str, Any], patient: Entity, target: Entity,
                   modifier: Modifier) -> np.ndarray:
        """Where the patient's body origin should end up."""
        poses = object_poses(obs)
        p_box = ENTITY_BOXES[patient]
        lift_to_origin = float(p_box.half_extents[2] - p_box.center[2])  # origin above bottom
        t_corners = box_corners(poses[target], ENTITY_BOXES[target])
        if modifier is Modifier.ON:
            centre = box_center(poses[target], ENTITY_BOXES[target])
            top = float(t_corners[:, 2].max())
            return np.array([centre[0], centre[1], top + lift_to_origin + PLACE_DROP])
        table = float(t_corners[:, 2].min())  # the target stands on the table
        xy = self._free_spot_right_of(poses, patient, target)
        return np.array([xy[0], xy[1], table + lift_to_origin + PLACE_DROP])

    def _free_spot_right_of(self, poses: dict[Entity, Pose], patient: Entity, target: Entity
                            ) -> np.ndarray:
        """A table spot right of the target, level with it, clear of every other object, and
        one the arm reaches without stretching: the TCP within ``PLACE_MAX_REACH`` of the base
        where it can be."""
        radius = float(np.linalg.norm(ENTITY_BOXES[patient].half_extents[:2]))
        corners = box_corners(poses[target], ENTITY_BOXES[target])
        edge, x_lo, x_hi = corners[:, 1].min(), corners[:, 0].min(), corners[:, 0].max()
        near_side = float(ENTITY_BOXES[patient].half_extents[:2].min())
        held_at = grasp_offset(patient)  # where the TCP is, from the patient's centre
        others = [e for e in ENTITY_BOXES if e not in (patient, target)]
        best, best_score = None, -np.inf
        for gap in np.arange(RIGHT_GAP, 0.17, 0.01):
            y = edge - near_side - gap
            for x in np.linspace(x_lo - 0.04, x_hi + 0.04, 13):
                clearance = min(footprint_clearance(np.array([x, y]), poses[e], ENTITY_BOXES[e])
                                for e in others) - radius
                reach = float(np.linalg.norm(np.array([x, y]) + held_at - ROBOT_BASE_XY))
                score = (min(clearance, 0.03) - 0.1 * abs(x - 0.5 * (x_lo + x_hi)) - 0.05 * gap
                         - max(reach - PLACE_MAX_REACH, 0.0))
                if score > best_score:
                    best, best_score = np.array([x, y]), score
        assert best is not None
        return best

    # ------------------------------------------------------------------ plans
    def _move(self, obs: Mapping[str, Any], goal: np.ndarray, heading: float, gripper: float,
              per_step: float, careful_at: str = "end") -> np.ndarray:
        """Straight to ``goal`` and settle. A ``FINE_STEP`` move is slow only over the
        ``FINE_ZONE`` next to the object: its ``"end"`` (descending) or ``"start"`` (lifting)."""
        start = np.asarray(obs["eef_pos"], dtype=float)
        start_rot, goal_rot = tcp_rotation(obs), top_down(heading)
        distance = float(np.linalg.norm(goal - start))
        if per_step == FINE_STEP and distance > FINE_ZONE:
            fraction = FINE_ZONE / distance if careful_at == "start" else 1 - FINE_ZONE / distance
            mid = start + fraction * (goal - start)
            mid_rot = start_rot * Rotation.from_rotvec(
                fraction * (start_rot.inv() * goal_rot).as_rotvec())
            first, second = (FINE_STEP, TRAVEL_STEP) if careful_at == "start" else (
                TRAVEL_STEP, FINE_STEP)
            pieces = [self._line(start, mid, start_rot, mid_rot, gripper, first),
                      self._line(mid, goal, mid_rot, goal_rot, gripper, second)]
        else:
            pieces = [self._line(start, goal, start_rot, goal_rot, gripper, per_step)]
        return np.concatenate([*pieces, hold(goal, goal_rot, gripper, SETTLE_STEPS)])

    @staticmethod
    def _line(start: np.ndarray, goal: np.ndarray, start_rot: Rotation, goal_rot: Rotation,
              gripper: float, per_step: float) -> np.ndarray:
        turn = (start_rot.inv() * goal_rot).magnitude()
        steps = max(_steps(np.linalg.norm(goal - start), per_step), _steps(turn, TURN_STEP))
        return line(start, goal, start_rot, goal_rot, gripper, steps)

    def _settle(self, obs: Mapping[str, Any], name: str, relative_to: Entity, goal: np.ndarray,
                heading: float, gripper: float) -> Generator:
        """Hold still until the TCP has caught up with ``goal`` (the controller lags fast moves);
        returns the latest observation."""
        for _ in range(SETTLE_CHUNKS):
            if np.linalg.norm(np.asarray(obs["eef_pos"]) - goal) < REACH_TOLERANCE:
                break
            obs = yield name, relative_to, hold(goal, top_down(heading), gripper, SETTLE_STEPS)
        return obs

    def _reach_grasp(self, obs: Mapping[str, Any], patient: Entity, grasp: np.ndarray,
                     heading: float) -> Generator:
        """Approach above the grasp point, descend onto it and close the gripper until the
        fingers stop; returns the latest observation."""
        above = _raised(grasp, APPROACH_HEIGHT)
        rise = self._rise_before_approach(obs, patient)
        if rise is not None:  # up, across at that height, then down onto ``above``
            for waypoint in (rise, np.array([*above[:2], rise[2]])):
                obs = yield "approach", patient, self._move(obs, waypoint, heading,
                                                            GRIPPER_OPEN, TRAVEL_STEP)
                obs = yield from self._settle(obs, "approach", patient, waypoint, heading,
                                              GRIPPER_OPEN)
        obs = yield "approach", patient, self._move(obs, above, heading, GRIPPER_OPEN,
                                                    TRAVEL_STEP)
        obs = yield from self._settle(obs, "approach", patient, above, heading, GRIPPER_OPEN)
        obs = yield "descend", patient, self._move(obs, grasp, heading, GRIPPER_OPEN, FINE_STEP)
        obs = yield from self._settle(obs, "descend", patient, grasp, heading, GRIPPER_OPEN)
        obs = yield "grasp", patient, hold(grasp, top_down(heading), GRIPPER_CLOSED,
                                           GRIPPER_STEPS)
        for _ in range(SETTLE_CHUNKS):
            before = _opening(obs)
            obs = yield "grasp", patient, hold(grasp, top_down(heading), GRIPPER_CLOSED,
                                               SETTLE_STEPS)
            if before - _opening(obs) < GRIP_STILL:
                break
        return obs

    def _put(self, obs: Mapping[str, Any], patient: Entity, target: Entity,
             modifier: Modifier) -> Generator:
        for _attempt in range(GRASP_RETRIES + 1):
            destination = self._placement(obs, patient, target, modifier)[:2]
            grasp, heading = grasp_pose(obs, patient, held_at=(destination,))
            obs = yield from self._reach_grasp(obs, patient, grasp, heading)
            start_z = object_poses(obs)[patient].pos[2]
            place = self._placement(obs, patient, target, modifier)
            carry_z = self._carry_height(obs, patient, target, place, nominal_hang(patient))
            lift = np.array([*grasp[:2], carry_z])
            obs = yield "lift", patient, self._move(obs, lift, heading, GRIPPER_CLOSED,
                                                    FINE_STEP, careful_at="start")
            # A loaded arm lags the lift: wait for it (carrying from where the TCP is would drag
            # the object into the tall cabinet's side), then check the object came along.
            obs = yield from self._settle(obs, "lift", patient, lift, heading, GRIPPER_CLOSED)
            if object_poses(obs)[patient].pos[2] - start_z > 0.03:
                break
            # The object did not come up: open, back off and try again from the top.
            obs = yield "regrasp", patient, self._move(obs, lift, heading, GRIPPER_OPEN,
                                                       TRAVEL_STEP)
        # The object hangs lower than planned (the pinched bowl tilts, the bottle slips): size
        # the carry height from the real hang.
        tcp = np.asarray(obs["eef_pos"], dtype=float)
        held = object_poses(obs)[patient]
        offset = tcp - held.pos  # object-centric: hold where we gripped
        place = self._placement(obs, patient, target, modifier)
        hang = max(tcp[2] - float(box_corners(held, ENTITY_BOXES[patient])[:, 2].min()),
                   nominal_hang(patient))
        carry_z = max(self._carry_height(obs, patient, target, place, hang), lift[2])
        if carry_z - tcp[2] > REACH_TOLERANCE:
            up = np.array([*tcp[:2], carry_z])
            obs = yield "lift", patient, self._move(obs, up, heading, GRIPPER_CLOSED,
                                                    TRAVEL_STEP)
            obs = yield from self._settle(obs, "lift", patient, up, heading, GRIPPER_CLOSED)
        over = np.array([*(place + offset)[:2], carry_z])
        obs = yield "carry", target, self._move(obs, over, heading, GRIPPER_CLOSED, TRAVEL_STEP)
        # Arrive before lowering, so the descent is straight down (not a diagonal that clips
        # the target's edge).
        obs = yield from self._settle(obs, "carry", target, over, heading, GRIPPER_CLOSED)
        obs = yield "lower", target, self._move(obs, place + offset, heading, GRIPPER_CLOSED,
                                                FINE_STEP)
        obs = yield from self._settle(obs, "lower", target, place + offset, heading,
                                      GRIPPER_CLOSED)
        if GRASPS[patient].rim_facets:  # the bowl
            obs = yield from self._lower_onto_support(obs, patient, target, place + offset,
                                                      heading)
        release_at = np.asarray(obs["eef_pos"], dtype=float)
        obs = yield "release", target, hold(release_at, top_down(heading), GRIPPER_OPEN,
                                            GRIPPER_STEPS)
        yield "retreat", target, self._move(obs, _raised(release_at, APPROACH_HEIGHT),
                                            heading, GRIPPER_OPEN, FINE_STEP, careful_at="start")

    def _lower_onto_support(self, obs: Mapping[str, Any], patient: Entity, target: Entity,
                            goal: np.ndarray, heading: float) -> Generator:
        """Keep lowering the held object, ``PRESS_STEP`` a step, until it stops following the
        TCP down (its support holds it) or ``PRESS_MAX`` below ``goal``; returns the latest
        observation. The planned release leaves the object ``PLACE_DROP`` above the target's
        box top, which over the plate's dished floor is ~2 cm above where the bowl rests."""
        for k in range(1, round(PRESS_MAX / (PRESS_STEP * PRESS_CHUNK)) + 1):
            held_z = object_poses(obs)[patient].pos[2]
            tcp_z = float(np.asarray(obs["eef_pos"])[2])
            down = _raised(goal, -k * PRESS_STEP * PRESS_CHUNK)
            obs = yield "lower", target, line(np.asarray(obs["eef_pos"], dtype=float), down,
                                              top_down(heading), top_down(heading),
                                              GRIPPER_CLOSED, PRESS_CHUNK)
            dropped = held_z - object_poses(obs)[patient].pos[2]
            tcp_dropped = tcp_z - float(np.asarray(obs["eef_pos"])[2])
            if dropped < PRESS_FOLLOW * max(tcp_dropped, PRESS_STEP):
                break
        return obs

    def _rise_before_approach(self, obs: Mapping[str, Any], patient: Entity
                              ) -> np.ndarray | None:
        """Where to rise to first when the TCP is below ``APPROACH_FROM_HEIGHT`` over the table
        (None when it is not); the approach then crosses at that height."""
        pose = object_poses(obs)[patient]
        box = ENTITY_BOXES[patient]
        table = float(pose.pos[2] - (box.half_extents[2] - box.center[2]))  # its support's top
        tcp = np.asarray(obs["eef_pos"], dtype=float)
        floor = table + APPROACH_FROM_HEIGHT
        if tcp[2] >= floor - REACH_TOLERANCE:
            return None
        return np.array([tcp[0], tcp[1], floor])

    def _carry_height(self, obs: Mapping[str, Any], patient: Entity, target: Entity,
                      place: np.ndarray, hang: float) -> float:
        """TCP height that keeps the held object's bottom (``hang`` below the TCP) clear of
        everything on the way."""
        poses = object_poses(obs)
        start = poses[patient].pos[:2]
        radius = float(np.linalg.norm(ENTITY_BOXES[patient].half_extents[:2])) + CARRY_CORRIDOR
        path = np.linspace(start, place[:2], 20)
        near = [e for e in ENTITY_BOXES if e is not patient and e in (target, *[
            o for o in ENTITY_BOXES
            if min(footprint_clearance(p, poses[o], ENTITY_BOXES[o]) for p in path) < radius])]
        tallest = max(float(box_corners(poses[e], ENTITY_BOXES[e])[:, 2].max()) for e in near)
        return max(tallest, place[2]) + hang + CARRY_CLEARANCE

    def _turn_knob(self, obs: Mapping[str, Any]) -> Generator:
        knob = object_poses(obs)[Entity.STOVE_KNOB]
        knob_rot = Rotation.from_quat(knob.quat, scalar_first=True)
        grasp = knob.pos + knob_rot.apply(KNOB_HANDLE)
        heading = grip_heading(knob_rot.as_matrix()[:, KNOB_ACROSS_AXIS],
                               tcp_yaw(tcp_rotation(obs)))
        obs = yield "approach", Entity.STOVE_KNOB, self._move(
            obs, _raised(grasp, APPROACH_HEIGHT), heading, GRIPPER_OPEN, TRAVEL_STEP)
        obs = yield from self._settle(obs, "approach", Entity.STOVE_KNOB,
                                      _raised(grasp, APPROACH_HEIGHT), heading, GRIPPER_OPEN)
        obs = yield "descend", Entity.STOVE_KNOB, self._move(obs, grasp, heading, GRIPPER_OPEN,
                                                             FINE_STEP)
        obs = yield "grasp", Entity.STOVE_KNOB, hold(grasp, top_down(heading), GRIPPER_CLOSED,
                                                     GRIPPER_STEPS)
        # Turn the TCP about the hinge axis (through the knob origin), counter-clockwise.
        arm = grasp - knob.pos
        turn = []
        for f in np.linspace(0.0, 1.0, TURN_STEPS + 1)[1:]:
            spin = Rotation.from_rotvec([0.0, 0.0, f * TURN_ANGLE])
            turn.append(np.concatenate([knob.pos + spin.apply(arm),
                                        (spin * top_down(heading)).as_rotvec(),
                                        [GRIPPER_CLOSED]]))
        turn = np.concatenate([np.stack(turn), np.repeat(turn[-1][None], SETTLE_STEPS, 0)])
        obs = yield "turn", Entity.STOVE_KNOB, turn
        at = np.asarray(obs["eef_pos"], dtype=float)
        final = tcp_rotation(obs)
        obs = yield "release", Entity.STOVE_KNOB, hold(at, final, GRIPPER_OPEN, GRIPPER_STEPS)
        yield "retreat", Entity.STOVE_KNOB, line(at, _raised(at, APPROACH_HEIGHT), final,
                                                 final, GRIPPER_OPEN, 15)

    def _turn_object(self, obs: Mapping[str, Any], patient: Entity) -> Generator:
        grasp, heading = grasp_pose(obs, patient)
        obs = yield from self._reach_grasp(obs, patient, grasp, heading)
        up = _raised(grasp, TURN_LIFT)
        obs = yield "lift", patient, self._move(obs, up, heading, GRIPPER_CLOSED, FINE_STEP)
        turn = np.concatenate([
            line(up, up, top_down(heading), top_down(heading + TURN_ANGLE), GRIPPER_CLOSED,
                 TURN_STEPS),
            hold(up, top_down(heading + TURN_ANGLE), GRIPPER_CLOSED, SETTLE_STEPS)])
        obs = yield "turn", patient, turn
        obs = yield "lower", patient, self._move(obs, grasp, heading + TURN_ANGLE,
                                                 GRIPPER_CLOSED, FINE_STEP)
        obs = yield "release", patient, hold(grasp, top_down(heading + TURN_ANGLE),
                                             GRIPPER_OPEN, GRIPPER_STEPS)
        yield "retreat", patient, self._move(obs, _raised(grasp, APPROACH_HEIGHT),
                                             heading + TURN_ANGLE, GRIPPER_OPEN, FINE_STEP)

    def _push_leg(self, obs: Mapping[str, Any], patient: Entity, target: Entity,
                  leg_start: np.ndarray, leg_end: np.ndarray, push_z: float, heading: float
                  ) -> Generator:
        """Push along one straight leg; returns True when the object stopped making progress
        or slid off the leg."""
        length = float(np.linalg.norm(leg_end - leg_start))
        leg = (leg_end - leg_start) / length
        history: list[float] = []
        self._last_obs = obs
        closed_at_start = _opening(obs) <= PUSH_WEDGE_OPENING
        for _ in range(MAX_PUSH_CHUNKS):
            pose = object_poses(obs)[patient]
            along = float((pose.pos[:2] - leg_start) @ leg)
            if along >= length - PUSH_TOLERANCE:
                return False
            history.append(along)
            if len(history) > PUSH_STALL_CHUNKS and (
                    along - history[-PUSH_STALL_CHUNKS - 1] < PUSH_STALL_DISTANCE):
                return True
            off = pose.pos[:2] - leg_start - along * leg
            if np.linalg.norm(off) > PUSH_MAX_DRIFT:
                return True
            if (patient is Entity.CREAM_CHEESE and closed_at_start
                    and _opening(obs) > PUSH_WEDGE_OPENING
                    and float(np.asarray(obs["eef_pos"])[2]) > push_z):
                self._wedged = True
                return True
            # Pure pursuit: aim at a point on the leg a little ahead of the object, from a
            # pusher PUSH_LEAD past its near face, so the compliant controller keeps pushing.
            carrot = leg_start + leg * min(along + PUSH_LOOKAHEAD, length)
            direction = carrot - pose.pos[:2]
            direction = direction / max(float(np.linalg.norm(direction)), 1e-9)
            lead = min(PUSH_LEAD, length - along + PUSH_TOLERANCE)
            pusher = pose.pos[:2] - direction * (half_along(pose, patient, direction)
                                                 + FINGER_HALF_WIDTH - lead)
            obs = yield "push", target, hold(np.array([*pusher, push_z]), top_down(heading),
                                             GRIPPER_CLOSED, PUSH_CHUNK)
            self._last_obs = obs
        return True

    @staticmethod
    def _swept_far_enough(obs: Mapping[str, Any], patient: Entity, target: Entity,
                          modifier: Modifier, goal: np.ndarray) -> bool:
        """The pushed object needs no further push: near the goal, or (right of) inside the
        checker's bounds by ``PUSH_ACCEPT_SPARE`` (a re-plan to reach the exact spot costs a
        re-approach, which may drag the object)."""
        poses = object_poses(obs)
        here = box_center(poses[patient], ENTITY_BOXES[patient])[:2]
        if np.linalg.norm(goal - here) < PUSH_TOLERANCE:
            return True
        if modifier is not Modifier.RIGHT:
            return False
        spares = right_of_spares(here[None], poses, target)
        return min(float(spare[0]) for spare in spares) >= PUSH_ACCEPT_SPARE

    def _sweep(self, obs: Mapping[str, Any], patient: Entity, target: Entity,
               modifier: Modifier) -> Generator:
        if modifier is Modifier.RIGHT:
            goal = nearest_right_of_spot(object_poses(obs), patient, target)
        else:
            goal = self._placement(obs, patient, target, modifier)[:2]
        table_z = object_poses(obs)[patient].pos[2] - float(
            ENTITY_BOXES[patient].half_extents[2] - ENTITY_BOXES[patient].center[2])
        push_z = table_z + PUSH_HEIGHT[patient]
        reach = float(ENTITY_BOXES[patient].half_extents[:2].max()) + PUSH_STANDOFF
        leg = np.array([0.0, -1.0])
        heading = closest_heading([0.0, np.pi], tcp_yaw(tcp_rotation(obs)))
        direction: np.ndarray | None = None
        backing: np.ndarray | None = None
        for _plan in range(PUSH_REPLANS + 1):
            if self._swept_far_enough(obs, patient, target, modifier, goal):
                break
            here = object_poses(obs)[patient].pos[:2]
            for leg_end in push_path(here, goal, object_poses(obs), patient):
                leg_start = object_poses(obs)[patient].pos[:2].copy()
                length = float(np.linalg.norm(leg_end - leg_start))
                if length < PUSH_TOLERANCE:
                    continue
                leg = (leg_end - leg_start) / length
                if backing is not None or direction is None or float(
                        leg @ direction) < np.cos(PUSH_REAIM_TURN):
                    # A sharp turn or a stall: back off (never lift with the fingers over the
                    # object), then go round to behind the object for the new leg.
                    tcp = np.asarray(obs["eef_pos"], dtype=float)
                    last = backing if backing is not None else direction
                    gripper = GRIPPER_CLOSED
                    if self._wedged:  # let go of the wedged object first
                        obs = yield "let_go", patient, hold(tcp, top_down(heading),
                                                            GRIPPER_OPEN, GRIPPER_STEPS)
                        self._wedged, gripper = False, GRIPPER_OPEN
                    if last is not None:
                        tcp = np.array([*(tcp[:2] - last * PUSH_BACKOFF), tcp[2]])
                        obs = yield "back_off", patient, self._move(obs, tcp, heading,
                                                                    gripper, FINE_STEP)
                    backing = None
                    behind = np.array([*(leg_start - leg * reach), push_z])
                    obs = yield "rise", patient, self._move(
                        obs, np.array([*tcp[:2], max(tcp[2], push_z + PUSH_HOVER)]), heading,
                        GRIPPER_CLOSED, TRAVEL_STEP)
                    obs = yield "approach", patient, self._move(
                        obs, _raised(behind, PUSH_HOVER), heading, GRIPPER_CLOSED, TRAVEL_STEP)
                    obs = yield "descend", patient, self._move(obs, behind, heading,
                                                               GRIPPER_CLOSED, FINE_STEP)
                direction = leg
                stalled = yield from self._push_leg(obs, patient, target, leg_start, leg_end,
                                                    push_z, heading)
                obs = self._last_obs
                if stalled:
                    backing = direction  # re-plan from where the object is, approaching afresh
                    break
            # else: every leg ended, but the object may have drifted off its line: re-plan
        direction = leg if direction is None else direction
        obs = yield from self._let_go(obs, target, heading)
        at = np.asarray(obs["eef_pos"], dtype=float)
        back = at - np.array([*(direction * 0.03), 0.0])
        obs = yield "release", target, self._move(obs, back, heading, GRIPPER_OPEN, FINE_STEP)
        yield "retreat", target, self._move(obs, _raised(back, APPROACH_HEIGHT), heading,
                                            GRIPPER_OPEN, FINE_STEP)

    @staticmethod
    def _let_go(obs: Mapping[str, Any], relative_to: Entity, heading: float) -> Generator:
        """Open the pushing fingers where they are before leaving: the thin cheese can wedge
        between the closed fingertips and would be lifted with them."""
        at = np.asarray(obs["eef_pos"], dtype=float)
        return (yield "release", relative_to, hold(at, top_down(heading), GRIPPER_OPEN,
                                                   GRIPPER_STEPS))


__all__ = ["ENTITY_BOXES", "GRASPS", "ScriptedExpert", "Segment"]
