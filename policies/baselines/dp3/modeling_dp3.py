"""DP3 (Ze et al., 3D Diffusion Policy): scene point cloud + proprio -> DDPM over actions.

The DP3 encoder is deliberately simple: a per-point MLP with LayerNorm, max-pooled over the
cloud, then projected to a compact feature. The cloud is used in the camera frame, unnormalised,
as DP3 does. As the paper adapts it, the frozen embedding of the full instruction is concatenated
to the global condition, so it reaches the U-Net through the same FiLM path as the observations.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from policies.baselines.base import (
    PROPRIO_DIM,
    PROPRIO_KEYS,
    DiffusionBaselineModel,
    last_frames,
)
from policies.baselines.dp3.configuration_dp3 import DP3Config
from policies.common.language import EmbeddingCache
from policies.common.normalization import Normalizer


class PointCloudEncoder(nn.Module):
    """Per-point MLP (Linear-LayerNorm-ReLU), max-pool, projection: (N, P, 3) -> (N, out)."""

    def __init__(self, widths: tuple[int, ...], out_dim: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for w_in, w_out in zip((3, *widths[:-1]), widths, strict=True):
            layers += [nn.Linear(w_in, w_out), nn.LayerNorm(w_out), nn.ReLU()]
        self.point_mlp = nn.Sequential(*layers)
        self.project = nn.Sequential(nn.Linear(widths[-1], out_dim), nn.LayerNorm(out_dim))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.project(self.point_mlp(points).max(dim=-2).values)


def subsample_points(points: torch.Tensor, count: int, training: bool) -> torch.Tensor:
    """Keep ``count`` points of (..., P, 3): random while training (augmentation), strided
    otherwise (deterministic evaluation)."""
    total = points.shape[-2]
    if total <= count:
        return points
    if training:
        index = torch.randperm(total, device=points.device)[:count]
    else:
        index = torch.linspace(0, total - 1, count, device=points.device).long()
    return points[..., index, :]


class DP3Model(DiffusionBaselineModel):
    observation_keys = frozenset({"scene_points", *PROPRIO_KEYS})
    #: 2: the cloud is fused from the front and wrist cameras (was the shoulder camera's alone).
    code_version = 2

    def __init__(self, config: DP3Config, normalizer: Normalizer,
                 embeddings: EmbeddingCache) -> None:
        super().__init__(config, normalizer, embeddings)
        self.point_encoder = PointCloudEncoder(config.point_widths, config.point_feature_dim)
        self.proprio_encoder = nn.Sequential(nn.Linear(PROPRIO_DIM, config.proprio_feature_dim),
                                             nn.ReLU(),
                                             nn.Linear(config.proprio_feature_dim,
                                                       config.proprio_feature_dim))
        frame_dim = config.point_feature_dim + config.proprio_feature_dim
        cond_dim = config.n_obs_steps * frame_dim + config.language_dim
        self.build_denoiser(cond_dim)

    def global_condition(self, batch: Mapping[str, Any]) -> torch.Tensor:
        obs = last_frames(batch["obs"], self.config.n_obs_steps)
        points = obs["scene_points"].float().to(self.device)  # (B, T, P, 3)
        points = subsample_points(points, self.config.num_points, self.training)
        per_frame = torch.cat([self.point_encoder(points),
                               self.proprio_encoder(self.proprio(batch["obs"]))], dim=-1)
        return torch.cat([per_frame.flatten(1), self.language(batch)], dim=-1)
