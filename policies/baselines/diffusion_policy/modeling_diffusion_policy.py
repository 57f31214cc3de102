"""Diffusion Policy (Chi et al.): image + proprio history -> DDPM over an action chunk.

Adapted as the paper says: the frozen embedding of the full instruction joins the observation
features in the global condition, which reaches every U-Net block through FiLM. Each camera's
image (``IMAGE_KEYS``: front and wrist) goes through one shared small from-scratch CNN of
:mod:`policies.common.vision` (no pretrained ResNet), their features concatenated per frame.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from policies.baselines.base import (
    IMAGE_KEYS,
    PROPRIO_DIM,
    PROPRIO_KEYS,
    DiffusionBaselineModel,
    last_frames,
)
from policies.baselines.diffusion_policy.configuration_diffusion_policy import (
    DiffusionPolicyConfig,
)
from policies.common.language import EmbeddingCache
from policies.common.normalization import Normalizer
from policies.common.vision import ImageEncoder, images_to_tensor, random_shift


class DiffusionPolicyModel(DiffusionBaselineModel):
    observation_keys = frozenset({*IMAGE_KEYS, *PROPRIO_KEYS})
    #: 2: two cameras (front + wrist) instead of the shoulder camera's ``rgb``.
    code_version = 2

    def __init__(self, config: DiffusionPolicyConfig, normalizer: Normalizer,
                 embeddings: EmbeddingCache) -> None:
        super().__init__(config, normalizer, embeddings)
        self.image_encoder = ImageEncoder(config.image_widths, config.image_feature_dim)
        cond_dim = (config.n_obs_steps * (len(IMAGE_KEYS) * config.image_feature_dim
                                          + PROPRIO_DIM) + config.language_dim)
        self.build_denoiser(cond_dim)

    def global_condition(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """Per-frame image features and proprio, flattened over time, plus the instruction."""
        obs = last_frames(batch["obs"], self.config.n_obs_steps)
        features = []
        for key in IMAGE_KEYS:
            images = images_to_tensor(obs[key].to(self.device))  # (B, T, 3, H, W)
            b, t = images.shape[:2]
            images = images.flatten(0, 1)
            if self.training:
                images = random_shift(images, self.config.augment_shift)
            features.append(self.image_encoder(images).view(b, t, -1))
        per_frame = torch.cat([*features, self.proprio(batch["obs"])], dim=-1)
        return torch.cat([per_frame.flatten(1), self.language(batch)], dim=-1)
