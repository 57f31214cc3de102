"""Plain-data world states: what the checkers judge, independent of the simulator.

The simulator records one :class:`WorldState` per control step; goal predicates and
action-consistency checkers are pure functions of a sequence of them plus the static
:class:`EntityGeometry` of each entity, so they can be unit-tested with hand-made trajectories and
re-run on stored episodes without MuJoCo.

Conventions (world frame, metres, radians):

* +x points away from the robot base across the table, +z up, and **right is -y**: the robot's
  right hand, which is also image-right in the default camera (it looks over the robot's
  shoulder). See ``docs/conventions.md``.
* Quaternions are ``(w, x, y, z)``.
* ``knob_angle`` is the stove knob hinge position; positive = counter-clockwise about +z seen from
  above ("right" in the dataset's wording).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from comani.tasks.vocabulary import Entity

#: Name used for the table top in contact pairs (it is no task entity).
TABLE = "table"
#: The world axis that "right" points along.
RIGHT_AXIS = np.array([0.0, -1.0, 0.0])
#: The world axis that "forward" (away from the robot) points along.
FORWARD_AXIS = np.array([1.0, 0.0, 0.0])


@dataclass(frozen=True)
class Pose:
    pos: np.ndarray  # (3,)
    quat: np.ndarray  # (4,) wxyz

    def to_list(self) -> list[float]:
        return [*map(float, self.pos), *map(float, self.quat)]

    @classmethod
    def from_list(cls, values: list[float] | np.ndarray) -> Pose:
        values = np.asarray(values, dtype=float)
        return cls(values[:3].copy(), values[3:7].copy())


@dataclass(frozen=True)
class EntityGeometry:
    """An entity's axis-aligned box in its own body frame (collision geometry, not visuals)."""

    center: np.ndarray  # (3,) box centre in the body frame
    half_extents: np.ndarray  # (3,)


@dataclass(frozen=True)
class WorldState:
    """Everything the checkers may look at, for one control step."""

    step: int
    poses: dict[Entity, Pose]  # the six scene objects, and STOVE_KNOB (the knob body)
    knob_angle: float
    eef: Pose  # tool centre point
    gripper_opening: float  # distance between the fingertips, metres
    #: Pairs of names in contact: Entity values, "gripper" for either finger, "robot" for the
    #: hand, palm and arm links, and TABLE.
    contacts: frozenset[tuple[str, str]] = field(default_factory=frozenset)
    #: Entities touched by both fingers at once (a grasp when the fingers are apart).
    pinched: frozenset[str] = field(default_factory=frozenset)
    #: The TCP's 3x3 rotation as the simulator computed it (``eef.quat`` is derived from it),
    #: so perception's gripper keypoints match the simulator's to the bit; not stored in
    #: records, so None in states read back (:meth:`tcp_rotation` then uses ``eef.quat``).
    eef_rotation: np.ndarray | None = field(default=None, compare=False, repr=False)

    def tcp_rotation(self) -> np.ndarray:
        """The TCP's rotation matrix (public TCP frame, see ``comani.sim.gripper_keypoints``)."""
        if self.eef_rotation is not None:
            return self.eef_rotation
        from comani.sim.rotations import quat_to_matrix

        return quat_to_matrix(self.eef.quat)

    def touching(self, a: Entity | str, b: Entity | str) -> bool:
        a, b = str(a), str(b)
        return (a, b) in self.contacts or (b, a) in self.contacts

    def touched_by_robot(self, entity: Entity | str) -> bool:
        """In contact with the fingers or any other robot link (hand, palm, arm)."""
        return self.touching(entity, "gripper") or self.touching(entity, "robot")

    def to_dict(self) -> dict[str, object]:
        return {
            "step": self.step,
            "poses": {e.value: p.to_list() for e, p in self.poses.items()},
            "knob_angle": float(self.knob_angle),
            "eef": self.eef.to_list(),
            "gripper_opening": float(self.gripper_opening),
            "contacts": sorted(list(c) for c in self.contacts),
            "pinched": sorted(self.pinched),
        }

    @classmethod
    def from_dict(cls, data: dict) -> WorldState:
        return cls(
            step=int(data["step"]),
            poses={Entity(k): Pose.from_list(v) for k, v in data["poses"].items()},
            knob_angle=float(data["knob_angle"]),
            eef=Pose.from_list(data["eef"]),
            gripper_opening=float(data["gripper_opening"]),
            contacts=frozenset(tuple(c) for c in data["contacts"]),
            pinched=frozenset(data.get("pinched", ())),  # absent in records before checkers v2
        )
