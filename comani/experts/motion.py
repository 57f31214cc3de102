"""Pose arithmetic and straight-line motions in CoMani's absolute action space.

An action is ``[tcp position (3, world), tcp orientation as axis-angle (3, world), gripper]``
with the gripper in [-1, 1] (+1 closes). The scripted experts and the rollout's scripted
transitions (release and lift between subtasks) both build their actions here.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

GRIPPER_OPEN = -1.0
GRIPPER_CLOSED = 1.0

#: TCP pointing straight down with the fingers opening along world y: the Panda's home grasp.
TOP_DOWN = Rotation.from_matrix(np.diag([1.0, -1.0, -1.0]))


def tcp_rotation(obs: Mapping[str, Any]) -> Rotation:
    """The observed TCP orientation (``eef_quat`` is wxyz)."""
    return Rotation.from_quat(np.asarray(obs["eef_quat"], dtype=float), scalar_first=True)


def top_down(yaw: float) -> Rotation:
    """A downward-pointing TCP turned ``yaw`` rad counter-clockwise about world +z."""
    return Rotation.from_rotvec([0.0, 0.0, yaw]) * TOP_DOWN


def tcp_yaw(rotation: Rotation) -> float:
    """Heading of the TCP's x axis in the table plane (the yaw ``top_down`` takes)."""
    x_axis = rotation.as_matrix()[:, 0]
    return float(np.arctan2(x_axis[1], x_axis[0]))


def action(pos: np.ndarray, rotation: Rotation, gripper: float) -> np.ndarray:
    return np.concatenate([np.asarray(pos, dtype=float), rotation.as_rotvec(), [gripper]])


def line(start: np.ndarray, end: np.ndarray, rotation_start: Rotation, rotation_end: Rotation,
         gripper: float, steps: int) -> np.ndarray:
    """``steps`` actions moving the TCP evenly from start to end (position and orientation)."""
    steps = max(int(steps), 1)
    fractions = np.linspace(0.0, 1.0, steps + 1)[1:]
    turn = (rotation_start.inv() * rotation_end).as_rotvec()
    return np.stack([
        action(start + f * (end - start), rotation_start * Rotation.from_rotvec(f * turn),
               gripper)
        for f in fractions
    ])


def hold(pos: np.ndarray, rotation: Rotation, gripper: float, steps: int) -> np.ndarray:
    """Stay put for ``steps`` steps (used to open or close the gripper)."""
    return np.repeat(action(pos, rotation, gripper)[None], max(int(steps), 1), axis=0)


def release_and_lift(obs: Mapping[str, Any], release_steps: int, lift_steps: int,
                     lift_height: float) -> np.ndarray:
    """Open the gripper where it is, then rise ``lift_height`` keeping the orientation."""
    pos = np.asarray(obs["eef_pos"], dtype=float)
    rotation = tcp_rotation(obs)
    up = pos + np.array([0.0, 0.0, lift_height])
    return np.concatenate([hold(pos, rotation, GRIPPER_OPEN, release_steps),
                           line(pos, up, rotation, rotation, GRIPPER_OPEN, lift_steps)])
