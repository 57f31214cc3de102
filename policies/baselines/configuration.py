"""The configuration every baseline shares, without torch (so configs can be read, listed and
checked by name without loading a network; LeRobot keeps its configs apart for the same reason).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from comani.errors import CoManiValueError
from policies.common.config import (  # noqa: F401  (re-exported: older imports)
    ConfigT,
    PolicyConfig,
    pick_config,
)

#: Config fields that are optimisation settings (they go to the shared TrainConfig).
OPTIMISATION_FIELDS = frozenset({"batch_size", "steps", "lr", "weight_decay", "grad_clip", "seed"})

#: What a model's action head predicts: ``absolute`` world-frame TCP targets, or ``delta``:
#: targets relative to the TCP pose of the current observation (see
#: :mod:`policies.baselines.action_space`). The evaluator always executes absolute targets.
ACTION_SPACES = ("absolute", "delta")


@dataclass(frozen=True)
class BaselineConfig(PolicyConfig):
    """Fields every baseline has; each policy subclasses it with its architecture fields (the
    observation window, ``n_obs_steps``/``obs_stride``/``horizon``, is every policy's)."""

    batch_size: int = 16
    steps: int = 1000
    lr: float = 1e-4
    weight_decay: float = 1e-6
    grad_clip: float = 1.0
    text_encoder: str = "minilm"
    language_dim: int = 384
    seed: int = 0
    #: One of :data:`ACTION_SPACES`; each baseline defaults to what the paper ran it with.
    action_space: str = "absolute"

    def __post_init__(self) -> None:
        if self.action_space not in ACTION_SPACES:
            raise CoManiValueError(f"unknown action_space {self.action_space!r}; choose one of: "
                                   f"{', '.join(ACTION_SPACES)}")

    def model_dict(self) -> dict[str, Any]:
        """What defines the network (checkpoints are checked against it); optimisation fields
        are left out so ``--steps`` can change on resume."""
        return {k: v for k, v in asdict(self).items() if k not in OPTIMISATION_FIELDS}
