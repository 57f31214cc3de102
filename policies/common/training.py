"""The training loop every CoMani policy shares (GraphPoint and the baselines).

A model is any ``torch.nn.Module`` with ``compute_loss(batch) -> (loss, logs)``; the loop does
the rest the same way for all of them, so differences in results come from the models and not
from the recipe: AdamW (the paper's optimiser; no EMA), linear warm-up then cosine decay,
gradient clipping, a rich progress bar with loss and rate, periodic checkpoints and resume.

A checkpoint is one ``torch.save`` dict of plain data (loadable with ``weights_only=True``)::

    format, policy, code_version, config (model config dict), train_config, dataset_hash,
    step, model, optimizer, scheduler, torch_rng, extra (normaliser, language cache, ...)

Resuming, or loading for inference, refuses a checkpoint whose policy, code version, model
config, optimisation settings or dataset differ, naming each difference and the fix.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from torch.utils.data import DataLoader, Dataset

from comani import __version__
from policies.common.dataset import to_device

CHECKPOINT_FORMAT = 1
#: Train-config fields that may change on resume (they do not change what is being optimised).
RESUMABLE_CHANGES = frozenset({"steps", "save_every", "log_every", "num_workers", "device",
                               "threads", "keep_last"})


class CheckpointMismatchError(ValueError):
    """A checkpoint does not belong to this code, config or dataset (a bad argument, so the CLI
    prints it as one error, not a traceback)."""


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

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["betas"] = list(self.betas)
        return out


@dataclass
class TrainResult:
    checkpoint: Path
    step: int
    history: list[dict[str, float]] = field(default_factory=list)


def code_version(model: torch.nn.Module) -> str:
    """The package version plus the model's own ``code_version`` (bumped when its parameters
    change meaning), so a checkpoint from incompatible code is refused with a clear message."""
    return f"comani-{__version__}/{type(model).__name__}-v{getattr(model, 'code_version', 1)}"


def checkpoint_dir(out_dir: str | Path) -> Path:
    return Path(out_dir) / "checkpoints"


def latest_checkpoint(out_dir: str | Path) -> Path | None:
    """The highest-step ``step_*.pt`` under ``out_dir/checkpoints`` (None when there is none)."""
    found = sorted(checkpoint_dir(out_dir).glob("step_*.pt"),
                   key=lambda p: int(p.stem.split("_")[1]))
    return found[-1] if found else None


def load_checkpoint(path: str | Path, policy: str | None = None) -> dict[str, Any]:
    """Read a checkpoint; with ``policy``, refuse one written for another policy."""
    path = Path(path)
    if path.is_dir():
        found = latest_checkpoint(path)
        if found is None:
            raise FileNotFoundError(f"no step_*.pt checkpoint under {checkpoint_dir(path)}")
        path = found
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    state = torch.load(path, map_location="cpu", weights_only=True)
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
    for key in sorted(set(state["config"]) | set(config)):
        if state["config"].get(key) != config.get(key):
            problems.append(f"config.{key}: checkpoint {state['config'].get(key)!r}, "
                            f"now {config.get(key)!r}")
    if train_config is not None:
        for key in sorted(set(state["train_config"]) | set(train_config)):
            old, new = state["train_config"].get(key), train_config.get(key)
            if key not in RESUMABLE_CHANGES and old != new:
                problems.append(f"train_config.{key}: checkpoint {old!r}, now {new!r}")
    if dataset_hash is not None and state["dataset_hash"] != dataset_hash:
        problems.append(f"dataset hash {state['dataset_hash']} != {dataset_hash} (other data)")
    if problems:
        raise CheckpointMismatchError(
            f"checkpoint {state.get('path', '?')} does not match this run:\n  - "
            + "\n  - ".join(problems) + "\n" + fix)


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
            raise ValueError(f"the dataset has {len(dataset)} samples, fewer than one batch of "
                             f"{cfg.batch_size}; lower the batch size or add demos")
        yield from loader
        epoch += 1


def _progress_bar() -> Any:
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("loss {task.fields[loss]}"), TextColumn("{task.fields[rate]}"),
                    TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
                    console=Console(stderr=True))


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
) -> TrainResult:
    """Optimise ``model.compute_loss`` for ``cfg.steps`` steps; return the final checkpoint.

    ``resume=False`` starts over in ``out_dir``, deleting its earlier ``step_*.pt`` files and
    metrics so that a later resume cannot pick up the old run.

    ``config`` is the model's config as a plain dict and ``extra`` anything inference needs
    besides the weights (normaliser, embedding cache); both go into every checkpoint.

    ``init_from`` (a loaded checkpoint, see :func:`load_checkpoint`) warm-starts a new run from
    its weights - same policy, code and model config, any data - with a fresh optimiser and
    schedule; it is ignored when ``out_dir`` already holds a checkpoint to resume.
    """
    out_dir = Path(out_dir)
    checkpoint_dir(out_dir).mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device)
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
    previous = latest_checkpoint(out_dir) if resume else None
    if previous is not None:
        state = load_checkpoint(previous)
        check_compatible(state, policy=policy, version=version, config=config,
                         train_config=cfg.to_dict(), dataset_hash=dataset_hash)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
        step = int(state["step"])
        if step >= cfg.steps:
            return TrainResult(previous, step)
        lineage = state.get("init_from")
    else:
        torch.manual_seed(cfg.seed)
        lineage = None
        if init_from is not None:
            check_compatible(init_from, policy=policy, version=version, config=config,
                             fix="fix: pass the --config and --variant the --init-from "
                                 "checkpoint was trained with, or train without --init-from")
            model.load_state_dict(init_from["model"])  # copy_ casts exported float16 weights
            lineage = {"path": init_from.get("exported_from") or init_from.get("path"),
                       "step": init_from.get("step"),
                       "dataset_hash": init_from.get("dataset_hash"),
                       "init_from": init_from.get("init_from")}
    (out_dir / "run.json").write_text(json.dumps(
        {"policy": policy, "code_version": version, "config": dict(config),
         "train_config": cfg.to_dict(), "dataset_hash": dataset_hash, "init_from": lineage},
        indent=2, default=str))

    def save(at_step: int) -> Path:
        path = checkpoint_dir(out_dir) / f"step_{at_step:06d}.pt"
        torch.save({
            "format": CHECKPOINT_FORMAT, "policy": policy, "code_version": version,
            "config": dict(config), "train_config": cfg.to_dict(), "dataset_hash": dataset_hash,
            "step": at_step, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(), "torch_rng": torch.get_rng_state(),
            "extra": dict(extra or {}), "init_from": lineage,
        }, path)
        for old in sorted(checkpoint_dir(out_dir).glob("step_*.pt"))[:-max(cfg.keep_last, 1)]:
            old.unlink()
        return path

    history: list[dict[str, float]] = []
    model.train()
    batches = _batches(dataset, cfg, cfg.seed * 100_003 + step)
    log_file = (out_dir / "metrics.jsonl").open("a")
    last_path = previous
    window_loss, window_start, window_steps = 0.0, time.perf_counter(), 0
    with _progress_bar() as bar, log_file:
        bar_task = bar.add_task("train", total=cfg.steps, completed=step, loss="-", rate="")
        while step < cfg.steps:
            batch = to_device(next(batches), device)
            loss, logs = model.compute_loss(batch)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"loss is {loss.item()} at step {step}; lower --lr or "
                                         "check the data for NaNs")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            optimizer.step()
            scheduler.step()
            step += 1
            window_loss += loss.item()
            window_steps += 1
            if step % cfg.log_every == 0 or step == cfg.steps:
                elapsed = time.perf_counter() - window_start
                record = {"step": step, "loss": window_loss / window_steps,
                          "lr": scheduler.get_last_lr()[0], "grad_norm": float(grad_norm),
                          "steps_per_s": window_steps / max(elapsed, 1e-9),
                          **{k: float(v) for k, v in logs.items()}}
                history.append(record)
                log_file.write(json.dumps(record) + "\n")
                log_file.flush()
                bar.update(bar_task, loss=f"{record['loss']:.4f}",
                           rate=f"{record['steps_per_s']:.2f} step/s")
                window_loss, window_start, window_steps = 0.0, time.perf_counter(), 0
            bar.update(bar_task, completed=step)
            if step % cfg.save_every == 0 or step == cfg.steps:
                last_path = save(step)
    assert last_path is not None
    return TrainResult(last_path, step, history)


def export_for_inference(src: str | Path, dst: str | Path, half: bool = True) -> Path:
    """Write a small inference-only copy of a checkpoint: no optimiser, scheduler or RNG state,
    floating-point weights in float16 when ``half`` (they are cast back to the model's dtype on
    load). Used for the checkpoint that ships inside the package."""
    state = load_checkpoint(src)
    for key in ("optimizer", "scheduler", "torch_rng", "path"):
        state.pop(key, None)
    if half:
        state["model"] = {k: v.half() if v.is_floating_point() else v
                          for k, v in state["model"].items()}
    state["exported_from"] = str(src)
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, dst)
    return dst
