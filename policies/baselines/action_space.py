"""Absolute and delta action spaces, and the exact conversion between them.

The evaluator executes absolute world-frame TCP targets (:mod:`comani.protocol`), so a policy
trained on *delta* actions turns its prediction back into absolute targets itself, from the TCP
pose of the observation it was given. A delta is taken against that one pose for the whole chunk
(``p_k - p_tcp`` and ``R_k R_tcp^T``, world frame), not against the previous step's pose: the
chunk is executed open loop, so the pose it started from is the only one the policy knows, and
the conversion is then exact (no controller lag accumulates along the chunk).

Both spaces are learned in model space, position (3) + 6-D rotation (6) + gripper (1).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from policies.common.keypoint_actions import rotvec_to_matrix

ABSOLUTE, DELTA = "absolute", "delta"
#: Normaliser entry of each action space's model-space actions.
STATS_NAME = {ABSOLUTE: "model_actions", DELTA: "delta_actions"}


def quat_wxyz_to_matrix(quat: torch.Tensor) -> torch.Tensor:
    q = quat / quat.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    w, x, y, z = q.unbind(-1)
    rows = [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]
    return torch.stack(rows, dim=-1).view(*quat.shape[:-1], 3, 3)


def matrix_to_rot6d(matrix: torch.Tensor) -> torch.Tensor:
    """First two columns, (..., 3, 3) -> (..., 6)."""
    return matrix[..., :, :2].transpose(-1, -2).reshape(*matrix.shape[:-2], 6)


def rot6d_to_matrix(rot6d: torch.Tensor) -> torch.Tensor:
    """Gram-Schmidt back to a proper rotation (any 6-vector maps to one)."""
    a, b = rot6d[..., :3], rot6d[..., 3:]
    c1 = torch.nn.functional.normalize(a, dim=-1)
    c2 = torch.nn.functional.normalize(b - (c1 * b).sum(-1, keepdim=True) * c1, dim=-1)
    return torch.stack([c1, c2, torch.cross(c1, c2, dim=-1)], dim=-1)


def current_tcp(obs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 3) position and (B, 3, 3) rotation of the TCP in the last observed frame."""
    return obs["eef_pos"][:, -1], quat_wxyz_to_matrix(obs["eef_quat"][:, -1])


def absolute_to_delta(actions: torch.Tensor, tcp_pos: torch.Tensor,
                      tcp_rot: torch.Tensor) -> torch.Tensor:
    """Absolute dataset actions (B, H, 7) -> delta model actions (B, H, 10) against the TCP
    pose (B, 3), (B, 3, 3)."""
    rotation = rotvec_to_matrix(actions[..., 3:6]) @ tcp_rot[:, None].transpose(-1, -2)
    position = actions[..., :3] - tcp_pos[:, None]
    return torch.cat([position, matrix_to_rot6d(rotation), actions[..., 6:7]], dim=-1)


def delta_to_absolute(delta: torch.Tensor, tcp_pos: torch.Tensor,
                      tcp_rot: torch.Tensor) -> torch.Tensor:
    """Delta model actions (B, H, 10) -> absolute model actions (B, H, 10): the targets the
    evaluator executes, in the absolute space's model encoding."""
    rotation = rot6d_to_matrix(delta[..., 3:9]) @ tcp_rot[:, None]
    position = delta[..., :3] + tcp_pos[:, None]
    return torch.cat([position, matrix_to_rot6d(rotation), delta[..., 9:10]], dim=-1)


def window_deltas(actions: np.ndarray, eef_pos: np.ndarray, eef_quat: np.ndarray,
                  horizon: int) -> np.ndarray:
    """Every delta a training window of one demo can ask for: (T * horizon, 10), the commands
    ``actions[t .. t+horizon-1]`` (clamped at the end, as the windows are) against the TCP of
    frame ``t`` (for the delta space's normalisation statistics)."""
    length = len(actions)
    index = np.clip(np.arange(length)[:, None] + np.arange(horizon), 0, length - 1)
    chunks = torch.as_tensor(actions, dtype=torch.float64)[index]  # (T, H, 7)
    pos = torch.as_tensor(eef_pos, dtype=torch.float64)
    rot = quat_wxyz_to_matrix(torch.as_tensor(eef_quat, dtype=torch.float64))
    return absolute_to_delta(chunks, pos, rot).reshape(-1, 10).numpy()
