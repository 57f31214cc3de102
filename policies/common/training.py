"""The training loop every CoMani policy shares (GraphPoint and the baselines).

A model is any ``torch.nn.Module`` with ``compute_loss(batch) -> (loss, logs)``; the loop does
the rest the same way for all of them, so differences in results come from the models and not
from the recipe: AdamW (the paper's optimiser; no EMA), linear warm-up then cosine decay,
gradient clipping, progress (loss and rate, through comani.progress), periodic checkpoints and
resume under one LOCK per run directory (comani.run_dir).

A checkpoint is one ``torch.save`` dict of plain data (loadable with ``weights_only=True``)::

    format, policy, code_version, config (model config dict), train_config, dataset_hash,
    step, model, optimizer, scheduler, torch_rng, cuda_rng (on CUDA), extra (normaliser,
    language cache, ...), provenance (trained tasks as subtask graphs + dataset SHA-256s, see
    policies.common.provenance; None when the dataset carries no demo metadata)

Resuming, or loading for inference, refuses a checkpoint whose policy, code version, model
config, optimisation settings or dataset differ, naming each difference and the fix. Checkpoints
are written atomically; an unreadable newest one (a crash mid-write from older code, a damaged
disk) is set aside as ``*.corrupt`` and the previous one resumed, with a warning.

``device`` (``auto|cpu|cuda[:N]``) and ``precision`` (bfloat16 autocast) do not change what is
optimised, so a run may resume on another device; checkpoints always load onto the CPU first.
``time_limit_s`` stops a run before a wall-clock deadline with a checkpoint (rerun to continue).
"""

from __future__ import annotations

import functools
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from torch.utils.data import DataLoader, Dataset

from comani import __version__
from comani.errors import CoManiError, CoManiFileNotFoundError, CoManiValueError
from comani.progress import progress_bar
from comani.provenance import checkpoint_dir, latest_checkpoint  # the run layout evaluate reads
from comani.run_dir import (
    Difference,
    RunDirLockedError,
    field_differences,
    run_lock,
    write_atomically,
)
from policies.common.config import upgrade_field_names
from policies.common.dataset import to_device
from policies.common.provenance import dataset_provenance
from policies.common.runtime import resolve_device, resolve_precision

CHECKPOINT_FORMAT = 1
#: The run's settings, rewritten by each call (resumable fields such as ``steps`` may change).
RUN_FILE = "run.json"
#: Train-config fields that may change on resume (they do not change what is being optimised).
RESUMABLE_CHANGES = frozenset({"steps", "save_every", "log_every", "num_workers", "device",
                               "threads", "keep_last", "precision", "time_limit_s"})
#: Exported inference weights are split into files of at most this size (a remote machine's
#: file transfer limit; one file for small models).
DEFAULT_PART_BYTES = 16 * 2**20


class CheckpointMismatchError(CoManiError, ValueError):
    """A checkpoint does not belong to this code, config or dataset (a bad argument, so the CLI
    prints it as one error, not a traceback)."""


class TrainingLockedError(RunDirLockedError):
    """Another training is writing to the same run directory."""


class CheckpointReadError(CoManiError, ValueError):
    """A file that cannot be read as a checkpoint at all (empty, truncated, text, random)."""


class TrainingDivergedError(CoManiError, FloatingPointError, ValueError):
    """The loss became NaN/inf on finite data (one line in the CLI; checkpoints are kept)."""


class TrainableModel(Protocol):
    def compute_loss(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """Scalar training loss and named floats to log."""


@dataclass
class TrainConfig:
    """Optimisation settings (model architecture lives in the model's own config)."""

    steps: int
    batch_size: int
    lr: float = 1e-4
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.95)
    grad_clip: float = 1.0
    warmup_steps: int = 500
    min_lr_ratio: float = 0.1
    save_every: int = 1000
    log_every: int = 25
    keep_last: int = 3
    num_workers: int = 0
    seed: int = 0
    device: str = "cpu"
    threads: int | None = None
    #: ``float32`` or ``bfloat16`` (autocast of the forward pass; ``auto``: bf16 on CUDA only).
    precision: str = "float32"
    #: Stop with a checkpoint before this many seconds of wall clock (None: no limit).
    time_limit_s: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1:
            raise CoManiValueError(
                f"steps={self.steps!r}: train at least 1 step (--steps N, N >= 1)"
            )
        if self.batch_size < 1:
            raise CoManiValueError(f"batch_size={self.batch_size}: must be >= 1")
        if self.time_limit_s is not None and self.time_limit_s <= 0:
            raise CoManiValueError(
                f"time limit {self.time_limit_s} s: give a positive duration such "
                "as 8m, 90s or 1h"
            )

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["betas"] = list(self.betas)
        return out


