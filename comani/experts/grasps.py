"""What the scripted experts know of the objects: collision boxes, where to hold each one, and
footprint geometry in the table plane.

The boxes are constants measured once from the compiled model (the experts never read
``env.geometry``; ``tests/test_experts.py`` checks them against the model).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from comani.experts.motion import tcp_rotation, tcp_yaw
from comani.sim.state import EntityGeometry, Pose
from comani.tasks.vocabulary import Entity


def _box(center: tuple[float, float, float], half: tuple[float, float, float]) -> EntityGeometry:
    return EntityGeometry(np.array(center), np.array(half))


#: Collision boxes (body frame) measured from the compiled CoMani model (entity_geometry).
ENTITY_BOXES: dict[Entity, EntityGeometry] = {
    Entity.BOWL: _box((0.0, 0.0, 0.027), (0.054, 0.054, 0.025)),
    Entity.PLATE: _box((0.001, 0.0, 0.007), (0.069, 0.069, 0.009)),
    Entity.STOVE: _box((0.15, 0.0, 0.003), (0.095, 0.095, 0.023)),
    Entity.WOODEN_CABINET: _box((0.004, 0.001, 0.114), (0.127, 0.111, 0.109)),
    Entity.CREAM_CHEESE: _box((0.0, 0.0, 0.0), (0.041, 0.021, 0.009)),
    Entity.WINE_BOTTLE: _box((0.001, 0.0, 0.08), (0.021, 0.022, 0.078)),
    Entity.STOVE_KNOB: _box((0.001, 0.004, 0.025), (0.048, 0.048, 0.025)),
}


@dataclass(frozen=True)
class GraspSpec:
    """Where to hold an object, in its body frame."""

    #: TCP height above the body origin at the grasp.
    height: float
    #: A rim pinch: the radius of the rim wall's flat facets and their body-frame headings
    #: (rad). The fingers straddle the facet facing ``RIM_GRASP_SIDE``, opening along its
    #: normal, so the pads lie flat on one facet.
    rim_radius: float = 0.0
    rim_facets: tuple[float, ...] = ()
    #: Body axis the fingers must close across (None: round, any heading).
    across_axis: int | None = None


#: World heading of the rim side to pinch: away from the robot (its base is at -x). Near the base
#: the controller settles up to ~4 cm short in x; radially that only shifts the pinch.
RIM_GRASP_SIDE = 0.0

GRASPS: dict[Entity, GraspSpec] = {
    # The bowl (10.8 cm) is wider than the Panda's 8 cm opening: pinch its rim wall (17 flat
    # 19 mm facets and a narrow filler, measured from the compiled model) squarely on one facet
    # and low, the pads wholly on the 2.6 mm wall: pads straddling two facets or riding its top
    # edge let the light bowl (6 g) tilt out of the pinch as it is lifted.
    Entity.BOWL: GraspSpec(height=0.030, rim_radius=0.0471, rim_facets=tuple(np.radians([
        2.3, 22.9, 43.5, 64.0, 90.1, 111.5, 132.3, 153.4, 174.4, -165.2, -144.3, -123.1,
        -102.4, -81.5, -60.4, -39.6, -18.2]))),
    Entity.CREAM_CHEESE: GraspSpec(height=0.004, across_axis=1),
    # The fingers reach 5.5 cm below the palm and the bottle is 15.8 cm tall: grasp high.
    Entity.WINE_BOTTLE: GraspSpec(height=0.112),
}

#: The robot's base in the table plane (world) and the index of its wrist joint (the last one,
#: which turns the TCP about its axis) in ``joint_pos``. The wrist's range is +-2.8973 rad.
ROBOT_BASE_XY = np.array([-0.56, 0.0])
WRIST_JOINT = 6
#: A grasp heading whose predicted wrist angle (:func:`predicted_wrist_angle`) anywhere on the
#: grasp-and-carry exceeds this is replaced by its twin: the limit plus a tenth of a radian, as
#: the prediction overestimates. Every first approach of the 540 Mod and 150 Act put and rotate
#: episodes predicts at most 2.92 rad (the bowl, whose real wrist stays below the limit), so
#: from the home pose it never fires; the Seq failures predict 3.1-3.9 rad.
WRIST_REPLAN_ANGLE = 3.0

#: Knob handle centre in the knob body frame, and the body axis its narrow side lies along.
KNOB_HANDLE = np.array([0.0014, 0.0174, 0.032])
KNOB_ACROSS_AXIS = 0


def object_poses(obs: Mapping[str, Any]) -> dict[Entity, Pose]:
    names = [str(n) for n in obs["object_names"]]
    return {Entity(n): Pose.from_list(p) for n, p in zip(names, obs["object_poses"], strict=True)}


def yaw_of(pose: Pose) -> float:
    rot = Rotation.from_quat(pose.quat, scalar_first=True).as_matrix()
    return float(np.arctan2(rot[1, 0], rot[0, 0]))


def closest_heading(candidates: list[float], reference: float) -> float:
    """The candidate heading nearest ``reference`` (mod 2 pi), returned near ``reference``."""
    def wrap(a: float) -> float:
        return float(np.remainder(a - reference + np.pi, 2 * np.pi) - np.pi)
    best = min(candidates, key=lambda a: abs(wrap(a)))
    return reference + wrap(best)


def grip_heading(axis_world: np.ndarray, reference: float) -> float:
    """A top-down TCP heading whose finger-opening axis lies along ``axis_world`` (xy)."""
    # top_down(yaw) opens the fingers along (sin yaw, -cos yaw).
    base = float(np.arctan2(-axis_world[0], axis_world[1])) + np.pi
    return closest_heading([base, base + np.pi], reference)


def nominal_hang(patient: Entity) -> float:
    """How far the held object's bottom is below the TCP when gripped as planned."""
    box = ENTITY_BOXES[patient]
    return GRASPS[patient].height - float(box.center[2] - box.half_extents[2])


