"""ACT (Zhao et al.): a CVAE transformer that predicts an action chunk from image + proprio.

Training encodes the ground-truth chunk (with proprio) into a latent style variable ``z``; the
policy decoder attends over [z, proprio, instruction, image-feature tokens] and emits the chunk
from learned queries; inference uses ``z = 0``. As the paper adapts it, the frozen embedding of
the full instruction is projected into one extra encoder token. L1 reconstruction + weighted KL,
as in ACT. Each camera's image (``IMAGE_KEYS``: front and wrist) goes through one shared
small from-scratch CNN of :mod:`policies.common.vision`; their feature maps become image tokens
side by side, each with the 2-D sine positions and a learned embedding of its camera.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from policies.baselines.act.configuration_act import ACTConfig
from policies.baselines.base import (
    IMAGE_KEYS,
    MODEL_ACTION_DIM,
    PROPRIO_DIM,
    PROPRIO_KEYS,
    BaselineModel,
    last_frames,
)
from policies.common.language import EmbeddingCache
from policies.common.normalization import Normalizer
from policies.common.vision import ImageEncoder, images_to_tensor, random_shift


def sine_positions_2d(height: int, width: int, dim: int, device: torch.device) -> torch.Tensor:
    """(height * width, dim) fixed 2-D sinusoidal embedding (half the channels per axis), so
    the image token grid may take any size."""
    quarter = dim // 4
    freqs = torch.exp(-math.log(10000.0) * torch.arange(quarter, device=device) / quarter)
    ys = torch.arange(height, device=device, dtype=torch.float32)[:, None] * freqs
    xs = torch.arange(width, device=device, dtype=torch.float32)[:, None] * freqs
    y_emb = torch.cat([ys.sin(), ys.cos()], -1)[:, None].expand(height, width, -1)
    x_emb = torch.cat([xs.sin(), xs.cos()], -1)[None].expand(height, width, -1)
    out = torch.cat([y_emb, x_emb], -1).reshape(height * width, -1)
    return nn.functional.pad(out, (0, dim - out.shape[-1]))


def _encoder(cfg: ACTConfig, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.n_heads, cfg.ff_dim, cfg.dropout,
                                       batch_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class ACTModel(BaselineModel):
    observation_keys = frozenset({*IMAGE_KEYS, *PROPRIO_KEYS})
    #: 2: two cameras (front + wrist) instead of the shoulder camera's ``rgb``.
    code_version = 2

    def __init__(self, config: ACTConfig, normalizer: Normalizer,
                 embeddings: EmbeddingCache) -> None:
        super().__init__(config, normalizer, embeddings)
        d = config.d_model
        # CVAE encoder over [CLS, proprio, a_1..a_H]
        self.vae_cls = nn.Parameter(torch.zeros(1, 1, d))
        self.vae_proprio = nn.Linear(PROPRIO_DIM, d)
        self.vae_action = nn.Linear(MODEL_ACTION_DIM, d)
        self.vae_positions = nn.Parameter(torch.randn(1, config.horizon + 2, d) * 0.02)
        self.vae_encoder = _encoder(config, config.vae_encoder_layers)
        self.latent_head = nn.Linear(d, 2 * config.latent_dim)
        # policy: [z, proprio, language, image tokens] -> encoder -> decoder(queries)
        self.image_encoder = ImageEncoder(config.image_widths)
        self.image_project = nn.Conv2d(self.image_encoder.channels, d, 1)
        self.camera_embedding = nn.Parameter(torch.randn(len(IMAGE_KEYS), d) * 0.02)
        self.latent_project = nn.Linear(config.latent_dim, d)
        self.proprio_project = nn.Linear(PROPRIO_DIM, d)
        self.language_project = nn.Linear(config.language_dim, d)
        self.token_positions = nn.Parameter(torch.randn(1, 3, d) * 0.02)
        self.encoder = _encoder(config, config.encoder_layers)
        decoder_layer = nn.TransformerDecoderLayer(d, config.n_heads, config.ff_dim,
                                                   config.dropout, batch_first=True)
        self.decoder = nn.TransformerDecoder(decoder_layer, config.decoder_layers)
        self.queries = nn.Parameter(torch.randn(1, config.horizon, d) * 0.02)
        self.action_head = nn.Linear(d, MODEL_ACTION_DIM)

    def encode_latent(self, proprio: torch.Tensor,
                      actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, logvar) of the style variable given the demonstrated chunk."""
        tokens = torch.cat([self.vae_cls.expand(actions.shape[0], -1, -1),
                            self.vae_proprio(proprio)[:, None], self.vae_action(actions)], dim=1)
        out = self.vae_encoder(tokens + self.vae_positions)
        return self.latent_head(out[:, 0]).chunk(2, dim=-1)

    def decode_chunk(self, batch: Mapping[str, Any], latent: torch.Tensor) -> torch.Tensor:
        obs = last_frames(batch["obs"], 1)
        image_tokens = []
        for camera, key in enumerate(IMAGE_KEYS):
            images = images_to_tensor(obs[key][:, 0].to(self.device))
            if self.training:
                images = random_shift(images, self.config.augment_shift)
            fmap = self.image_project(self.image_encoder.feature_map(images))  # (B, d, h, w)
            b, d, h, w = fmap.shape
            image_tokens.append(fmap.flatten(2).transpose(1, 2)
                                + sine_positions_2d(h, w, d, self.device)
                                + self.camera_embedding[camera])
        proprio = self.proprio(batch["obs"])[:, -1]
        extra = torch.stack([self.latent_project(latent), self.proprio_project(proprio),
                             self.language_project(self.language(batch))], dim=1)
        memory = self.encoder(torch.cat([extra + self.token_positions, *image_tokens], dim=1))
        out = self.decoder(self.queries.expand(b, -1, -1), memory)
        return self.action_head(out)

    def compute_loss(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        target = self.target_actions(batch)
        mu, logvar = self.encode_latent(self.proprio(batch["obs"])[:, -1], target)
        latent = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        predicted = self.decode_chunk(batch, latent)
        l1 = (predicted - target).abs().mean()
        kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()
        loss = l1 + self.config.kl_weight * kl
        return loss, {"l1": float(l1.detach()), "kl": float(kl.detach())}

    @torch.no_grad()
    def predict_actions(self, batch: Mapping[str, Any],
                        generator: torch.Generator | None = None) -> np.ndarray:
        """Deterministic (``generator`` is accepted for the common interface and unused)."""
        b = batch["language"].shape[0] if "language" in batch else len(
            batch["task"]["instruction"])
        latent = torch.zeros(b, self.config.latent_dim, device=self.device)
        return self.decode(self.decode_chunk(batch, latent), batch["obs"])
