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

    # --- "on" is directional --------------------------------------------------------------------
    #: The patient's box centre must be at least this far above the target's: a target lying on
    #: the patient is not "patient on target" (a bowl in the plate sits with its bottom at the
    #: plate's, so bottoms cannot decide it).
    on_min_above_target_centre: float = 0.0

    # --- shared by the placement goals ----------------------------------------------------------
    #: At rest: the patient moves slower than this between two control steps (m/s).
    rest_max_speed: float = 0.05
    #: At rest: ... and turns slower than this (rad/s); a tipping bottle is not at rest.
    rest_max_angular_speed: float = 0.5
    #: Put down upright: the axis that was vertical at the subtask's start tilts at most this.
    place_max_tilt: float = math.radians(10.0)
    #: The goal refers to the target where it stood: it may be displaced at most this far
    #: (horizontally, from the subtask's first state).
    target_max_displacement: float = 0.03
    #: ... and the patient must have moved at least this far (horizontally).
    patient_min_displacement: float = 0.03
    #: Control period the simulator steps at (20 Hz); turns a per-step displacement into a speed.
    control_dt: float = 0.05

    # --- rotation goals (from the paper's LaTeX comments) --------------------------------------
    #: Stove knob: hinge position >= this (positive = counter-clockwise about +z from above).
    knob_min_angle: float = 0.5
    #: A turn (knob or object) this small either way is "not turned", not "the wrong way".
    turn_noise: float = 0.05
    #: Object: reset-relative signed yaw about +z >= this (counter-clockwise from above).
    rotate_min_yaw: float = 0.5
    #: Object: tilt of its reset-time vertical axis at most this.
    rotate_max_tilt: float = math.radians(15.0)

    # --- action consistency ---------------------------------------------------------------------
    #: Held: touched by both fingers with the fingers at least this far apart (closed fingers
    #: pushing with both tips hold nothing between them).
    grasp_min_opening: float = 0.002
    #: On its support: touching it, or within this height of where it started (a pushed bowl
    #: chatters up to ~2 mm, losing contact for a step; a carried object rises far more).
    support_max_rise: float = 0.005
    #: put: the patient must rise at least this far above its start height, off its support.
    put_min_lift: float = 0.03
    #: put: ... and travel at least this far horizontally while lifted (carried, not dropped).
    put_min_carry: float = 0.05
    #: put: at least this share of the patient's horizontal path is off its initial support.
    put_min_carried_share: float = 0.7
    #: put: ... it slides along its initial support at most this far in all (the net
    #: displacement of each stretch on the support, so the chatter of setting down cancels).
    put_max_slide: float = 0.06
    #: put: ... and at least this share of the off-support path is held between the fingers.
    put_min_held_share: float = 0.7
    #: put: ... and at least this share of its net displacement is made lifted in the fingers
    #: (net, from the first to the last held and lifted state: shaking adds path, not carry).
    put_min_held_carry_share: float = 0.7
    #: sweep: the patient may never rise more than this above its start height.
    sweep_max_lift: float = 0.015
    #: sweep: the patient must be pushed at least this far horizontally.
    sweep_min_push: float = 0.05
    #: sweep: at least this share of its net displacement is made in contact with its initial
    #: support (net displacement of each stretch off it, so back-and-forth cannot dilute it).
    sweep_min_support_share: float = 0.9
    #: sweep: at most this share of its net displacement is made held between the fingers.
    sweep_max_held_share: float = 0.1
    #: sweep: at least this share of its path is in contact with the gripper (or hand).
    sweep_min_pushed_share: float = 0.5
    #: rotate (an object): the patient may never rise more than this above its start height.
    rotate_max_lift: float = 0.03
    #: rotate (an object): in place: its centre may never be this far (horizontally) from where
    #: it started.
    rotate_max_translation: float = 0.03

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


#: Version of the goal predicates and action-consistency rules. Bump it whenever a rule or a
#: threshold changes what counts as success: every episode record stores it, and a run judged by
#: other rules is never resumed into (docs/checkers.md lists the versions).
CHECKERS_VERSION = "3"

#: The thresholds CoMani reports with. Results files record ``THRESHOLDS.to_dict()``.
THRESHOLDS = Thresholds()
