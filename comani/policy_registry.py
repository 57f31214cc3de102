"""Policies and trainers by name: the benchmark's registry, which method packages register into.

Every entry is a ``"module:callable"`` string, imported only when that policy is built, so the
benchmark never depends on a method (``tests/test_architecture.py``) and ``comani tasks`` never
imports torch. Names come from three places:

* the built-in table below: the methods that ship in the ``comani`` distribution (GraphPoint,
  the baselines, the remote adapter) and the scripted expert;
* installed distributions, through the entry-point groups of :data:`ENTRY_POINT_GROUPS`
  (``[project.entry-points."comani.policies"] my_policy = "my_pkg.policy:make_policy"``): read
  as strings on the first name the tables lack, so a plugin's name works in every worker
  process without importing the plugin;
* :func:`register_policy` at run time (in the process that builds the policy).

Anything else of the form ``my_pkg.my_module:make_policy`` is imported as given.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from typing import Any

from comani.errors import CoManiError, CoManiValueError
from comani.importing import load_target

#: name -> factory ``make_policy(checkpoint=None, variant=None, **kwargs) -> Policy``
POLICIES: dict[str, str] = {
    "scripted": "comani.experts:make_policy",
    "graphpoint": "policies.graphpoint:make_policy",
    "dp3": "policies.baselines.dp3:make_policy",
    "point_policy": "policies.baselines.point_policy:make_policy",
    "act": "policies.baselines.act:make_policy",
    "diffusion_policy": "policies.baselines.diffusion_policy:make_policy",
    "point_bridge": "policies.baselines.point_bridge:make_policy",
    "cbf": "policies.baselines.cbf:make_policy",
    "remote": "policies.remote:make_policy",
}

#: name -> ``train(data, config, steps, out_dir, resume, variant) -> checkpoint path``
TRAINERS: dict[str, str] = {
    "graphpoint": "policies.graphpoint.training:train",
    "dp3": "policies.baselines.dp3:train",
    "point_policy": "policies.baselines.point_policy:train",
    "act": "policies.baselines.act:train",
    "diffusion_policy": "policies.baselines.diffusion_policy:train",
    "point_bridge": "policies.baselines.point_bridge:train",
    "cbf": "policies.baselines.cbf:train",
}

#: name -> ``default_checkpoint(variant=None, **kwargs) -> path | None``: the checkpoint its
#: factory loads when given none, so that run records name (and hash) the weights a run used
#: even when the user did not say.
DEFAULT_CHECKPOINTS: dict[str, str] = {
    "graphpoint": "policies.graphpoint:default_checkpoint",
    # every baseline package answers from its spec (the model shipped for the suite, if any)
    **{name: target.replace(":make_policy", ":default_checkpoint")
       for name, target in POLICIES.items() if target.startswith("policies.baselines.")},
}

#: name -> ``"module:PRESETS"``: a trainable policy's named configs (``tiny``, ``small``,
#: ``paper``, ...), in a module that imports no torch, so that ``comani train`` checks
#: ``--config``, ``--set`` and ``--action-space`` against them before any data loads.
CONFIGS: dict[str, str] = {
    "graphpoint": "policies.graphpoint.configuration_graphpoint:PRESETS",
    **{name: f"policies.baselines.{name}.configuration_{name}:PRESETS"
       for name, target in POLICIES.items() if target.startswith("policies.baselines.")},
}

#: Registered policies that learn nothing (their records say "none", not "unknown").
UNTRAINED_POLICIES = frozenset({"scripted"})

#: Entry-point group -> the table its entries (name = "module:callable") extend.
ENTRY_POINT_GROUPS: dict[str, dict[str, str]] = {
    "comani.policies": POLICIES,
    "comani.trainers": TRAINERS,
    "comani.default_checkpoints": DEFAULT_CHECKPOINTS,
    "comani.configs": CONFIGS,
}

_entry_points_read = False


class UnknownPolicyError(CoManiError, LookupError):
    """A policy name that is neither registered nor an importable ``module:callable``."""


def register_policy(name: str, target: str, trainer: str | None = None,
                    default_checkpoint: str | None = None, configs: str | None = None) -> None:
    """Add a policy under ``name`` (``target``, ``trainer``, ``default_checkpoint`` and
    ``configs`` are ``"module:attribute"`` strings, see the tables above)."""
    POLICIES[name] = target
    if trainer:
        TRAINERS[name] = trainer
    if default_checkpoint:
        DEFAULT_CHECKPOINTS[name] = default_checkpoint
    if configs:
        CONFIGS[name] = configs


def read_entry_points() -> None:
    """Add the installed distributions' entry points to the tables (once; a name already in a
    table keeps its entry). Scanning every distribution's metadata takes a noticeable fraction
    of a second, so it happens only when a name is missing or the full list is asked for."""
    global _entry_points_read
    if _entry_points_read:
        return
    from importlib.metadata import entry_points

    for group, table in ENTRY_POINT_GROUPS.items():
        for entry in entry_points(group=group):
            table.setdefault(entry.name, entry.value)
    _entry_points_read = True


def policy_names() -> list[str]:
    """Every policy name: built in, registered and installed as entry points."""
    read_entry_points()
    return list(POLICIES)


def trainer_names() -> list[str]:
    """Every trainable policy name."""
    read_entry_points()
    return list(TRAINERS)


def _lookup(spec: str, table: dict[str, str]) -> str | None:
    if spec not in table and ":" not in spec:  # an import path is never an entry-point name
        read_entry_points()
    return table.get(spec)


def _load(target: str) -> Callable[..., Any]:
    try:
        return load_target(target)
    except LookupError as exc:
        raise UnknownPolicyError(str(exc)) from None


def default_checkpoint(spec: str, variant: str | None = None, **kwargs: Any) -> str | None:
    """The checkpoint policy ``spec`` loads when built with ``variant`` and factory ``kwargs``
    (passed through to the policy's own ``default_checkpoint``) but no checkpoint (None: it
    needs no weights, or says nothing about them). The evaluator passes ``suite=`` (mod, act,
    seq) so that a method can ship one model per suite; a plugin's function takes ``**kwargs``."""
    target = _lookup(spec, DEFAULT_CHECKPOINTS)
    found = _load(target)(variant=variant, **kwargs) if target else None
    return None if found is None else str(found)


