"""Point Bridge configurations: ``tiny`` (tests), ``small`` (2-core CPU), ``paper``."""

from __future__ import annotations

from dataclasses import dataclass

from policies.baselines.configuration import BaselineConfig


@dataclass(frozen=True)
class PointBridgeConfig(BaselineConfig):
    #: Frames of history (BAKU-style trunks read a short history of observation tokens).
    n_obs_steps: int = 2
    #: Object points kept per entity (of the 32 the perception gives), evenly strided.
    object_points: int = 32
    #: Per-point MLP widths of the point-set encoder (one token per entity and frame).
    point_widths: tuple[int, ...] = (64, 128)
    d_model: int = 128
    n_heads: int = 4
    ff_dim: int = 512
    layers: int = 4
    dropout: float = 0.1
    #: Hidden width of the MLP action head.
    head_dim: int = 256
    lr: float = 1e-4
    weight_decay: float = 1e-4


PRESETS: dict[str, PointBridgeConfig] = {
    "tiny": PointBridgeConfig(object_points=8, point_widths=(16, 32), d_model=32, n_heads=2,
                              ff_dim=64, layers=1, dropout=0.0, head_dim=32, batch_size=4,
                              steps=20, lr=1e-3, text_encoder="fake"),
    "small": PointBridgeConfig(object_points=16, point_widths=(64, 128), d_model=128, n_heads=4,
                               ff_dim=256, layers=4, head_dim=256, batch_size=16, steps=30_000),
    "paper": PointBridgeConfig(object_points=32, point_widths=(64, 128, 256), d_model=256,
                               n_heads=8, ff_dim=1024, layers=6, head_dim=512, batch_size=64,
                               steps=30_000),
}
