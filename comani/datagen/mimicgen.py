"""MimicGen (Mandlekar et al., CoRL 2023), written for CoMani's absolute-pose action space.

A few source demonstrations are split into *object-centric segments* at subtask-termination
signals (grasp, release, first contact). Each segment is a run of TCP targets that is meaningful
relative to one reference object: approaching and grasping relative to the patient, transporting
and releasing relative to the target. To make a new demonstration in a new scene, each segment
of a chosen source is re-targeted to where its reference object is *now*, joined to the current
TCP pose by interpolation, and executed with small action noise; the attempt is kept only if
the episode passes the ACSR checker.

Simulator-free parts (segmentation, source selection, planning) are pure functions of arrays so
that they are unit-tested exactly; :class:`MimicGenerator` is the thin loop that drives an env.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Any, Protocol

import numpy as np

from comani.datagen.poses import (
    action_from_pose,
    interpolate_poses,
    invert_pose,
    matrix_to_rotvec,
    pose_from_action,
    pose_from_pos_quat,
    retarget,
    rotation_angle,
    rotvec_to_matrix,
    translation_only,
    yaw_only,
)
from comani.errors import CoManiValueError
from comani.tasks import Action, Entity, Modifier, Subtask


class Frame(str, Enum):
    """How much of the reference object's pose a segment follows."""

    YAW = "yaw"  # position + heading about +z (grasping an upright object)
    POSITION = "position"  # position only (world-axis relations: "to the right of" is world -y)
    WORLD = "world"  # not at all (a free-space motion)


@dataclass(frozen=True)
class Segment:
    """Steps ``[start, end)`` of a source demo, expressed relative to ``reference``."""

    start: int
    end: int
    reference: Entity | None
    frame: Frame = Frame.YAW
    #: A transit segment (carrying or pushing the patient to the target) starts where the
    #: patient is and ends relative to the target: its positions blend from the ``origin``
    #: entity's displacement to the reference's over the first ``blend_steps`` steps.
    origin: Entity | None = None
    blend_steps: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.start < self.end:
            raise ValueError(f"empty or negative segment [{self.start}, {self.end})")
        if (self.reference is None) != (self.frame is Frame.WORLD):
            raise ValueError("a segment has a reference entity exactly when its frame is not world")

    def to_dict(self) -> dict[str, Any]:
        return {"start": self.start, "end": self.end,
                "reference": self.reference.value if self.reference else None,
                "frame": self.frame.value,
                "origin": self.origin.value if self.origin else None,
                "blend_steps": self.blend_steps}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Segment:
        ref, origin = data.get("reference"), data.get("origin")
        return cls(int(data["start"]), int(data["end"]), Entity(ref) if ref else None,
                   Frame(data.get("frame", "yaw" if ref else "world")),
                   Entity(origin) if origin else None, int(data.get("blend_steps", 0)))


