"""Point Policy baseline: `make_policy` / `train` as registered in :mod:`policies.registry`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from policies.baselines.base import BaselinePolicy, load_baseline, train_baseline
from policies.baselines.point_policy.configuration_point_policy import PRESETS, PointPolicyConfig
from policies.baselines.point_policy.modeling_point_policy import PointPolicyModel

POLICY_NAME = "point_policy"


def make_policy(checkpoint: str | Path | None = None, variant: str | None = None,
                **kwargs: Any) -> BaselinePolicy:
    """Load a trained Point Policy (a checkpoint file or training directory)."""
    return load_baseline(POLICY_NAME, PointPolicyModel, PRESETS, PointPolicyConfig,
                         checkpoint, variant, **kwargs)


def train(data: Any, config: str | PointPolicyConfig = "small", steps: int | None = None,
          out_dir: str | Path = "runs/train/point_policy", resume: bool = True,
          variant: str | None = None, **train_overrides: Any) -> Path:
    """Train on CoMani HDF5 file(s); returns the final checkpoint path."""
    return train_baseline(POLICY_NAME, PointPolicyModel, PRESETS, data, config, steps,
                          out_dir, resume, variant, **train_overrides)


__all__ = ["PRESETS", "PointPolicyConfig", "PointPolicyModel", "make_policy", "train"]