@dataclass
class TrainResult:
    checkpoint: Path
    step: int
    history: list[dict[str, float]] = field(default_factory=list)
    stopped_for_time: bool = False


def code_version(model: torch.nn.Module) -> str:
    """The package version plus the model's own ``code_version`` (bumped when its parameters
    change meaning), so a checkpoint from incompatible code is refused with a clear message."""
    return f"comani-{__version__}/{type(model).__name__}-v{getattr(model, 'code_version', 1)}"


def _torch_load(path: Path) -> Any:
    """``torch.load`` onto the CPU; any failure to parse becomes one :class:`CheckpointReadError`
    naming the file (torch's own errors are EOFError, 'invalid load key', zip errors...)."""
    if path.stat().st_size == 0:
        raise CheckpointReadError(f"{path} is an empty file, not a checkpoint; pass a .pt file "
                                  "written by `comani train` or `comani export-checkpoint`")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # every parse failure means the same to the user; torch's own
        # messages advise weights_only=False, which would run arbitrary code from the file
        raise CheckpointReadError(
            f"{path} is not a readable checkpoint ({type(exc).__name__}); it is truncated, "
            "corrupt or another kind of file: pass a .pt file written by `comani train` or "
            "`comani export-checkpoint`") from None


def load_checkpoint(path: str | Path, policy: str | None = None) -> dict[str, Any]:
    """Read a checkpoint (with its part files if it was exported in parts); with ``policy``,
    refuse one written for another policy."""
    path = Path(path)
    if path.is_dir():
        found = latest_checkpoint(path)
        if found is None:
            raise CoManiFileNotFoundError(f"no step_*.pt checkpoint under {checkpoint_dir(path)}")
        path = found
    if not path.exists():
        raise CoManiFileNotFoundError(f"checkpoint {path} does not exist")
    state = _torch_load(path)
    if isinstance(state, dict) and state.get("model_parts"):
        state["model"] = {**state["model"], **_read_parts(path, state["model_parts"])}
    found_format = state.get("format") if isinstance(state, dict) else None
    if found_format != CHECKPOINT_FORMAT:
        raise CheckpointMismatchError(
            f"{path} is not a CoMani checkpoint of format {CHECKPOINT_FORMAT} "
            f"(found {found_format!r}); retrain it with this version of CoMani")
    if policy is not None and state["policy"] != policy:
        raise CheckpointMismatchError(
            f"{path} is a {state['policy']!r} checkpoint, not {policy!r}; pass the matching "
            "--policy or another checkpoint")
    state["path"] = str(path)
    return state


def resume_checkpoint(out_dir: str | Path, policy: str | None = None) -> dict[str, Any] | None:
    """The newest *readable* checkpoint of a run directory (None when there is none).

    An unreadable newer one is renamed ``*.corrupt`` (kept for inspection, out of the way of
    later resumes and pruning) and the previous one used, with a warning on stderr.
    """
    found = sorted(checkpoint_dir(out_dir).glob("step_*.pt"),
                   key=lambda p: int(p.stem.split("_")[1]), reverse=True)
    for position, path in enumerate(found):
        try:
            return load_checkpoint(path, policy)
        except CheckpointReadError as exc:
            aside = path.with_name(path.name + ".corrupt")
            path.replace(aside)
            then = (f"resuming from {found[position + 1].name}" if position + 1 < len(found)
                    else "no older checkpoint: starting over")
            print(f"warning: {exc.args[0].split('; ')[0]}; moved it to {aside.name}, {then}",
                  file=sys.stderr)
    return None


