"""Training targets for policies that predict gripper keypoints (GraphPoint, Point Policy).

A keypoint policy's output is turned into a pose command by a rigid fit, so what it must learn
is where the keypoints of the *commanded* TCP pose lie (the dataset's absolute action), not
where the keypoints were observed later: the operational-space controller trails its target (on
generated CoMani-Mod data the TCP reaches a commanded position about four steps later; the
command leads the TCP by 3.6 cm on average, up to 18 cm), so replaying observed future poses as
commands moves the arm far more slowly than the demonstrations did.
"""

from __future__ import annotations

import torch

from comani.sim.keypoints import reference_keypoints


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