@dataclass(frozen=True)
class SourceDemo:
    """One source demonstration: its absolute TCP-target actions and the reference poses."""

    name: str
    actions: np.ndarray  # (T, 7) absolute pos, axis-angle, gripper
    #: (T, 7) pos + wxyz quat per step, for every entity a segment refers to
    entity_poses: dict[Entity, np.ndarray]
    segments: tuple[Segment, ...]

    def __post_init__(self) -> None:
        n = len(self.actions)
        if not self.segments or self.segments[0].start != 0 or self.segments[-1].end != n:
            raise ValueError(f"source {self.name}: segments must tile steps 0..{n}")
        for a, b in zip(self.segments, self.segments[1:], strict=False):
            if a.end != b.start:
                raise ValueError(f"source {self.name}: segments {a} and {b} do not touch")
        for seg in self.segments:
            for entity in (seg.reference, seg.origin):
                if entity is not None and entity not in self.entity_poses:
                    raise ValueError(f"source {self.name}: no poses recorded for {entity}")

    def reference_frame(self, index: int) -> np.ndarray:
        """The frame segment ``index`` was recorded in (its reference at the segment's start)."""
        seg = self.segments[index]
        if seg.reference is None:
            return np.eye(4)
        return reference_frame(self.entity_poses[seg.reference][seg.start], seg.frame)

    def origin_frame(self, index: int) -> np.ndarray | None:
        """Where the origin entity of a transit segment was when the segment began."""
        seg = self.segments[index]
        if seg.origin is None or seg.blend_steps <= 0:
            return None
        return reference_frame(self.entity_poses[seg.origin][seg.start], Frame.POSITION)

    def with_boundary_offsets(self, offsets: Sequence[int]) -> SourceDemo:
        """MimicGen's random subtask-boundary shift: each inner boundary moves by an offset.

        A later boundary keeps a few more steps (the lift after a grasp, say) in the frame of
        the object just handled, which is what makes the hand-over robust.
        """
        if len(offsets) != len(self.segments) - 1:
            raise ValueError(f"need {len(self.segments) - 1} offsets, got {len(offsets)}")
        bounds = [s.end for s in self.segments[:-1]]
        moved = []
        for i, (bound, offset) in enumerate(zip(bounds, offsets, strict=True)):
            low = (moved[i - 1] if i else self.segments[0].start) + 1
            high = (bounds[i + 1] if i + 1 < len(bounds) else self.segments[-1].end) - 1
            moved.append(int(np.clip(bound + offset, low, high)))
        starts = [0, *moved]
        ends = [*moved, self.segments[-1].end]
        segments = tuple(
            replace(s, start=a, end=b,
                    blend_steps=max(1, s.blend_steps - (a - s.start)) if s.blend_steps else 0)
            for s, a, b in zip(self.segments, starts, ends, strict=True))
        return replace(self, segments=segments)


def reference_frame(pos_quat: np.ndarray, frame: Frame) -> np.ndarray:
    """The 4x4 frame a segment follows, given its reference object's pose (pos, wxyz)."""
    pose = pose_from_pos_quat(pos_quat)
    if frame is Frame.YAW:
        return yaw_only(pose)
    if frame is Frame.POSITION:
        return translation_only(pose)
    return np.eye(4)


# ------------------------------------------------------------------------------------------
# Segmentation at subtask-termination signals
# ------------------------------------------------------------------------------------------


def gripper_switches(gripper: np.ndarray) -> list[int]:
    """Steps at which the gripper command changes sign (close = grasp, open = release)."""
    closed = np.asarray(gripper, dtype=float) > 0.0
    return [int(i) for i in np.flatnonzero(closed[1:] != closed[:-1]) + 1]


def reference_entity(entity: Entity | None) -> Entity | None:
    """The object whose pose a segment follows: the knob's motions follow the stove.

    The knob is a hinged part of the stove that starts at angle 0 in every scene, so at the
    start of a segment the stove's frame carries the knob's; and datasets store the poses of the
    six scene objects only, so a source read back from a file has no knob pose.
    """
    return Entity.STOVE if entity is Entity.STOVE_KNOB else entity


#: Objects that look the same at any heading: following their yaw would only swing the gripper
#: around them (and the wrist towards its limits) for nothing.
ROUND_OBJECTS = frozenset({Entity.BOWL, Entity.PLATE, Entity.WINE_BOTTLE})


def segment_frame(subtask: Subtask, reference: Entity | None) -> Frame:
    """How a segment relative to ``reference`` follows it.

    Round objects and "to the right of" targets (right is the world -y axis, not the target's
    own) by position only; everything else (the cheese box, the stove's off-centre burner, the
    cabinet, the knob) by position and heading.
    """
    if reference is None:
        return Frame.WORLD
    if reference in ROUND_OBJECTS:
        return Frame.POSITION
    if reference == subtask.target and subtask.modifier is Modifier.RIGHT:
        return Frame.POSITION
    return Frame.YAW


