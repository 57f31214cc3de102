"""The per-episode seeding of every global RNG: done by the worker in its own process, and by an
isolated policy's process for the policy it runs (comani.evaluation.isolation). A batched worker
(comani.evaluation.batch) interleaves episodes in one process, so it also keeps each episode's
own state of those RNGs (:class:`RngState`) and swaps it in whenever that episode runs."""

from __future__ import annotations

import random
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np


def seed_everything(seed: int) -> None:
    """Seed every global RNG a policy might draw from, so any worker replays an episode alike."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(seed)


@dataclass(frozen=True)
class RngState:
    """A snapshot of every global RNG :func:`seed_everything` seeds (torch's only once it is
    imported; CUDA's only once CUDA is initialised, which capturing never does)."""

    python: Any
    numpy: Any
    torch: Any = None
    cuda: Any = None

    @classmethod
    def capture(cls) -> RngState:
        torch = sys.modules.get("torch")
        cuda = None
        if torch is not None and torch.cuda.is_initialized():
            cuda = torch.cuda.get_rng_state_all()
        return cls(random.getstate(), np.random.get_state(),
                   torch.get_rng_state() if torch is not None else None, cuda)

    def restore(self) -> None:
        random.setstate(self.python)
        np.random.set_state(self.numpy)
        torch = sys.modules.get("torch")
        if torch is not None and self.torch is not None:
            torch.set_rng_state(self.torch)
        if torch is not None and self.cuda is not None:
            torch.cuda.set_rng_state_all(self.cuda)
