"""The six gripper keypoints (the GraphPoint *actor*) and pose recovery from them.

Keypoints, in the TCP frame (z along the approach direction, out of the fingers; y along the
finger-opening direction), in this fixed order:

    0 root          (0, 0, -ROOT_DEPTH)           fixed
    1 finger base + (0, +BASE_HALF_WIDTH, -BASE_DEPTH)   fixed
    2 finger base - (0, -BASE_HALF_WIDTH, -BASE_DEPTH)   fixed
    3 fingertip  +  (0, +opening/2, 0)            moves with the opening
    4 fingertip  -  (0, -opening/2, 0)
    5 TCP           (0, 0, 0)

The root and finger bases form a rigid triangle, so the pose is recoverable from keypoints 0-2
alone; the tips and TCP carry the opening (contact geometry), as in the paper.
"""

from __future__ import annotations

import numpy as np

# Measured on robosuite 1.5.2's Panda gripper (TCP = its grip site): the hand flange is 0.097 m
# behind the TCP, the finger bodies' origins 0.0446 m behind it; the fingers open to 0.08 m.
ROOT_DEPTH = 0.097
BASE_DEPTH = 0.0446
BASE_HALF_WIDTH = 0.04
KEYPOINT_NAMES = (
    "root",
    "finger_base_left",
    "finger_base_right",
    "fingertip_left",
    "fingertip_right",
    "tcp",
)
#: Keypoints whose position does not depend on the finger opening (the rigid triangle + TCP).
RIGID_KEYPOINTS = (0, 1, 2, 5)


def reference_keypoints(opening: float) -> np.ndarray:
    """(6, 3) keypoints in the TCP frame for a given fingertip distance (metres)."""
    half = 0.5 * float(opening)
    return np.array(
        [
            [0.0, 0.0, -ROOT_DEPTH],
            [0.0, BASE_HALF_WIDTH, -BASE_DEPTH],
            [0.0, -BASE_HALF_WIDTH, -BASE_DEPTH],
            [0.0, half, 0.0],
            [0.0, -half, 0.0],
            [0.0, 0.0, 0.0],
        ]
    )


def gripper_keypoints(tcp_pos: np.ndarray, tcp_rot: np.ndarray, opening: float) -> np.ndarray:
    """(6, 3) keypoints in the frame that ``tcp_pos``/``tcp_rot`` (3x3) are expressed in."""
    return reference_keypoints(opening) @ np.asarray(tcp_rot).T + np.asarray(tcp_pos)


def kabsch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid transform (R, t) with ``R @ source_i + t ≈ target_i`` (no scaling)."""
    source = np.asarray(source, dtype=float)
    target = np.asarray(target, dtype=float)
    mu_s, mu_t = source.mean(0), target.mean(0)
    h = (source - mu_s).T @ (target - mu_t)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return rot, mu_t - rot @ mu_s
