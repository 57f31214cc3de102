"""ACT configurations: ``tiny`` (tests), ``small`` (2-core CPU, ~1 h), ``paper``."""

from __future__ import annotations

from dataclasses import dataclass

from policies.baselines.configuration import BaselineConfig


@dataclass(frozen=True)
class ACTConfig(BaselineConfig):
    #: ACT conditions on the current frame only.
    n_obs_steps: int = 1
    image_widths: tuple[int, ...] = (32, 64, 128)
    d_model: int = 256
    n_heads: int = 8
    ff_dim: int = 1024
    encoder_layers: int = 4
    decoder_layers: int = 1
    vae_encoder_layers: int = 4
    latent_dim: int = 32
    dropout: float = 0.1
    kl_weight: float = 10.0
    lr: float = 1e-5
    weight_decay: float = 1e-4
    augment_shift: int = 4


PRESETS: dict[str, ACTConfig] = {
    "tiny": ACTConfig(image_widths=(8, 16), d_model=32, n_heads=2, ff_dim=64, encoder_layers=1,
                      vae_encoder_layers=1, latent_dim=8, dropout=0.0, batch_size=4, steps=20,
                      lr=1e-3, augment_shift=0, text_encoder="fake"),
    "small": ACTConfig(image_widths=(16, 32, 64), d_model=128, n_heads=4, ff_dim=512,
                       encoder_layers=2, vae_encoder_layers=2, batch_size=16, steps=12_000,
                       lr=1e-4),
    "paper": ACTConfig(image_widths=(64, 128, 256, 512), d_model=512, n_heads=8, ff_dim=3200,
                       encoder_layers=4, decoder_layers=1, vae_encoder_layers=4,
                       batch_size=64, steps=30_000, lr=1e-5),
}