def resolve(spec: str, table: dict[str, str], what: str) -> Callable[..., Any]:
    """The callable behind ``spec``: a name in ``table`` or a ``module:callable`` path."""
    target = _lookup(spec, table)
    if target is not None:
        return _load(target)
    if ":" in spec:
        try:
            return _load(spec)
        except ModuleNotFoundError as exc:
            raise UnknownPolicyError(f"cannot import {spec!r}: {exc}") from exc
    raise UnknownPolicyError(
        f"unknown {what} {spec!r}; choose one of: {', '.join(sorted(table))}, "
        "or give an import path such as my_pkg.my_module:make_policy"
    )


def parse_policy_args(pairs: list[str], option: str = "--policy-arg") -> dict[str, Any]:
    """``--policy-arg`` pairs ``["url=ws://h:8000", "temperature=0.5"]`` -> ``make_policy``
    kwargs (values read as JSON when they can; ``option`` names the flag in errors)."""
    kwargs: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise CoManiValueError(f"{option} needs KEY=VALUE, got {pair!r}")
        try:
            kwargs[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            kwargs[key.strip()] = value
    return kwargs


def config_presets(spec: str) -> Mapping[str, Any] | None:
    """The named configs of policy ``spec`` (None: it registers none, e.g. an import path, whose
    trainer checks its own)."""
    target = _lookup(spec, CONFIGS)
    return _load(target) if target else None


def make_policy(spec: str, **kwargs: Any) -> Any:
    """Build a policy from a registered name or an import path."""
    return resolve(spec, POLICIES, "policy")(**kwargs)


def get_trainer(spec: str) -> Callable[..., Any]:
    """The trainer behind a registered name or an import path."""
    return resolve(spec, TRAINERS, "trainable policy")
