"""Diffusion Policy baseline: `make_policy` / `train`, as :mod:`policies.registry` names them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from policies.baselines.base import BaselinePolicy, load_baseline, train_baseline
from policies.baselines.diffusion_policy.configuration_diffusion_policy import (
    PRESETS,
    DiffusionPolicyConfig,
)
from policies.baselines.diffusion_policy.modeling_diffusion_policy import DiffusionPolicyModel

POLICY_NAME = "diffusion_policy"


def make_policy(checkpoint: str | Path | None = None, variant: str | None = None,
                **kwargs: Any) -> BaselinePolicy:
    """Load a trained Diffusion Policy (a checkpoint file or training directory)."""
    return load_baseline(POLICY_NAME, DiffusionPolicyModel, PRESETS, DiffusionPolicyConfig,
                         checkpoint, variant, **kwargs)


def train(data: Any, config: str | DiffusionPolicyConfig = "small", steps: int | None = None,
          out_dir: str | Path = "runs/train/diffusion_policy", resume: bool = True,
          variant: str | None = None, **train_overrides: Any) -> Path:
    """Train on CoMani HDF5 file(s); returns the final checkpoint path."""
    return train_baseline(POLICY_NAME, DiffusionPolicyModel, PRESETS, data, config, steps,
                          out_dir, resume, variant, **train_overrides)


__all__ = ["PRESETS", "DiffusionPolicyConfig", "DiffusionPolicyModel", "make_policy", "train"]
