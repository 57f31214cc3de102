"""Where objects may start: the placement regions of the matched initial scenes.

World frame (see ``comani.sim.state``): the robot base is at x = -0.56, the table top at
z = 0.8, right = -y. The three *targets* stand in a back row ordered left to right
(cabinet, stove, plate) with a free lane of at least ``LANE_WIDTH`` to the right (-y) of each, so
"put/sweep X to the right of T" always has room; the three *patients* (bowl, cream cheese, wine
bottle) start in a front row, closer to the robot, in a per-state random order (CoMani-Act
restricts which slots its sweep patients take). Every region is
within the Panda's comfortable reach, and the cabinet top (0.22 m) is reachable for "on".
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import permutations

import numpy as np

from comani.sim.robosuite_model import TABLE_TOP_Z
from comani.sim.state import EntityGeometry
from comani.tasks.vocabulary import Entity, Suite

#: Minimum free width (y) to the right of every target, metres (the bowl is 0.108 wide).
LANE_WIDTH = 0.13


@dataclass(frozen=True)
class Region:
    """A box of allowed body-origin positions (x, y) and headings, centred on ``center``."""

    center: tuple[float, float]
    jitter: tuple[float, float]  # half-widths in x and y
    yaw: float  # nominal heading about +z
    yaw_jitter: float

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        offset = rng.uniform(-1.0, 1.0, 2) * np.asarray(self.jitter)
        yaw = self.yaw + rng.uniform(-1.0, 1.0) * self.yaw_jitter
        return np.asarray(self.center) + offset, float(yaw)


#: Clearance between an object's collision box and the table when it is dropped into place.
DROP_CLEARANCE = 0.002


def rest_height(geometry: EntityGeometry) -> float:
    """Body-origin height above the table at which an upright object's box touches it."""
    return float(geometry.half_extents[2] - geometry.center[2]) + DROP_CLEARANCE


#: Fixed regions of the three targets (the stove's origin is its knob; its burner is 0.15 m
#: further along its own +x, i.e. away from the robot).
TARGET_REGIONS: dict[Entity, Region] = {
    Entity.WOODEN_CABINET: Region((0.05, 0.40), (0.015, 0.015), np.pi / 2, 0.05),
    Entity.STOVE: Region((-0.06, 0.02), (0.015, 0.015), 0.0, 0.05),
    Entity.PLATE: Region((0.03, -0.31), (0.015, 0.015), 0.0, np.pi),
}

#: Patient slots in the front row (x, y); each state shuffles which patient gets which slot.
PATIENT_SLOTS: tuple[tuple[float, float], ...] = ((-0.25, 0.22), (-0.24, -0.14), (-0.22, -0.34))
PATIENT_JITTER = (0.02, 0.02)
PATIENT_YAW_JITTER: dict[Entity, float] = {
    Entity.BOWL: np.pi,
    Entity.CREAM_CHEESE: 0.5,
    Entity.WINE_BOTTLE: np.pi,
}
PATIENTS: tuple[Entity, ...] = (Entity.BOWL, Entity.CREAM_CHEESE, Entity.WINE_BOTTLE)


@dataclass(frozen=True)
class SuiteLayout:
    """Placement rules for one suite."""

    targets: dict[Entity, Region]
    patient_slots: tuple[tuple[float, float], ...]
    #: Slot indices each patient may take (each state draws one assignment uniformly).
    allowed_slots: dict[Entity, tuple[int, ...]]
    #: Largest initial knob angle (rad); the rotate goal is >= 0.5 rad, so keep well below.
    knob_max: float = 0.0
    #: Nominal heading of a patient in each slot (its yaw jitter is drawn around it); 0 where
    #: not listed.
    slot_yaw: dict[Entity, tuple[float, ...]] = field(default_factory=dict)

    def assignments(self) -> list[tuple[int, ...]]:
        """Every slot assignment (in ``PATIENTS`` order) that respects ``allowed_slots``."""
        return [
            order for order in permutations(range(len(self.patient_slots)), len(PATIENTS))
            if all(slot in self.allowed_slots[p] for p, slot in zip(PATIENTS, order, strict=True))
        ]


_ANY_SLOT = {patient: (0, 1, 2) for patient in PATIENTS}
#: CoMani-Act sweeps its patients (bowl, cream cheese) along the table: they take the two right
#: slots and the unused wine bottle stays on the left. The right slots differ from Mod/Seq so that
#: every sweep has a clear corridor whichever patient is pushed: one slot stands in front of the
#: stove-plate gap, the other right of the plate's right edge and 0.2 m before the plate, so
#: a push from either slot to the front of either target's right lane passes the other patient
#: (between it and the plate, or beside it) without touching it.
ACT_PATIENT_SLOTS: tuple[tuple[float, float], ...] = ((-0.25, 0.22), (-0.24, -0.14),
                                                      (-0.25, -0.47))
_ACT_SLOTS = {Entity.WINE_BOTTLE: (0,), Entity.BOWL: (1, 2), Entity.CREAM_CHEESE: (1, 2)}
#: A pushed box moves along the normal of the face it is pushed on, whatever the push direction.
#: In the right slot the cream cheese lies with its long side to the robot, so both its pushes
#: from there (forward past the plate, forward-left to the stove) act on that 8 cm face; in the
#: left slot it lies along x (its pushes are forward and right, the measured better heading).
_ACT_CHEESE_YAW = (0.0, 0.0, np.pi / 2)

LAYOUTS: dict[Suite, SuiteLayout] = {
    Suite.MOD: SuiteLayout(TARGET_REGIONS, PATIENT_SLOTS, _ANY_SLOT),
    Suite.ACT: SuiteLayout(TARGET_REGIONS, ACT_PATIENT_SLOTS, _ACT_SLOTS,
                           slot_yaw={Entity.CREAM_CHEESE: _ACT_CHEESE_YAW}),
    Suite.SEQ: SuiteLayout(TARGET_REGIONS, PATIENT_SLOTS, _ANY_SLOT),
}


def sample_placements(
    layout: SuiteLayout, geometry: dict[Entity, EntityGeometry], rng: np.random.Generator
) -> tuple[dict[Entity, np.ndarray], float]:
    """One raw (unsettled) placement: entity -> (pos(3), quat wxyz(4)), and the knob angle."""
    from comani.sim.rotations import yaw_quat

    out: dict[Entity, np.ndarray] = {}
    for entity, region in layout.targets.items():
        xy, yaw = region.sample(rng)
        height = TABLE_TOP_Z + rest_height(geometry[entity])
        out[entity] = np.concatenate([xy, [height], yaw_quat(yaw)])
    choices = layout.assignments()
    if len(choices) == len(list(permutations(PATIENTS))):
        # unrestricted: a plain permutation (the draw the stored Mod/Seq files were made with)
        order = tuple(rng.permutation(len(PATIENTS)))
    else:
        order = choices[int(rng.integers(len(choices)))]
    for entity, index in zip(PATIENTS, order, strict=True):
        xy = np.asarray(layout.patient_slots[index]) + rng.uniform(-1.0, 1.0, 2) * np.asarray(
            PATIENT_JITTER)
        nominal = layout.slot_yaw[entity][index] if entity in layout.slot_yaw else 0.0
        yaw = nominal + rng.uniform(-1.0, 1.0) * PATIENT_YAW_JITTER[entity]
        height = TABLE_TOP_Z + rest_height(geometry[entity])
        out[entity] = np.concatenate([xy, [height], yaw_quat(yaw)])
    knob = float(rng.uniform(0.0, layout.knob_max)) if layout.knob_max > 0 else 0.0
    return out, knob
