"""Policies and trainers by name, imported lazily.

Registered names map to ``"module:callable"`` strings so that ``comani tasks`` never imports
torch; anything else of the form ``my_pkg.my_module:make_policy`` is imported as given, so users
plug their own policy in without editing CoMani.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from comani.importing import load_target

#: name -> factory ``make_policy(checkpoint=None, variant=None, **kwargs) -> Policy``
POLICIES: dict[str, str] = {
    "scripted": "comani.experts:make_policy",
    "graphpoint": "policies.graphpoint:make_policy",
    "dp3": "policies.baselines.dp3:make_policy",
    "point_policy": "policies.baselines.point_policy:make_policy",
    "act": "policies.baselines.act:make_policy",
    "diffusion_policy": "policies.baselines.diffusion_policy:make_policy",
    "remote": "policies.remote:make_policy",
}

#: name -> ``train(data, config, steps, out_dir, resume, variant) -> checkpoint path``
TRAINERS: dict[str, str] = {
    "graphpoint": "policies.graphpoint.training:train",
    "dp3": "policies.baselines.dp3:train",
    "point_policy": "policies.baselines.point_policy:train",
    "act": "policies.baselines.act:train",
    "diffusion_policy": "policies.baselines.diffusion_policy:train",
}


class UnknownPolicyError(LookupError):
    pass


def register_policy(name: str, target: str, trainer: str | None = None) -> None:
    """Add a policy under ``name`` (``target`` is ``"module:callable"``)."""
    POLICIES[name] = target
    if trainer:
        TRAINERS[name] = trainer


def _load(target: str) -> Callable[..., Any]:
    try:
        return load_target(target)
    except LookupError as exc:
        raise UnknownPolicyError(str(exc)) from None


def resolve(spec: str, table: dict[str, str], what: str) -> Callable[..., Any]:
    if spec in table:
        return _load(table[spec])
    if ":" in spec:
        try:
            return _load(spec)
        except ModuleNotFoundError as exc:
            raise UnknownPolicyError(f"cannot import {spec!r}: {exc}") from exc
    raise UnknownPolicyError(
        f"unknown {what} {spec!r}; choose one of: {', '.join(sorted(table))}, "
        "or give an import path such as my_pkg.my_module:make_policy"
    )


def make_policy(spec: str, **kwargs: Any) -> Any:
    """Build a policy from a registered name or an import path."""
    return resolve(spec, POLICIES, "policy")(**kwargs)


def get_trainer(spec: str) -> Callable[..., Any]:
    return resolve(spec, TRAINERS, "trainable policy")
