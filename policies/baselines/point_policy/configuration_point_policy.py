"""Point Policy configurations: ``tiny`` (tests), ``small`` (2-core CPU, ~1 h), ``paper``."""

from __future__ import annotations

from dataclasses import dataclass

from policies.baselines.configuration import BaselineConfig


@dataclass(frozen=True)
class PointPolicyConfig(BaselineConfig):
    #: Frames of point-track history per token (Point Policy feeds tracks, not single frames);
    #: with ``obs_stride`` 10 four frames span the last 1.5 s.
    n_obs_steps: int = 4
    #: Object points kept per role (of the 32 the oracle samples), evenly strided.
    object_points: int = 32
    d_model: int = 128
    n_heads: int = 4
    ff_dim: int = 512
    layers: int = 4
    dropout: float = 0.1
    gripper_weight: float = 1.0
    lr: float = 1e-4
    weight_decay: float = 1e-4


PRESETS: dict[str, PointPolicyConfig] = {
    "tiny": PointPolicyConfig(n_obs_steps=3, object_points=8, d_model=32, n_heads=2, ff_dim=64,
                              layers=1, dropout=0.0, batch_size=4, steps=20, lr=1e-3,
                              text_encoder="fake"),
    "small": PointPolicyConfig(n_obs_steps=4, object_points=16, d_model=128, n_heads=4,
                               ff_dim=256, layers=4, batch_size=16, steps=30_000),
    "paper": PointPolicyConfig(n_obs_steps=4, object_points=32, d_model=256, n_heads=8,
                               ff_dim=1024, layers=6, batch_size=64, steps=30_000),
}