def _read_parts(main: Path, names: list[str]) -> dict[str, torch.Tensor]:
    """The weights stored in an exported checkpoint's part files (beside the main file)."""
    weights: dict[str, torch.Tensor] = {}
    for name in names:
        part = main.with_name(name)
        if not part.exists():
            raise CoManiFileNotFoundError(
                f"{main} is split into {len(names) + 1} files and {part} is missing; copy every "
                "part next to it")
        weights.update(_torch_load(part)["model"])
    return weights


RESUME_FIX = ("fix: train into a new --out directory, pass --no-resume to start over, or use "
              "the code/config/data the checkpoint was made with")


def check_compatible(state: Mapping[str, Any], *, policy: str, version: str,
                     config: Mapping[str, Any], train_config: Mapping[str, Any] | None = None,
                     dataset_hash: str | None = None, fix: str = RESUME_FIX) -> None:
    """Raise :class:`CheckpointMismatchError` listing every way ``state`` differs."""
    problems = []
    if state["policy"] != policy:
        problems.append(f"policy {state['policy']!r} != {policy!r}")
    if state["code_version"] != version:
        problems.append(f"code version {state['code_version']!r} != {version!r}")
    # a field renamed since the checkpoint was written (GraphPoint's n_obs) is the same field
    stored, config = upgrade_field_names(state["config"]), upgrade_field_names(config)
    differing = [("config", d) for d in _by_name(field_differences(stored, config))]
    if train_config is not None:
        differing += [("train_config", d) for d in _by_name(field_differences(
            state["train_config"], train_config, ignore=RESUMABLE_CHANGES))]
    problems += [f"{group}.{d.name}: checkpoint {d.before!r}, now {d.now!r}"
                 for group, d in differing]
    if dataset_hash is not None and state["dataset_hash"] != dataset_hash:
        problems.append(f"dataset hash {state['dataset_hash']} != {dataset_hash} (other data)")
    if problems:
        raise CheckpointMismatchError(
            f"checkpoint {state.get('path', '?')} does not match this run:\n  - "
            + "\n  - ".join(problems) + "\n" + fix)


def _by_name(differences: list[Difference]) -> list[Difference]:
    """Differences listed alphabetically, as the message always has."""
    return sorted(differences, key=lambda d: d.name)


def _lr_factor(step: int, cfg: TrainConfig) -> float:
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    span = max(cfg.steps - cfg.warmup_steps, 1)
    progress = min(max(step - cfg.warmup_steps, 0) / span, 1.0)
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def _batches(dataset: Dataset, cfg: TrainConfig, epoch_seed: int) -> Iterator[Any]:
    """Endless shuffled batches; each pass reshuffles with its own seed (reproducible resume)."""
    epoch = 0
    while True:
        generator = torch.Generator().manual_seed(epoch_seed + epoch)
        loader = DataLoader(dataset, batch_size=cfg.batch_size, shuffle=True, drop_last=True,
                            num_workers=cfg.num_workers, generator=generator,
                            persistent_workers=False)
        if len(loader) == 0:
            raise CoManiValueError(
                f"the dataset has {len(dataset)} samples, fewer than one batch of "
                f"{cfg.batch_size}; lower the batch size or add demos"
            )
        yield from loader
        epoch += 1


def _one_writer(loop: Callable[..., TrainResult]) -> Callable[..., TrainResult]:
    """Run ``loop`` holding its run directory's lock (as :mod:`comani.run_dir` takes it): a
    second training into the same ``out_dir`` would interleave its checkpoints with the first's."""

    @functools.wraps(loop)
    def locked(model: torch.nn.Module, dataset: Dataset, cfg: TrainConfig, out_dir: str | Path,
               **options: Any) -> TrainResult:
        out_dir = Path(out_dir)
        checkpoint_dir(out_dir).mkdir(parents=True, exist_ok=True)
        with run_lock(out_dir, tool="comani train", error=TrainingLockedError):
            return loop(model, dataset, cfg, out_dir, **options)

    return locked


