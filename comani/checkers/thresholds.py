"""Every number the goal predicates and action-consistency checkers compare against.

They live in one frozen dataclass so that a results file can state exactly which thresholds judged
it (``THRESHOLDS.to_dict()``), and a stricter or looser variant is one ``replace()`` away instead
of a scattered edit. Distances are metres, angles radians, world frame (right = -y, up = +z).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class Thresholds:
    # --- "on": the patient rests on the target's top surface -------------------------------
    #: Largest gap between the patient's bottom and the target's top (it must have come down).
    on_max_gap_above: float = 0.02
    #: How far the patient's bottom may sit *below* the target's collision top: dishes and the
    #: stove's burner grates are lower than their boxes' rims, so a resting bowl sinks in.
    on_max_sink: float = 0.06
    #: The patient's centre must lie this far inside the target's top footprint (negative = may
    #: overhang the edge by that much).
    on_footprint_inset: float = 0.0

    # --- "right of": right = world -y ---------------------------------------------------------
    #: The patient's centre must be at least this far beyond the target's right edge.
    right_min_margin: float = 0.02
    #: ... and at most this far beyond it (farther away is no longer "next to" the target).
    right_max_distance: float = 0.25
    #: "Roughly level": the centre may leave the target's x extent (depth) by at most this much.
    right_x_slack: float = 0.08

    # --- shared by the placement goals ----------------------------------------------------------
    #: At rest: the patient moves slower than this between two control steps (m/s).
    rest_max_speed: float = 0.05
    #: Control period the simulator steps at (20 Hz); turns a per-step displacement into a speed.
    control_dt: float = 0.05

    # --- rotation goals (from the paper's LaTeX comments) --------------------------------------
    #: Stove knob: hinge position >= this (positive = counter-clockwise about +z from above).
    knob_min_angle: float = 0.5
    #: Object: reset-relative signed yaw about +z >= this (counter-clockwise from above).
    rotate_min_yaw: float = 0.5
    #: Object: tilt of its reset-time vertical axis at most this.
    rotate_max_tilt: float = math.radians(15.0)

    # --- action consistency ---------------------------------------------------------------------
    #: put: the patient must rise at least this far above its start height, off its support.
    put_min_lift: float = 0.03
    #: put: ... and travel at least this far horizontally while lifted (carried, not dropped).
    put_min_carry: float = 0.05
    #: sweep: the patient may never rise more than this above its start height.
    sweep_max_lift: float = 0.015
    #: sweep: the patient must be pushed at least this far horizontally.
    sweep_min_push: float = 0.05
    #: rotate (an object): the patient may never rise more than this above its start height.
    rotate_max_lift: float = 0.03

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


#: The thresholds CoMani reports with. Results files record ``THRESHOLDS.to_dict()``.
THRESHOLDS = Thresholds()
