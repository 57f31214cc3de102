"""Rigid-pose algebra for demonstration generation (4x4 homogeneous matrices, world frame).

MimicGen's whole trick is one identity: a source end-effector pose ``E`` recorded while the
reference object sat at ``O_src`` is replayed in a new scene as ``O_new @ inv(O_src) @ E``. Keeping
that algebra here, free of any simulator, lets it be unit-tested exactly.
"""

from __future__ import annotations

import numpy as np

from comani.sim.rotations import matrix_to_rotvec, quat_to_matrix, rotvec_to_matrix


def make_pose(pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """4x4 pose from a position (3,) and a rotation matrix (3, 3)."""
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = pos
    return pose


def pose_from_pos_quat(pos_quat: np.ndarray) -> np.ndarray:
    """4x4 pose from a 7-vector (x, y, z, qw, qx, qy, qz) as stored in ``object_poses``."""
    values = np.asarray(pos_quat, dtype=float)
    return make_pose(values[:3], quat_to_matrix(values[3:7]))


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform without a general matrix inverse (exact for rotations)."""
    rot_t = pose[:3, :3].T
    return make_pose(-rot_t @ pose[:3, 3], rot_t)


def pose_from_action(action: np.ndarray) -> np.ndarray:
    """The TCP target pose of an absolute 7-D action (pos, axis-angle, gripper)."""
    action = np.asarray(action, dtype=float)
    return make_pose(action[:3], rotvec_to_matrix(action[3:6]))


def action_from_pose(pose: np.ndarray, gripper: float) -> np.ndarray:
    """An absolute 7-D action that drives the TCP to ``pose`` with the given gripper command."""
    return np.concatenate([pose[:3, 3], matrix_to_rotvec(pose[:3, :3]), [gripper]])


def yaw_only(pose: np.ndarray) -> np.ndarray:
    """The pose with its rotation reduced to the heading about world +z.

    Objects stand upright, so only their heading should steer the gripper; passing on a slight
    settling tilt of a bottle would tilt the whole grasp with it.
    """
    yaw = np.arctan2(pose[1, 0], pose[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    return make_pose(pose[:3, 3], np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))


def translation_only(pose: np.ndarray) -> np.ndarray:
    """The pose's position with the world orientation (for world-axis relations like "right")."""
    return make_pose(pose[:3, 3], np.eye(3))


def retarget(eef_poses: np.ndarray, source_frame: np.ndarray, new_frame: np.ndarray) -> np.ndarray:
    """MimicGen's segment transform: keep each pose fixed relative to a moved reference frame.

    ``eef_poses`` (N, 4, 4) were recorded with the reference at ``source_frame``; the result
    holds the same relative poses with the reference at ``new_frame``.
    """
    delta = new_frame @ invert_pose(source_frame)
    return np.einsum("ij,njk->nik", delta, np.asarray(eef_poses, dtype=float))


def slerp_matrices(rot_a: np.ndarray, rot_b: np.ndarray, fraction: float) -> np.ndarray:
    """Rotation ``fraction`` of the way from ``rot_a`` to ``rot_b`` along the shortest arc."""
    relative = matrix_to_rotvec(rot_a.T @ rot_b)
    return rot_a @ rotvec_to_matrix(relative * fraction)


def interpolate_poses(start: np.ndarray, end: np.ndarray, num_steps: int) -> np.ndarray:
    """``num_steps`` poses from just after ``start`` to exactly ``end`` (linear + slerp).

    ``start`` itself is left out: it is where the TCP already is, so commanding it wastes a step.
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    out = np.empty((num_steps, 4, 4))
    for i in range(num_steps):
        fraction = (i + 1) / num_steps
        pos = (1.0 - fraction) * start[:3, 3] + fraction * end[:3, 3]
        out[i] = make_pose(pos, slerp_matrices(start[:3, :3], end[:3, :3], fraction))
    out[-1] = end
    return out


def rotation_angle(rot_a: np.ndarray, rot_b: np.ndarray) -> float:
    """Geodesic angle between two rotations, radians."""
    cos = (np.trace(rot_a.T @ rot_b) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))