@_one_writer
def train_loop(
    model: torch.nn.Module,
    dataset: Dataset,
    cfg: TrainConfig,
    out_dir: str | Path,
    *,
    policy: str,
    config: Mapping[str, Any],
    dataset_hash: str,
    extra: Mapping[str, Any] | None = None,
    resume: bool = True,
    init_from: Mapping[str, Any] | None = None,
    deadline: float | None = None,
    recipe: Mapping[str, Any] | None = None,
) -> TrainResult:
    """Optimise ``model.compute_loss`` for ``cfg.steps`` steps; return the final checkpoint.

    ``resume=False`` starts over in ``out_dir``, deleting its earlier ``step_*.pt`` files and
    metrics so that a later resume cannot pick up the old run.

    ``config`` is the model's config as a plain dict and ``extra`` anything inference needs
    besides the weights (normaliser, embedding cache); both go into every checkpoint.

    ``init_from`` (a loaded checkpoint, see :func:`load_checkpoint`) warm-starts a new run from
    its weights - same policy, code and model config, any data - with a fresh optimiser and
    schedule; it is ignored when ``out_dir`` already holds a checkpoint to resume.

    ``deadline`` (a ``time.monotonic()`` value; default: ``cfg.time_limit_s`` from now) ends the
    run early with a checkpoint, leaving time to write it; the same call later continues.

    ``recipe`` (``{"config": name, "steps": n}``: the named config followed and its own step
    count) goes into every checkpoint, so an evaluation can tell a model trained to length from
    one trained shorter (``--steps``, a cut-off run; comani.provenance.training_length).

    One training per ``out_dir`` at a time (a ``LOCK`` as :mod:`comani.run_dir` takes it): a
    second one would interleave its checkpoints with the first's.
    """
    out_dir = Path(out_dir)
    if deadline is None and cfg.time_limit_s:
        deadline = time.monotonic() + cfg.time_limit_s
    checkpoint_dir(out_dir).mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = torch.device(resolve_device(cfg.device))
    precision = resolve_precision(cfg.precision, device.type)
    model.to(device)
    version = code_version(model)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=cfg.betas,
                                  weight_decay=cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: _lr_factor(s, cfg))
    step = 0
    if not resume:  # start over: an old run's checkpoints must not be resumed by a later call
        for old in checkpoint_dir(out_dir).glob("step_*.pt"):
            old.unlink()
        (out_dir / "metrics.jsonl").unlink(missing_ok=True)
    state = resume_checkpoint(out_dir) if resume else None
    previous = Path(state["path"]) if state is not None else None
    if state is not None:
        check_compatible(state, policy=policy, version=version, config=config,
                         train_config=cfg.to_dict(), dataset_hash=dataset_hash)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
        if device.type == "cuda" and state.get("cuda_rng") is not None:  # same device kind
            torch.cuda.set_rng_state(state["cuda_rng"], device)
        step = int(state["step"])
        if step >= cfg.steps:
            return TrainResult(previous, step)
        lineage = state.get("init_from")
        provenance = state.get("provenance")
    else:
        torch.manual_seed(cfg.seed)
        lineage = None
        if init_from is not None:
            check_compatible(init_from, policy=policy, version=version, config=config,
                             fix="fix: pass the --config, --variant and --set fields the "
                                 "--init-from checkpoint was trained with, or train without "
                                 "--init-from")
            model.load_state_dict(init_from["model"])  # copy_ casts exported float16 weights
            lineage = {"path": init_from.get("exported_from") or init_from.get("path"),
                       "step": init_from.get("step"),
                       "dataset_hash": init_from.get("dataset_hash"),
                       "init_from": init_from.get("init_from")}
    if previous is None:  # what the data (and a warm start's weights) trained on
        provenance = dataset_provenance(dataset, init_from)
    write_atomically(out_dir / RUN_FILE, json.dumps(
        {"policy": policy, "code_version": version, "config": dict(config),
         "train_config": cfg.to_dict(), "dataset_hash": dataset_hash, "init_from": lineage,
         "recipe": dict(recipe) if recipe else None},
        indent=2, default=str))

    def save(at_step: int) -> Path:
        path = checkpoint_dir(out_dir) / f"step_{at_step:06d}.pt"
        partial = path.with_name(path.name + ".tmp")
        torch.save({
            "format": CHECKPOINT_FORMAT, "policy": policy, "code_version": version,
            "config": dict(config), "train_config": cfg.to_dict(), "dataset_hash": dataset_hash,
            "step": at_step, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(), "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state(device) if device.type == "cuda" else None,
            "extra": dict(extra or {}), "init_from": lineage, "provenance": provenance,
            "recipe": dict(recipe) if recipe else None,
        }, partial)
        os.replace(partial, path)  # a crash mid-write never leaves a truncated step_*.pt
        for old in sorted(checkpoint_dir(out_dir).glob("step_*.pt"))[:-max(cfg.keep_last, 1)]:
            old.unlink()
        return path

    _truncate_metrics(out_dir / "metrics.jsonl", step)
    history: list[dict[str, float]] = []
    model.train()
    batches = _batches(dataset, cfg, cfg.seed * 100_003 + step)
    log_file = (out_dir / "metrics.jsonl").open("a")
    last_path = previous
    window_loss, window_start, window_steps = 0.0, time.perf_counter(), 0
    run_start, first_step = time.monotonic(), step
    save_seconds = 1.0  # until the first save is timed
    autocast = torch.autocast(device.type, dtype=torch.bfloat16,
                              enabled=precision == "bfloat16")
    stopped_for_time = False
    with progress_bar(None, cfg.steps, "train", completed=step, loss="-", rate="") as bar, \
            log_file:
        while step < cfg.steps:
            batch = to_device(next(batches), device)
            with autocast:
                loss, logs = model.compute_loss(batch)
            if not torch.isfinite(loss):
                kept = f"; checkpoints up to {last_path.name} are kept" if last_path else ""
                raise TrainingDivergedError(
                    f"training diverged: loss is {loss.item()} at step {step} on finite data"
                    f"{kept}; lower the learning rate (the config's lr field) or train a "
                    "smaller --config")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            optimizer.step()
            scheduler.step()
            step += 1
            window_loss += loss.item()
            window_steps += 1
            now = time.monotonic()
            out_of_time = deadline is not None and step < cfg.steps and (
                now + (now - run_start) / (step - first_step) + 2 * save_seconds > deadline)
            if step % cfg.log_every == 0 or step == cfg.steps or out_of_time:  # a last line
                elapsed = time.perf_counter() - window_start
                record = {"step": step, "loss": window_loss / window_steps,
                          "lr": scheduler.get_last_lr()[0], "grad_norm": float(grad_norm),
                          "steps_per_s": window_steps / max(elapsed, 1e-9),
                          **{k: float(v) for k, v in logs.items()}}
                history.append(record)
                log_file.write(json.dumps(record) + "\n")
                log_file.flush()
                bar.advance(0, loss=f"{record['loss']:.4f}",
                            rate=f"{record['steps_per_s']:.2f} step/s")
                window_loss, window_start, window_steps = 0.0, time.perf_counter(), 0
            bar.advance(1)
            if step % cfg.save_every == 0 or step == cfg.steps or out_of_time:
                save_start = time.monotonic()
                last_path = save(step)
                save_seconds = time.monotonic() - save_start
            if out_of_time:
                stopped_for_time = True
                break
    _report(step - first_step, time.monotonic() - run_start, history, step, cfg.steps,
            f"{device}, {precision}", stopped_for_time)
    assert last_path is not None
    return TrainResult(last_path, step, history, stopped_for_time)


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop logged steps after ``step`` (a run resumed from an older checkpoint repeats them)."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["step"] <= step:
                kept.append(line)
        except (json.JSONDecodeError, KeyError, TypeError):
            continue  # a line cut by a crash
    path.write_text("".join(f"{line}\n" for line in kept))


