"""ACT baseline: `make_policy` / `train` as registered in :mod:`policies.registry`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from policies.baselines.act.configuration_act import PRESETS, ACTConfig
from policies.baselines.act.modeling_act import ACTModel
from policies.baselines.base import BaselinePolicy, load_baseline, train_baseline

POLICY_NAME = "act"


def make_policy(checkpoint: str | Path | None = None, variant: str | None = None,
                **kwargs: Any) -> BaselinePolicy:
    """Load a trained ACT (a checkpoint file or training directory)."""
    return load_baseline(POLICY_NAME, ACTModel, PRESETS, ACTConfig,
                         checkpoint, variant, **kwargs)


def train(data: Any, config: str | ACTConfig = "small", steps: int | None = None,
          out_dir: str | Path = "runs/train/act", resume: bool = True,
          variant: str | None = None, **train_overrides: Any) -> Path:
    """Train on CoMani HDF5 file(s); returns the final checkpoint path."""
    return train_baseline(POLICY_NAME, ACTModel, PRESETS, data, config, steps,
                          out_dir, resume, variant, **train_overrides)


__all__ = ["PRESETS", "ACTConfig", "ACTModel", "make_policy", "train"]
