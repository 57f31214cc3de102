"""Keypoint policies (GraphPoint, Point Policy): their training target and their action decoding.

A keypoint policy's output is turned into a pose command by a rigid fit, so what it must learn
is where the keypoints of the *commanded* TCP pose lie (the dataset's absolute action), not
where the keypoints were observed later: the operational-space controller trails its target (on
generated CoMani-Mod data the TCP reaches a commanded position about four steps later; the
command leads the TCP by 3.6 cm on average, up to 18 cm), so replaying observed future poses as
commands moves the arm far more slowly than the demonstrations did.
"""

from __future__ import annotations

import numpy as np
import torch

from comani.sim.gripper_keypoints import kabsch, reference_keypoints
from comani.sim.rotations import matrix_to_rotvec


def rotvec_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, (..., 3) -> (..., 3, 3); exact at zero angle."""
    angle = axis_angle.norm(dim=-1, keepdim=True)
    axis = axis_angle / angle.clamp_min(1e-8)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    cross = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1)
    cross = cross.view(*axis.shape[:-1], 3, 3)
    sin, cos = angle.sin()[..., None], angle.cos()[..., None]
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device)
    return eye + sin * cross + (1 - cos) * (cross @ cross)


def commanded_keypoints(actions: torch.Tensor, observed: torch.Tensor,
                        cam_to_world: torch.Tensor) -> torch.Tensor:
    """(B, H, 6, 3) keypoints of the commanded TCP poses, in the camera frame.

    ``actions`` (B, H, 7) are absolute world-frame commands, ``observed`` (B, H, 6, 3) the
    keypoints observed after each command (only their fingertip opening is used: the pose is
    recovered from the rigid keypoints alone, the gripper from its own output), and
    ``cam_to_world`` (B, 4, 4) the camera pose of the current observation.
    """
    actions, observed = actions.float(), observed.float()
    opening = (observed[..., 3, :] - observed[..., 4, :]).norm(dim=-1)  # (B, H)
    local = torch.as_tensor(reference_keypoints(0.0), dtype=torch.float32,
                            device=actions.device).expand(*opening.shape, 6, 3).clone()
    local[..., 3, 1], local[..., 4, 1] = 0.5 * opening, -0.5 * opening
    world = local @ rotvec_to_matrix(actions[..., 3:6]).transpose(-1, -2) + actions[..., None, :3]
    cam_to_world = cam_to_world.float()
    offset = world - cam_to_world[:, None, None, :3, 3]
    return offset @ cam_to_world[:, None, :3, :3]  # R^T (p - t), row vectors


#: Gripper opening range of the Panda (m): the fitted reference's fingertips lie within it.
MAX_OPENING = 0.08


def fit_pose(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(6, 3) predicted keypoints -> (tcp_pos, tcp_rot): the least-squares rigid alignment of
    all six reference keypoints (robot geometry, fingertips at the predicted opening) to them,
    as the paper recovers the pose. Using the fingertips and TCP as well as the rigid triangle
    averages out more prediction noise (docs/graphpoint.md has the measurement)."""
    points = np.asarray(points, dtype=float).reshape(6, 3)
    opening = float(np.clip(np.linalg.norm(points[3] - points[4]), 0.0, MAX_OPENING))
    rot, trans = kabsch(reference_keypoints(opening), points)
    return trans, rot


def keypoints_to_poses(points: np.ndarray, cam_to_world: np.ndarray) -> np.ndarray:
    """(B, H, 6, 3) camera-frame keypoints + (B, 4, 4) extrinsics -> (B, H, 6) world-frame TCP
    position and axis-angle, each the six-keypoint rigid fit (:func:`fit_pose`) of the
    robot-geometry reference keypoints to one step's predicted set."""
    world = (np.einsum("bij,bhkj->bhki", cam_to_world[:, :3, :3], points)
             + cam_to_world[:, None, None, :3, 3])
    b, h = world.shape[:2]
    poses = np.empty((b, h, 6))
    for i in range(b):
        for j in range(h):
            pos, rot = fit_pose(world[i, j])
            poses[i, j, :3] = pos
            poses[i, j, 3:6] = matrix_to_rotvec(rot)
    return poses
