"""The per-episode seeding of every global RNG: done by the worker in its own process, and by an
isolated policy's process for the policy it runs (comani.evaluation.isolation)."""

from __future__ import annotations

import random
import sys

import numpy as np


def seed_everything(seed: int) -> None:
    """Seed every global RNG a policy might draw from, so any worker replays an episode alike."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(seed)
