"""DP3 baseline: `make_policy` / `train` as registered in :mod:`policies.registry`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from policies.baselines.base import BaselinePolicy, load_baseline, train_baseline
from policies.baselines.dp3.configuration_dp3 import PRESETS, DP3Config
from policies.baselines.dp3.modeling_dp3 import DP3Model

POLICY_NAME = "dp3"


def make_policy(checkpoint: str | Path | None = None, variant: str | None = None,
                **kwargs: Any) -> BaselinePolicy:
    """Load a trained DP3 (a checkpoint file or training directory)."""
    return load_baseline(POLICY_NAME, DP3Model, PRESETS, DP3Config,
                         checkpoint, variant, **kwargs)


def train(data: Any, config: str | DP3Config = "small", steps: int | None = None,
          out_dir: str | Path = "runs/train/dp3", resume: bool = True,
          variant: str | None = None, **train_overrides: Any) -> Path:
    """Train on CoMani HDF5 file(s); returns the final checkpoint path."""
    return train_baseline(POLICY_NAME, DP3Model, PRESETS, data, config, steps,
                          out_dir, resume, variant, **train_overrides)


__all__ = ["PRESETS", "DP3Config", "DP3Model", "make_policy", "train"]