def _report(trained: int, seconds: float, history: list[dict[str, float]], step: int,
            total: int, where: str, stopped_for_time: bool) -> None:
    """One stderr line: steps/s and loss (metrics.jsonl has the curve), and how to go on."""
    if not trained:
        return
    loss = f", last logged loss {history[-1]['loss']:.4f}" if history else ""
    stop = (f"; time limit reached at step {step} of {total}: rerun the same command to "
            "continue" if stopped_for_time else "")
    print(f"trained {trained} steps in {seconds:.1f} s ({trained / max(seconds, 1e-9):.2f} "
          f"steps/s on {where}){loss}{stop}", file=sys.stderr)


def export_for_inference(src: str | Path, dst: str | Path, half: bool = True,
                         max_part_bytes: int | None = DEFAULT_PART_BYTES) -> list[Path]:
    """Write a small inference-only copy of a checkpoint: no optimiser, scheduler or RNG state,
    floating-point weights in float16 when ``half`` (they are cast back to the model's dtype on
    load). Used for the checkpoint that ships inside the package.

    When the copy would exceed ``max_part_bytes`` (None: never split), the weights are spread
    over ``<dst stem>.part1.pt``, ``.part2.pt``... beside ``dst``, each file under the limit;
    ``dst`` lists them and :func:`load_checkpoint` joins them. Returns every file written.
    """
    state = load_checkpoint(src)
    for key in ("optimizer", "scheduler", "torch_rng", "cuda_rng", "path", "model_parts"):
        state.pop(key, None)
    weights = {k: v.half() if half and v.is_floating_point() else v
               for k, v in state["model"].items()}
    state["exported_from"] = str(src)
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    for stale in dst.parent.glob(f"{dst.stem}.part*.pt"):  # a previous, larger export's parts
        stale.unlink()
    # the main file holds the metadata; its share of weights leaves room for that
    groups = _split_weights(weights, max_part_bytes, first_reserve=_metadata_bytes(state))
    parts = [dst.with_name(f"{dst.stem}.part{i}.pt") for i in range(1, len(groups))]
    written = [dst, *parts]
    torch.save({**state, "model": groups[0], "model_parts": [p.name for p in parts]}, dst)
    for part, group in zip(parts, groups[1:], strict=True):
        torch.save({"format": CHECKPOINT_FORMAT, "part_of": dst.name, "model": group}, part)
    if max_part_bytes is not None:
        too_big = [f"{p.name} ({p.stat().st_size} B)" for p in written
                   if p.stat().st_size > max_part_bytes]
        if too_big:
            raise CoManiValueError(f"exported files over {max_part_bytes} B: {', '.join(too_big)}; "
                                   "give a larger part size")
    return written


