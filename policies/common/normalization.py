"""Feature normalisation shared by GraphPoint and the baselines.

A :class:`Normalizer` holds per-feature statistics for named arrays (``"actions"``,
``"points"``, ...), maps them to a well-conditioned range for training and back for execution,
and serialises to plain lists so a checkpoint carries it (inference must use the training
statistics, never recompute them).

Modes:

* ``meanstd`` - per trailing dimension, ``(x - mean) / std``.
* ``minmax`` - per trailing dimension, to ``[-1, 1]`` (diffusion baselines clip to this range).
* ``scale`` - one mean per dimension but a single shared std, so 3-D geometry keeps its shape
  (isotropic), which point-based models want.
* ``identity`` - nothing (an untrained model, or features that are already normalised).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, TypeVar

import numpy as np
import torch

from comani.errors import CoManiValueError

Mode = Literal["meanstd", "minmax", "scale", "identity"]
ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)

#: Floor on a spread, so a constant feature (a gripper that never moves) does not divide by ~0.
MIN_SPREAD = 1e-4


@dataclass
class FeatureStats:
    """Statistics of one named feature; ``offset``/``spread`` have the feature's trailing shape."""

    mode: Mode
    offset: np.ndarray
    spread: np.ndarray

    @classmethod
    def fit(cls, values: np.ndarray, mode: Mode, dims: int = 1) -> FeatureStats:
        """Fit on ``values`` whose last ``dims`` axes are the feature (the rest are samples)."""
        values = np.asarray(values, dtype=np.float64)
        if values.ndim < dims or values.size == 0:
            raise ValueError(f"cannot fit {mode} statistics on an array of shape {values.shape}")
        feature_shape = values.shape[values.ndim - dims:]
        flat = values.reshape(-1, *feature_shape)
        if mode == "identity":
            offset, spread = np.zeros(feature_shape), np.ones(feature_shape)
        elif mode == "meanstd":
            offset, spread = flat.mean(0), flat.std(0)
        elif mode == "minmax":
            low, high = flat.min(0), flat.max(0)
            offset, spread = (high + low) / 2, (high - low) / 2
        elif mode == "scale":
            offset = flat.mean(0)
            spread = np.full(feature_shape, (flat - offset).std())
        else:
            raise CoManiValueError(
                f"unknown normalisation mode {mode!r}; use meanstd, minmax, scale "
                "or identity"
            )
        spread = np.maximum(spread, MIN_SPREAD)
        return cls(mode, offset.astype(np.float32), spread.astype(np.float32))

    def _as(self, like: ArrayT) -> tuple[ArrayT, ArrayT]:
        if isinstance(like, torch.Tensor):
            return (torch.as_tensor(self.offset, dtype=like.dtype, device=like.device),
                    torch.as_tensor(self.spread, dtype=like.dtype, device=like.device))
        return self.offset, self.spread

    def normalize(self, x: ArrayT) -> ArrayT:
        offset, spread = self._as(x)
        return (x - offset) / spread

    def unnormalize(self, x: ArrayT) -> ArrayT:
        offset, spread = self._as(x)
        return x * spread + offset


class Normalizer:
    """Named :class:`FeatureStats`, with a checkpoint-friendly ``state_dict``."""

    def __init__(self, stats: dict[str, FeatureStats] | None = None) -> None:
        self.stats: dict[str, FeatureStats] = dict(stats or {})

    def fit(self, name: str, values: np.ndarray, mode: Mode = "meanstd", dims: int = 1) -> None:
        self.stats[name] = FeatureStats.fit(values, mode, dims)

    def _get(self, name: str) -> FeatureStats:
        try:
            return self.stats[name]
        except KeyError:
            raise KeyError(f"no normalisation statistics for {name!r} (have: "
                           f"{', '.join(sorted(self.stats)) or 'none'}); fit them first") from None

    def normalize(self, name: str, x: ArrayT) -> ArrayT:
        return self._get(name).normalize(x)

    def unnormalize(self, name: str, x: ArrayT) -> ArrayT:
        return self._get(name).unnormalize(x)

    def __contains__(self, name: str) -> bool:
        return name in self.stats

    def state_dict(self) -> dict[str, dict[str, object]]:
        return {name: {"mode": s.mode, "offset": s.offset.tolist(), "spread": s.spread.tolist()}
                for name, s in self.stats.items()}

    @classmethod
    def from_state_dict(cls, state: dict[str, dict[str, object]]) -> Normalizer:
        return cls({
            name: FeatureStats(entry["mode"], np.asarray(entry["offset"], dtype=np.float32),
                               np.asarray(entry["spread"], dtype=np.float32))
            for name, entry in state.items()
        })