def grasp_offset(patient: Entity) -> np.ndarray:
    """Where the TCP holds ``patient`` in the table plane, from its centre, to first order: a rim
    pinch is ``rim_radius`` out towards ``RIM_GRASP_SIDE``; the other grasps are centred."""
    spec = GRASPS[patient]
    if not spec.rim_facets:
        return np.zeros(2)
    return spec.rim_radius * np.array([np.cos(RIM_GRASP_SIDE), np.sin(RIM_GRASP_SIDE)])


def grasp_pose(obs: Mapping[str, Any], patient: Entity, held_at: tuple[np.ndarray, ...] = ()
               ) -> tuple[np.ndarray, float]:
    """The TCP position and top-down heading that grasp ``patient`` as ``GRASPS`` says. Of the
    two symmetric headings, the one nearer the TCP's own, unless that would turn the wrist past
    its joint limit at the grasp or at any of ``held_at`` (table-plane points the TCP carries
    the object to with the same heading): see :func:`wrist_safe_heading`."""
    pose = object_poses(obs)[patient]
    spec = GRASPS[patient]
    point = pose.pos + np.array([0.0, 0.0, spec.height])
    reference = tcp_yaw(tcp_rotation(obs))
    if spec.rim_facets:
        yaw = yaw_of(pose)
        facet = closest_heading([yaw + f for f in spec.rim_facets], RIM_GRASP_SIDE)
        radial = np.array([np.cos(facet), np.sin(facet)])
        point[:2] += spec.rim_radius * radial
        heading = grip_heading(radial, reference)
    elif spec.across_axis is not None:
        axis = Rotation.from_quat(pose.quat, scalar_first=True).as_matrix()[:, spec.across_axis]
        heading = grip_heading(axis, reference)
    else:
        heading = closest_heading([0.0, np.pi], reference)
    return point, wrist_safe_heading(obs, heading, (point[:2], *held_at))


def base_azimuth(point: np.ndarray) -> float:
    """Heading of a table-plane point seen from the robot's base."""
    offset = np.asarray(point[:2], dtype=float) - ROBOT_BASE_XY
    return float(np.arctan2(offset[1], offset[0]))


def _wrapped(angle: float) -> float:
    return float(np.remainder(angle + np.pi, 2 * np.pi) - np.pi)


def predicted_wrist_angle(obs: Mapping[str, Any], heading: float, at: np.ndarray) -> float:
    """The wrist joint's angle with the TCP top-down at ``heading`` over table point ``at``, to
    first order: a top-down TCP's heading is the arm's swing about the vertical (its base
    azimuth, roughly) minus the wrist angle, so moving there changes the wrist by the swing
    minus the (shortest) turn of the heading. It overestimates the wrist by up to ~0.3 rad
    where the other joints take part of the turn (bowl grasps)."""
    wrist = float(np.ravel(obs["joint_pos"])[WRIST_JOINT])
    swing = _wrapped(base_azimuth(at) - base_azimuth(np.asarray(obs["eef_pos"])))
    turn = _wrapped(heading - tcp_yaw(tcp_rotation(obs)))
    return wrist + swing - turn


def wrist_safe_heading(obs: Mapping[str, Any], heading: float, points: tuple[np.ndarray, ...]
                       ) -> float:
    """``heading``, or its symmetric twin (turned by pi: the same grasp) when ``heading`` would
    wind the wrist past ``WRIST_REPLAN_ANGLE`` at one of ``points`` and the twin winds it less.

    The heading nearest the TCP's own is stale once a previous subtask has wound the wrist: in
    a sequence it drove the wrist into its joint limit, after which the arm could no longer
    follow -- the descent ended 2.5 cm off the bottle, or the carry stopped 15 cm short and the
    cheese was set down beside the wooden cabinet (issue 14)."""
    reference = tcp_yaw(tcp_rotation(obs))
    twin = heading + np.pi if heading <= reference else heading - np.pi

    def peak(candidate: float) -> float:
        return max(abs(predicted_wrist_angle(obs, candidate, p)) for p in points)

    worst = peak(heading)
    if worst > WRIST_REPLAN_ANGLE and peak(twin) < worst:
        return twin
    return heading


def footprint_clearance(point: np.ndarray, pose: Pose, box: EntityGeometry) -> float:
    """Distance in the table plane from ``point`` to an object's (rotated) footprint."""
    rot = Rotation.from_quat(pose.quat, scalar_first=True).as_matrix()
    local = rot.T @ (np.array([*point, pose.pos[2]]) - pose.pos) - box.center
    outside = np.maximum(np.abs(local[:2]) - box.half_extents[:2], 0.0)
    return float(np.linalg.norm(outside))


def half_along(pose: Pose, entity: Entity, direction: np.ndarray) -> float:
    """Half the extent of an object's footprint along a horizontal ``direction``."""
    rot = Rotation.from_quat(pose.quat, scalar_first=True).as_matrix()
    local = rot.T @ np.array([*direction, 0.0])
    return float(np.abs(local[:2]) @ ENTITY_BOXES[entity].half_extents[:2])