def segment_references(subtask: Subtask, count: int) -> list[tuple[Entity | None, Frame]]:
    """Reference entity and frame of each of ``count`` segments of a subtask.

    The first segment reaches the patient; later ones place it relative to the target. Rotate
    has no target: everything follows the patient (the knob via the stove, or the cheese) as it
    was when the segment began.
    """
    patient = reference_entity(subtask.patient)
    later = patient if subtask.target is None else subtask.target
    refs = [patient] + [later] * (count - 1)
    return [(ref, segment_frame(subtask, ref)) for ref in refs]


def segments_from_boundaries(subtask: Subtask, boundaries: Sequence[int],
                             length: int) -> tuple[Segment, ...]:
    """Segments that end at ``boundaries`` (inner cut points) and at ``length``."""
    cuts = sorted({int(b) for b in boundaries if 0 < int(b) < length})
    starts, ends = [0, *cuts], [*cuts, length]
    refs = segment_references(subtask, len(starts))
    segments = []
    for i, ((a, b), (ref, frame)) in enumerate(zip(zip(starts, ends, strict=True), refs,
                                                    strict=True)):
        transit = i == 1 and ref != refs[0][0]  # grasp -> release: carrying to the target
        segments.append(Segment(a, b, ref, frame, refs[0][0] if transit else None,
                                b - a if transit else 0))
    return tuple(segments)


def detect_boundaries(subtask: Subtask, gripper: np.ndarray,
                      first_contact: int | None = None) -> list[int]:
    """Subtask-termination signals of a demo that carries no annotation of its own.

    Put and rotate: the grasp and the release (gripper command switches). Sweep pushes with a
    closed gripper, so its signal is the first contact with the patient, when known.
    """
    switches = gripper_switches(gripper)
    if subtask.action is Action.SWEEP and first_contact is not None:
        return [first_contact]
    return switches[:2]


# ------------------------------------------------------------------------------------------
# Source selection and segment planning
# ------------------------------------------------------------------------------------------


class Selection(str, Enum):
    NEAREST = "nearest"  # nearest neighbour by the reference object's pose (MimicGen's default)
    RANDOM = "random"


def select_source(sources: Sequence[SourceDemo], segment_index: int, current_frame: np.ndarray,
                  strategy: Selection, rng: np.random.Generator, top_k: int = 3,
                  tcp_pose: np.ndarray | None = None, rotation_weight: float = 0.1
                  ) -> SourceDemo:
    """Pick the source whose segment fits the current scene best.

    Nearest-neighbour scores each source by how far its reference object was from where that
    object is now (MimicGen's criterion) plus, when ``tcp_pose`` is given, how far the
    re-targeted segment starts from the TCP: after a grasp, the carry segment of a source whose
    patient stood elsewhere would begin with a detour to that other spot. It draws at random
    among the ``top_k`` best, as MimicGen does, so the set does not collapse onto one source.
    The rotation weight converts radians into metres (0.1 m per rad).
    """
    if not sources:
        raise ValueError("no source demonstrations to choose from")
    if strategy is Selection.RANDOM or len(sources) == 1:
        return sources[int(rng.integers(len(sources)))]
    scores = []
    for source in sources:
        frame = source.reference_frame(segment_index)
        score = (np.linalg.norm(frame[:3, 3] - current_frame[:3, 3])
                 + rotation_weight * rotation_angle(frame[:3, :3], current_frame[:3, :3]))
        if tcp_pose is not None:
            seg = source.segments[segment_index]
            (first,) = retarget(pose_from_action(source.actions[seg.start])[None], frame,
                                current_frame)
            score += (np.linalg.norm(first[:3, 3] - tcp_pose[:3, 3])
                      + rotation_weight * rotation_angle(first[:3, :3], tcp_pose[:3, :3]))
        scores.append(score)
    order = np.argsort(scores)[: max(1, top_k)]
    return sources[int(order[rng.integers(len(order))])]