#: torch.save's per-tensor and per-file overhead, kept free in every part (measured: ~0.5 kB
#: per tensor entry with its name; generous, so parts stay under the limit).
_TENSOR_OVERHEAD = 1024
_FILE_OVERHEAD = 16 * 1024


def _metadata_bytes(state: Mapping[str, Any]) -> int:
    """Rough serialised size of everything but the weights (configs, normaliser, languages)."""
    return len(json.dumps({k: v for k, v in state.items() if k != "model"}, default=str))


def _split_weights(weights: Mapping[str, torch.Tensor], max_bytes: int | None,
                   first_reserve: int = 0) -> list[dict[str, torch.Tensor]]:
    """Weights in order, grouped so that each group's file stays under ``max_bytes``."""
    if max_bytes is None:
        return [dict(weights)]
    groups: list[dict[str, torch.Tensor]] = [{}]
    used = first_reserve + _FILE_OVERHEAD
    for name, tensor in weights.items():
        size = tensor.numel() * tensor.element_size() + _TENSOR_OVERHEAD
        if size + _FILE_OVERHEAD > max_bytes:
            raise CoManiValueError(f"weight {name!r} alone is {size} B, over the part size "
                                   f"{max_bytes} B; give a larger part size")
        if used + size > max_bytes and groups[-1]:
            groups.append({})
            used = _FILE_OVERHEAD
        groups[-1][name] = tensor.contiguous().clone()  # a view would save its whole storage
        used += size
    return groups
