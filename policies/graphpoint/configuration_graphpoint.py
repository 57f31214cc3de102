"""GraphPoint configuration: named sizes (``paper``, ``small``, ``tiny``) and the paper's ablation
variants (Table V) as switches on one dataclass, so a checkpoint's config says exactly which
model it is.

Sizes:

* ``paper`` - the paper's model: d=256, eight Local/Global pairs (Eq. 2 indexes Local_i and
  Global_i by one i, "after eight layers"; ``enc_layers`` counts both kinds, so 16), 6 decoder
  layers, 32 points per entity, batch 64, 30k steps. A GPU job.
* ``paper-4pairs`` - the same with four pairs (``enc_layers=8``): what ``paper`` was before
  it followed Eq. (2); about half the encoder cost (about 8 s per step on this project's
  2-core CPUs).
* ``small`` - sized to train on a 2-core CPU in about an hour: d=128, 4 + 2 layers, 16 points,
  batch 16, 15k steps (measured ~0.2 s/step; see docs/graphpoint.md).
* ``tiny`` - for tests: d=32, 2 + 1 layers, 8 points, 4 history frames, the fake text encoder.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from comani.errors import CoManiValueError
from policies.common.config import PolicyConfig, pick_config

Connectivity = Literal["chain", "full"]
Language = Literal["factored", "raw", "none"]
Coords = Literal["relative", "absolute"]
Output = Literal["points", "delta"]


@dataclass(frozen=True)
class GraphPointConfig(PolicyConfig):
    # -- architecture ----------------------------------------------------------------------
    d_model: int = 256
    n_heads: int = 8
    #: Local + Global layers in all (they alternate, so pairs = enc_layers / 2).
    enc_layers: int = 16
    dec_layers: int = 6
    ff_mult: int = 4
    #: Current frame + 9 history frames (older checkpoints call it ``n_obs``). ``obs_stride``
    #: (10: the policy keeps one frame per infer() call, and the evaluator executes the whole
    #: 10-action chunk per call) and ``horizon`` (H = 10 future steps) are the base's.
    n_obs_steps: int = 10
    n_points: int = 32  # points per patient / target set fed to the model
    n_cls: int = 4  # learned CLS tokens per entity per frame
    lang_dim: int = 384
    text_encoder: str = "minilm"
    flow_steps: int = 10
    progress_weight: float = 0.1
    # -- ablation switches (paper Table V) -------------------------------------------------
    rpc_prob: float = 0.05  # role-aware point collapse probability per set (0 = off)
    rpc_nearest: int = 4  # patient collapses to the mean of this many points nearest the TCP
    connectivity: Connectivity = "chain"
    merged_entities: bool = False
    language: Language = "factored"
    coords: Coords = "relative"
    output: Output = "points"
    # -- training defaults -----------------------------------------------------------------
    batch_size: int = 64
    steps: int = 30_000
    lr: float = 1e-4
    warmup_steps: int = 500
    save_every: int = 1000
    threads: int | None = None
    # -- bookkeeping -----------------------------------------------------------------------
    name: str = "paper"
    variant: str | None = None

    def __post_init__(self) -> None:
        if self.d_model % self.n_heads:
            raise CoManiValueError(
                f"d_model {self.d_model} is not divisible by n_heads {self.n_heads}"
            )
        checks = {"connectivity": ("chain", "full"), "language": ("factored", "raw", "none"),
                  "coords": ("relative", "absolute"), "output": ("points", "delta")}
        for key, allowed in checks.items():
            if getattr(self, key) not in allowed:
                raise CoManiValueError(f"{key}={getattr(self, key)!r}; choose one of {allowed}")
        if self.enc_layers < 2 or self.enc_layers % 2:
            raise CoManiValueError(
                f"enc_layers={self.enc_layers}: encoder layers alternate Local and "
                "Global blocks, so give an even number >= 2"
            )
        if not 1 <= self.n_points <= 32:
            raise CoManiValueError(
                f"n_points={self.n_points}: the dataset stores 32 points per entity"
            )

    @property
    def target_dim(self) -> int:
        """Per-step output: 6 keypoints x xyz + gripper, or a 7-d Cartesian delta action."""
        return 19 if self.output == "points" else 7



PRESETS: dict[str, GraphPointConfig] = {
    "paper": GraphPointConfig(),
    "paper-4pairs": GraphPointConfig(enc_layers=8, name="paper-4pairs"),
    "small": GraphPointConfig(d_model=128, n_heads=4, enc_layers=4, dec_layers=2, n_points=16,
                              batch_size=16, steps=15_000, lr=3e-4, threads=1, name="small"),
    "tiny": GraphPointConfig(d_model=32, n_heads=2, enc_layers=2, dec_layers=1,
                             n_obs_steps=4, n_points=8, n_cls=2, text_encoder="fake",
                             batch_size=8, steps=200, lr=1e-3, warmup_steps=0, save_every=100,
                             threads=1, name="tiny"),
}

#: The named sizes under their earlier name.
CONFIGS = PRESETS

#: Paper Table V rows, as config overrides.
VARIANTS: dict[str, dict[str, Any]] = {
    "no_rpc": {"rpc_prob": 0.0},
    "full_connectivity": {"connectivity": "full"},
    "merged_entities": {"merged_entities": True},
    "raw_language": {"language": "raw"},
    "no_language": {"language": "none"},
    "absolute_coords": {"coords": "absolute"},
    "delta_actions": {"output": "delta"},
}


def get_config(name: str | GraphPointConfig = "small", variant: str | None = None,
               **overrides: Any) -> GraphPointConfig:
    """A named size, with an ablation variant and field overrides applied on top."""
    config = pick_config(PRESETS, name)
    if variant:
        try:
            overrides = {**VARIANTS[variant], **overrides, "variant": variant}
        except KeyError:
            raise CoManiValueError(f"unknown GraphPoint variant {variant!r}; choose one of: "
                                   f"{', '.join(VARIANTS)}") from None
    return pick_config(PRESETS, config, **overrides)
