"""GraphPoint: semantic entity graphs and point trajectories (the paper's method).

``make_policy(checkpoint)`` loads a trained policy; ``make_policy()`` loads a checkpoint that
ships with CoMani: one model per suite as in the paper (:data:`SHIPPED_CHECKPOINTS`, ``small``
config, each trained on its own suite's ID tasks only; CoMani-Seq uses the CoMani-Mod model);
``make_policy(config="small")`` builds an untrained one (latency benchmarks, smoke tests).
Training lives in :mod:`policies.graphpoint.training`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from comani.errors import CoManiFileNotFoundError, CoManiValueError
from policies.graphpoint.configuration_graphpoint import (
    CONFIGS,
    PRESETS,
    VARIANTS,
    GraphPointConfig,
    get_config,
)

if TYPE_CHECKING:
    from policies.graphpoint.modeling_graphpoint import GraphPointModel
    from policies.graphpoint.policy_graphpoint import GraphPointPolicy

#: What this package exports from modules that import torch: loaded on first use, so that its
#: configs and shipped paths (``comani train`` checks, ``comani tasks``) stay light.
_LAZY = {"GraphPointModel": "policies.graphpoint.modeling_graphpoint",
         "GraphPointPolicy": "policies.graphpoint.policy_graphpoint"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


_CHECKPOINTS = Path(__file__).parent / "checkpoints"

#: The model ``comani evaluate --policy graphpoint`` loads for each suite when no checkpoint is
#: given: ``comani train --policy graphpoint --config small`` on that suite's generated ID data
#: only, exported with ``comani export-checkpoint`` (docs/graphpoint.md has the commands).
#: CoMani-Seq runs with the CoMani-Mod model, as in the paper.
SHIPPED_CHECKPOINTS = {"mod": _CHECKPOINTS / "graphpoint-small-mod.pt",
                       "act": _CHECKPOINTS / "graphpoint-small-act.pt",
                       "seq": _CHECKPOINTS / "graphpoint-small-mod.pt"}

#: What ``make_policy()`` loads when nothing names a suite (``comani serve``, scripts).
SHIPPED_CHECKPOINT = SHIPPED_CHECKPOINTS["mod"]

#: The earlier checkpoint trained on CoMani-Mod *and* CoMani-Act ID data (contaminated for Mod
#: OOD, Act OOD and Seq OOD: the leakage guard refuses those). Kept so a clone can see the guard
#: refuse it (tests/test_leakage.py) and re-run the runs in git history that cite it.
MOD_ACT_CHECKPOINT = _CHECKPOINTS / "graphpoint-small-mod-act.pt"

__all__ = ["CONFIGS", "MOD_ACT_CHECKPOINT", "PRESETS", "SHIPPED_CHECKPOINT",
           "SHIPPED_CHECKPOINTS", "VARIANTS", "GraphPointConfig",
           "GraphPointModel", "GraphPointPolicy", "default_checkpoint", "get_config", "load_model",
           "make_policy"]


def load_model(checkpoint: str | Path) -> GraphPointModel:
    """Rebuild a trained model from a checkpoint file (or a run directory: its latest)."""
    from policies.common.language import EmbeddingCache
    from policies.common.normalization import Normalizer
    from policies.common.training import check_compatible, code_version, load_checkpoint
    from policies.graphpoint.modeling_graphpoint import GraphPointModel
    from policies.graphpoint.training import POLICY_NAME

    state = load_checkpoint(checkpoint, policy=POLICY_NAME)
    config = GraphPointConfig.from_dict(state["config"])
    extra = state["extra"]
    model = GraphPointModel(config, EmbeddingCache.from_state_dict(extra["language"]),
                            Normalizer.from_state_dict(extra["normalizer"]))
    check_compatible(state, policy=POLICY_NAME, version=code_version(model),
                     config=config.to_dict())
    model.load_state_dict(state["model"])
    return model


def default_checkpoint(variant: str | None = None, config: str | None = None,
                       suite: str | None = None, **_: Any) -> Path | None:
    """What :func:`make_policy` loads without a checkpoint: the evaluated ``suite``'s shipped
    model for the full variant (CoMani-Mod's when no suite is named), nothing when a ``config``
    (untrained) or a ``variant`` is asked for."""
    if variant is not None or config is not None:
        return None
    return SHIPPED_CHECKPOINTS.get(str(suite or "mod").lower(), SHIPPED_CHECKPOINT)


def make_policy(checkpoint: str | Path | None = None, variant: str | None = None,
                seed: int = 0, device: str | None = None, config: str | None = None,
                threads: int | None = None, encoder_precision: str = "float32",
                freeze: bool = True, **overrides: Any) -> GraphPointPolicy:
    """A :class:`GraphPointPolicy`; ``variant`` must match the checkpoint's when both are given.

    Without a checkpoint and without ``config`` this is the shipped checkpoint (full variant).
    ``threads`` is the torch thread count (default 1 per process, see policies.common.runtime);
    ``device`` is auto, cpu or cuda[:N] (default ``$COMANI_DEVICE``, else cpu).
    ``encoder_precision="bfloat16"`` runs the encoder in bfloat16 (faster on CPUs with bf16
    matrix units; docs/graphpoint.md has the speed and the accuracy cost). ``freeze`` (on by
    default) traces and freezes the encoder and the flow integration with TorchScript on the
    first call (same outputs up to float rounding, much less per-operation overhead at batch
    1); ``freeze=False`` runs them eagerly.
    """
    import torch

    from policies.common.runtime import resolve_device, set_inference_threads
    from policies.graphpoint.modeling_graphpoint import GraphPointModel
    from policies.graphpoint.policy_graphpoint import GraphPointPolicy

    precisions = {"float32": torch.float32, "bfloat16": torch.bfloat16}
    if encoder_precision not in precisions:
        raise CoManiValueError(f"encoder_precision={encoder_precision!r}; choose one of "
                         f"{', '.join(precisions)}")

    set_inference_threads(threads)
    if checkpoint is None:
        checkpoint = default_checkpoint(variant, config)
        if checkpoint is None and config is None:
            raise CoManiValueError(
                f"no checkpoint ships for variant {variant!r}; train one with `comani train "
                f"--policy graphpoint --variant {variant} --data D` and pass --checkpoint")
        if checkpoint is not None and not checkpoint.exists():
            raise CoManiFileNotFoundError(
                f"the shipped GraphPoint checkpoint {checkpoint} is missing; rebuild it "
                "(docs/graphpoint.md) or pass --checkpoint")
    if checkpoint is not None:
        model = load_model(checkpoint)
        if variant is not None and model.config.variant != variant:
            raise CoManiValueError(
                f"checkpoint {checkpoint} is variant {model.config.variant!r}, not {variant!r}; "
                "pass the matching checkpoint or drop --variant")
    else:
        import warnings

        from policies.graphpoint.training import build_language_cache

        warnings.warn("graphpoint: no checkpoint given, using an UNTRAINED model (latency and "
                      "wiring checks only); pass checkpoint=PATH for real results", stacklevel=2)
        cfg = get_config(config or "small", variant, **overrides)
        model = GraphPointModel(cfg, build_language_cache(cfg))
    return GraphPointPolicy(model.to(resolve_device(device)), seed=seed,
                            encoder_dtype=precisions[encoder_precision], freeze=freeze)
