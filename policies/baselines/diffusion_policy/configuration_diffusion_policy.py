"""Diffusion Policy configurations: ``tiny`` (tests), ``small`` (2-core CPU, ~1 h), ``paper``."""

from __future__ import annotations

from dataclasses import dataclass

from policies.baselines.configuration import DiffusionBaselineConfig


@dataclass(frozen=True)
class DiffusionPolicyConfig(DiffusionBaselineConfig):
    n_obs_steps: int = 2
    image_widths: tuple[int, ...] = (32, 64, 128)
    image_feature_dim: int = 64
    lr: float = 1e-4
    augment_shift: int = 4
    #: The clean chunk, not Diffusion Policy's released ε: trained from scratch at ``small``
    #: the ε-model did not fit its own data (docs/baselines.md, "Diffusion Policy's first run";
    #: ``comani train --set prediction_type=epsilon`` trains it).
    prediction_type: str = "sample"


PRESETS: dict[str, DiffusionPolicyConfig] = {
    "tiny": DiffusionPolicyConfig(image_widths=(8, 16), image_feature_dim=16, down_dims=(32, 64),
                                  batch_size=4, steps=20, lr=1e-3, num_inference_steps=4,
                                  augment_shift=0, text_encoder="fake"),
    "small": DiffusionPolicyConfig(image_widths=(16, 32, 64), image_feature_dim=64,
                                   down_dims=(64, 128, 256), batch_size=16, steps=8_000),
    # ResNet-18 stage widths and DP's own U-Net widths (the original CNN-based DP)
    "paper": DiffusionPolicyConfig(image_widths=(64, 128, 256, 512), image_feature_dim=64,
                                   down_dims=(256, 512, 1024), batch_size=64, steps=30_000),
}