@dataclass(frozen=True)
class MotionLimits:
    """Speed caps for the interpolation that joins one segment to the next.

    The absolute-pose controller follows a target only so fast; a jump larger than this per
    step would leave the TCP lagging and arrive at the segment late and off its path.
    """

    max_step_m: float = 0.012  # 0.24 m/s at 20 Hz
    max_step_rad: float = 0.08
    min_steps: int = 3


def interpolation_steps(start: np.ndarray, end: np.ndarray, limits: MotionLimits) -> int:
    distance = float(np.linalg.norm(end[:3, 3] - start[:3, 3]))
    angle = rotation_angle(start[:3, :3], end[:3, :3])
    return max(limits.min_steps, int(np.ceil(distance / limits.max_step_m)),
               int(np.ceil(angle / limits.max_step_rad)))


def plan_segment(source: SourceDemo, index: int, current_frame: np.ndarray,
                 tcp_pose: np.ndarray, gripper: float,
                 limits: MotionLimits = MotionLimits(),
                 current_origin: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Actions for segment ``index`` of ``source`` in the current scene.

    Returns ``(actions, num_interpolation)``: the joining interpolation from ``tcp_pose``
    (holding the present gripper command, so nothing held is dropped on the way), followed by
    the source segment re-targeted from its recorded frame to ``current_frame``. A transit
    segment (one with an ``origin``) starts displaced with the origin entity, whose current
    frame is ``current_origin``, and blends into the reference's displacement: the carry starts
    where the patient now is instead of detouring to where it was in the source (a CoMani
    extension of MimicGen, whose transform is rigid per segment).
    """
    seg = source.segments[index]
    poses = np.stack([pose_from_action(a) for a in source.actions[seg.start:seg.end]])
    moved = retarget(poses, source.reference_frame(index), current_frame)
    origin = source.origin_frame(index)
    if origin is not None and current_origin is not None:
        from_origin = retarget(poses, origin, current_origin)
        weight = np.minimum(1.0, np.arange(len(poses)) / seg.blend_steps)[:, None]
        moved[:, :3, 3] = (1.0 - weight) * from_origin[:, :3, 3] + weight * moved[:, :3, 3]
    joining = interpolate_poses(tcp_pose, moved[0], interpolation_steps(tcp_pose, moved[0], limits))
    actions = [action_from_pose(p, gripper) for p in joining]
    actions += [action_from_pose(p, g) for p, g in zip(moved, source.actions[seg.start:seg.end, 6],
                                                        strict=True)]
    return np.asarray(actions), len(joining)


def relative_segment_poses(source: SourceDemo, index: int) -> np.ndarray:
    """The segment's TCP targets in its reference frame (what MimicGen stores conceptually)."""
    seg = source.segments[index]
    poses = np.stack([pose_from_action(a) for a in source.actions[seg.start:seg.end]])
    return np.einsum("ij,njk->nik", invert_pose(source.reference_frame(index)), poses)


@dataclass(frozen=True)
class NoiseConfig:
    """Gaussian noise on executed targets (MimicGen's action noise, in metres and radians)."""

    pos_std: float = 0.002
    rot_std: float = 0.01

    def apply(self, action: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        noisy = np.array(action, dtype=float)
        noisy[:3] += rng.normal(0.0, self.pos_std, 3)
        noisy[3:6] = _perturb_rotvec(noisy[3:6], rng.normal(0.0, self.rot_std, 3))
        return noisy


def _perturb_rotvec(rotvec: np.ndarray, delta: np.ndarray) -> np.ndarray:
    return matrix_to_rotvec(rotvec_to_matrix(delta) @ rotvec_to_matrix(rotvec))


@dataclass(frozen=True)
class GenerationConfig:
    selection: Selection = Selection.NEAREST
    top_k: int = 3
    #: inclusive range of the random shift (steps) of each inner subtask boundary
    boundary_offset: tuple[int, int] = (0, 5)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    limits: MotionLimits = field(default_factory=MotionLimits)
    #: hard cap on an attempt's length (steps), so a stuck attempt cannot run forever
    max_steps: int = 800

    def to_dict(self) -> dict[str, Any]:
        return {"selection": self.selection.value, "top_k": self.top_k,
                "boundary_offset": list(self.boundary_offset),
                "noise": {"pos_std": self.noise.pos_std, "rot_std": self.noise.rot_std},
                "limits": {"max_step_m": self.limits.max_step_m,
                           "max_step_rad": self.limits.max_step_rad,
                           "min_steps": self.limits.min_steps},
                "max_steps": self.max_steps}


def current_reference_frame(poses: dict[Entity, np.ndarray], seg: Segment) -> np.ndarray:
    if seg.reference is None:
        return np.eye(4)
    if seg.reference not in poses:
        raise KeyError(f"the scene reports no pose for {seg.reference.value}")
    return reference_frame(poses[seg.reference], seg.frame)


class Scene(Protocol):
    """What an attempt needs from the world (an env adapter, or a stub in tests)."""

    def entity_poses(self) -> dict[Entity, np.ndarray]:
        """Current (pos, wxyz) 7-vector of every entity a segment may refer to."""

    def tcp(self) -> tuple[np.ndarray, float]:
        """Current TCP pose (4x4) and the last gripper command."""

    def step(self, action: np.ndarray) -> bool:
        """Execute one action; True when the episode must stop (e.g. the physics blew up)."""


@dataclass
class AttemptPlan:
    """What an attempt executed: actions, the new demo's segment boundaries, its sources."""

    actions: np.ndarray
    boundaries: list[int]
    source_names: list[str]
    truncated: bool
    #: per segment, the blend length of a transit segment in the new demo (0: none)
    blend_steps: list[int] = field(default_factory=list)


def run_attempt(sources: Sequence[SourceDemo], scene: Scene, config: GenerationConfig,
                rng: np.random.Generator) -> AttemptPlan:
    """Execute one MimicGen attempt: per segment, select a source, re-target, join, execute."""
    n_segments = len(sources[0].segments)
    if any(len(s.segments) != n_segments for s in sources):
        counts = sorted({len(s.segments) for s in sources})
        raise CoManiValueError(f"source demos disagree on the number of segments ({counts}); "
                               "re-record them or pass sources of one subtask only")
    low, high = config.boundary_offset
    shifted = [s.with_boundary_offsets(rng.integers(low, high + 1, n_segments - 1).tolist())
               for s in sources]
    executed: list[np.ndarray] = []
    boundaries: list[int] = []
    chosen: list[str] = []
    blends: list[int] = []
    for index in range(n_segments):
        template = shifted[0].segments[index]
        poses_now = scene.entity_poses()
        frame = current_reference_frame(poses_now, template)
        origin = (reference_frame(poses_now[template.origin], Frame.POSITION)
                  if template.origin is not None else None)
        tcp_pose, gripper = scene.tcp()
        source = select_source(shifted, index, frame, config.selection, rng, config.top_k,
                               tcp_pose if index else None)
        actions, n_join = plan_segment(source, index, frame, tcp_pose, gripper, config.limits,
                                       origin)
        blends.append(n_join + source.segments[index].blend_steps
                      if source.segments[index].blend_steps else 0)
        chosen.append(source.name)
        if index:
            boundaries.append(len(executed))
        for action in actions:
            noisy = config.noise.apply(action, rng)
            executed.append(noisy)
            if scene.step(noisy) or len(executed) >= config.max_steps:
                return AttemptPlan(np.asarray(executed), boundaries, chosen, True, blends)
    return AttemptPlan(np.asarray(executed), boundaries, chosen, False, blends)
