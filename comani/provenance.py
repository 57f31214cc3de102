"""Checkpoint provenance as the benchmark reads it, and the evaluation's leakage guard.

Training writes which tasks (as subtask graphs) and which dataset files a model saw into every
checkpoint (``policies.common.provenance.dataset_provenance``); ``comani evaluate`` reads it
back (:func:`checkpoint_provenance`) and refuses OOD tasks whose graph was trained on
(:func:`guard`; the graph logic is :mod:`comani.tasks.leakage`). A checkpoint trained before
provenance existed can carry it in a sidecar ``<name>.provenance.json`` keyed by the
checkpoint's SHA-256, so the weights file, and the hash that committed records cite, stay
unchanged. This module owns the sidecar format (reader and writer) and the run-directory layout
the evaluator finds a checkpoint in, so the benchmark reads checkpoints without importing the
method packages.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from comani.errors import CoManiError
from comani.paths import REPO_ROOT as REPO_ROOT
from comani.paths import portable_path as portable_path
from comani.policy_registry import UNTRAINED_POLICIES
from comani.sim.perception_spec import PERCEPTION_VERSION
from comani.tasks import Task
from comani.tasks.leakage import (
    TRAINING_DATA_KNOWN,
    TRAINING_DATA_NONE,
    TRAINING_DATA_UNKNOWN,
    LeakageError,
    find_leakage,
    leakage_refusal,
)

SIDECAR_SUFFIX = ".provenance.json"


class PerceptionMismatchError(CoManiError, ValueError):
    """Evaluating a model whose training points another perception version made."""


def sha256_of(path: str | Path) -> str | None:
    """The records' content hash, imported when used: ``comani.evaluation`` loads the rollout
    code (scipy, the experts), which a GPU training machine does not have."""
    from comani.evaluation.records import sha256_of as records_sha256

    return records_sha256(path)


def checkpoint_dir(out_dir: str | Path) -> Path:
    """Where a training run directory keeps its ``step_*.pt`` checkpoints."""
    return Path(out_dir) / "checkpoints"


def latest_checkpoint(out_dir: str | Path) -> Path | None:
    """The highest-step ``step_*.pt`` under ``out_dir/checkpoints`` (None when there is none)."""
    found = sorted(checkpoint_dir(out_dir).glob("step_*.pt"),
                   key=lambda p: int(p.stem.split("_")[1]))
    return found[-1] if found else None


def sidecar_path(checkpoint: str | Path) -> Path:
    path = Path(checkpoint)
    return path.with_name(path.stem + SIDECAR_SUFFIX)


def write_sidecar(checkpoint: str | Path, provenance: Mapping[str, Any]) -> Path:
    """Attach ``provenance`` to an existing checkpoint without rewriting it."""
    out = sidecar_path(checkpoint)
    out.write_text(json.dumps({"checkpoint_sha256": sha256_of(checkpoint),
                               "provenance": dict(provenance)}, indent=2,
                              ensure_ascii=False) + "\n")
    return out


def checkpoint_provenance(checkpoint: str | Path | None) -> dict[str, Any] | None:
    """The provenance of a checkpoint file or run directory; None when it has none (older
    checkpoints, other formats, remote policies). A sidecar counts only for the exact file it
    was written for: a retrained file at the same path does not inherit it."""
    path = _checkpoint_file(checkpoint)
    if path is None:
        return None
    sidecar = sidecar_path(path)
    if sidecar.exists():
        data = json.loads(sidecar.read_text())
        if data.get("checkpoint_sha256") == sha256_of(path):
            return data["provenance"]
    state = _checkpoint_state(path)
    return None if state is None else state.get("provenance")


def _checkpoint_file(checkpoint: str | Path | None) -> Path | None:
    """The file a checkpoint path names (a run directory: its latest step), if there is one."""
    if checkpoint is None:
        return None
    path = Path(checkpoint)
    if path.is_dir():
        path = latest_checkpoint(path)
    return path if path is not None and path.is_file() else None


#: What a checkpoint holds besides the metadata the benchmark reads: not kept in memory.
_WEIGHTS_AND_STATE = frozenset({"model", "optimizer", "scheduler", "torch_rng", "cuda_rng",
                                "extra"})


def _checkpoint_state(path: Path) -> dict[str, Any] | None:
    """The checkpoint's metadata (provenance, steps, lineage, recipe), read-only: the callers
    asking about one file share it."""
    stat = path.stat()
    return _load_metadata(str(path), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=4)
def _load_metadata(path: str, mtime_ns: int, size: int) -> dict[str, Any] | None:
    """One read per file version: the guard asks for its provenance and its training length."""
    try:
        import torch

        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # not a torch checkpoint (a plugin's own format): nothing to read
        return None
    if not isinstance(state, dict):
        return None
    return {key: value for key, value in state.items() if key not in _WEIGHTS_AND_STATE}


def training_length(checkpoint: str | Path | None) -> dict[str, Any] | None:
    """How long the weights trained, as the checkpoint says: ``steps`` over its whole
    warm-start lineage, the last run's ``step`` of its planned ``run_steps``, and, where the
    trainer recorded the named config it followed (``recipe``), that config's name and step
    count. None for checkpoints that do not say (other formats)."""
    path = _checkpoint_file(checkpoint)
    state = None if path is None else _checkpoint_state(path)
    if state is None or not isinstance(state.get("step"), int):
        return None
    steps, lineage = state["step"], state.get("init_from")
    while isinstance(lineage, Mapping):  # each warm start names the step it started from
        steps += int(lineage.get("step") or 0)
        lineage = lineage.get("init_from")
    out: dict[str, Any] = {"steps": steps, "step": state["step"],
                           "run_steps": (state.get("train_config") or {}).get("steps")}
    recipe = state.get("recipe")
    if isinstance(recipe, Mapping):
        out.update(config=recipe.get("config"), recipe_steps=recipe.get("steps"))
    return out


def guard(policy: str, checkpoint: str | Path | None, tasks: Iterable[Task],
          allow_leakage: bool = False, allow_perception_mismatch: bool = False
          ) -> dict[str, Any]:
    """Check the evaluated ``tasks`` against the checkpoint's training data.

    Returns what every record carries: ``training_data`` (known / unknown / none),
    ``trained_on`` (:func:`provenance_summary` and, under ``training``, :func:`training_length`;
    None when unknown), ``allow_leakage`` and
    ``leakage`` (paper index -> the overlaps, as text). Raises
    :class:`~comani.tasks.leakage.LeakageError` (one line naming each overlap) when an OOD
    composition was trained on and ``allow_leakage`` is off, and
    :class:`PerceptionMismatchError` when the training points were perceived by another
    perception version than this CoMani's and ``allow_perception_mismatch`` is off.
    """
    tasks = tuple(tasks)
    provenance = checkpoint_provenance(checkpoint)
    if provenance is None:
        status = (TRAINING_DATA_NONE if policy in UNTRAINED_POLICIES and checkpoint is None
                  else TRAINING_DATA_UNKNOWN)
        return {"training_data": status, "allow_leakage": allow_leakage, "leakage": {},
                "trained_on": None}
    mismatch = perception_mismatch(provenance)
    if mismatch and not allow_perception_mismatch:
        raise PerceptionMismatchError(
            f"{checkpoint} {mismatch}: its points mean something else here. Retrain on data "
            "from this version's `comani generate`, or pass --allow-perception-mismatch to "
            "evaluate it anyway (its records then say so)")
    overlaps = find_leakage(provenance, tasks)
    if overlaps and not allow_leakage:
        raise LeakageError(leakage_refusal(overlaps))
    leakage: dict[str, list[str]] = {}
    for overlap in overlaps:
        leakage.setdefault(str(overlap.evaluated.paper_index.value), []).append(str(overlap))
    trained_on = provenance_summary(provenance)
    length = training_length(checkpoint)
    if length is not None:
        trained_on["training"] = length
    if mismatch:
        trained_on["perception_mismatch"] = mismatch
    return {"training_data": TRAINING_DATA_KNOWN, "allow_leakage": allow_leakage,
            "leakage": leakage, "trained_on": trained_on}


def trained_perception_versions(provenance: Mapping[str, Any]) -> list[int]:
    """The perception versions the training files say made their points (none: not recorded,
    as in checkpoints and datasets from before the field)."""
    return sorted({d["perception_version"] for d in provenance.get("datasets", [])
                   if isinstance(d.get("perception_version"), int)})


def trained_perception_specs(provenance: Mapping[str, Any]) -> list[str]:
    """The ``--perception`` settings the training files say perceived their points (none: not
    recorded, as in files from before the field, which were all perceived with the default)."""
    return sorted({d["perception_spec"] for d in provenance.get("datasets", [])
                   if isinstance(d.get("perception_spec"), str)})


def training_perception(checkpoint: str | Path | None) -> str | None:
    """The ``--perception`` setting a model is evaluated with when none is given: the one its
    training points were perceived with, so train and test perceive alike. None when the
    checkpoint does not say. Raises :class:`PerceptionMismatchError` when its files disagree."""
    provenance = checkpoint_provenance(checkpoint)
    specs = [] if provenance is None else trained_perception_specs(provenance)
    if len(specs) > 1:
        raise PerceptionMismatchError(
            f"{checkpoint} was trained on points perceived in several ways "
            f"({'; '.join(repr(s) for s in specs)}): pass --perception to say which to "
            "evaluate with")
    return specs[0] if specs else None


def perception_mismatch(provenance: Mapping[str, Any]) -> str | None:
    """``"was trained on points of perception v1, this CoMani perceives with v2"``, or None
    when every recorded version is this CoMani's (or none is recorded)."""
    stale = [v for v in trained_perception_versions(provenance) if v != PERCEPTION_VERSION]
    if not stale:
        return None
    return (f"was trained on points of perception {', '.join(f'v{v}' for v in stale)}, this "
            f"CoMani perceives with v{PERCEPTION_VERSION}")


def provenance_summary(provenance: Mapping[str, Any]) -> dict[str, Any]:
    """What a record keeps of a checkpoint's provenance: the trained tasks as ``suite:paper``
    labels and the dataset hashes (the graphs follow from the labels via the registry)."""
    out: dict[str, Any] = {
        "tasks": [f"{t['suite']}:{t['paper_index']}" for t in provenance["trained_tasks"]],
        "datasets": [dict(d) for d in provenance.get("datasets", [])]}
    for key in ("reconstructed", "incomplete"):
        if provenance.get(key):
            out[key] = True
    return out


def record_fields(training: Mapping[str, Any], paper_index: int) -> dict[str, Any]:
    """The fields :func:`guard`'s answer adds to one episode record (its task's overlaps)."""
    return {"training_data": training["training_data"],
            "trained_on": training.get("trained_on"),
            "allow_leakage": bool(training["allow_leakage"]),
            "leakage": list(training["leakage"].get(str(paper_index), []))}
