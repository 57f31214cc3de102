"""``comani train``: train a registered policy on a CoMani dataset."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

import typer

from comani.errors import CoManiValueError
from comani.policy_registry import TRAINERS

#: ``--time-limit`` units.
_SECONDS_PER = {"s": 1, "m": 60, "h": 3600}


def parse_duration(text: str) -> float:
    """``8m``, ``90s``, ``1.5h`` or plain seconds -> seconds (> 0)."""
    match = re.fullmatch(r"\s*(\d+(?:\.\d*)?|\.\d+)\s*([smh]?)\s*", text.lower())
    if not match or float(match.group(1)) <= 0:
        raise typer.BadParameter(f"{text!r} is not a duration; give e.g. 8m, 90s or 1.5h",
                                 param_hint="'--time-limit'")
    return float(match.group(1)) * _SECONDS_PER[match.group(2) or "s"]


def train(
    policy: Annotated[
        str, typer.Option("--policy", "-p", help=", ".join(TRAINERS) + ", or module:function")
    ],
    data: Annotated[
        list[Path],
        typer.Option(
            "--data",
            "-d",
            help="Dataset HDF5 file(s) from "
            "`comani generate`, or packs from `comani dataset pack`.",
            exists=True,
            dir_okay=False,
        ),
    ],
    config: Annotated[
        str,
        typer.Option(
            "--config",
            "-c",
            help="tiny (tests), small (2-core CPU, "
            "about an hour) or paper (GPU: batch 64, 30k steps).",
        ),
    ] = "small",
    steps: Annotated[
        int | None, typer.Option("--steps", min=1, help="Override the config's step count.")
    ] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Checkpoint directory.")] = Path(
        "runs/train"
    ),
    variant: Annotated[
        str | None, typer.Option("--variant", help="Ablation variant (GraphPoint).")
    ] = None,
    action_space: Annotated[
        str | None,
        typer.Option(
            "--action-space",
            help="Baselines: absolute or delta actions (default: what the "
            "paper ran each with, docs/baselines.md).",
        ),
    ] = None,
    set_fields: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="FIELD=VALUE: set one config field of the chosen --config (repeatable; "
            "values read as JSON, e.g. --set prediction_type=sample --set lr=3e-4). The "
            "checkpoint records the whole config.",
        ),
    ] = None,
    resume: Annotated[
        bool,
        typer.Option("--resume/--no-resume", help="Continue from the latest checkpoint in --out."),
    ] = True,
    init_from: Annotated[
        Path | None,
        typer.Option(
            "--init-from",
            exists=True,
            help="Warm-start a new run from this checkpoint (same "
            "policy and config; any data): train longer or fine-tune on more suites.",
        ),
    ] = None,
    device: Annotated[
        str,
        typer.Option(
            "--device",
            help="auto (CUDA when available), cpu, cuda "
            "or cuda:N. A run may resume on another device.",
        ),
    ] = "auto",
    precision: Annotated[
        str,
        typer.Option(
            "--precision",
            help="auto (bfloat16 autocast on CUDA, float32 on the CPU), float32 or bfloat16.",
        ),
    ] = "auto",
    time_limit: Annotated[
        str | None,
        typer.Option(
            "--time-limit",
            help="Stop before this much wall clock (8m, 90s, 1.5h) with a "
            "checkpoint; rerun the same command to continue.",
        ),
    ] = None,
    export: Annotated[
        Path | None,
        typer.Option(
            "--export",
            help="Also write inference weights here (float16, split into files "
            "of at most 16 MiB), from the last checkpoint.",
        ),
    ] = None,
    workers: Annotated[
        int,
        typer.Option(
            "--workers",
            min=0,
            help="Data-loading processes (0: in "
            "the training process; a GPU needs a few to stay busy).",
        ),
    ] = 0,
    exclude_ood_anywhere: Annotated[
        bool,
        typer.Option(
            "--exclude-ood-anywhere",
            help="Leave out ID demos whose composition is OOD in another suite (Mod ID 7 = "
            "Act OOD 7, Act ID 1 = Mod OOD 13), so the model can be reported on every suite.",
        ),
    ] = False,
) -> None:
    """Train a policy; checkpoints carry their config and the dataset hash, and training resumes."""
    from comani.policy_registry import get_trainer
    from policies.common.dataset import check_readable
    from policies.common.provenance import (
        training_cadence_warnings,
        training_leakage_warnings,
        training_perception_warnings,
    )
    from policies.common.runtime import resolve_device, resolve_precision

    limit_s = parse_duration(time_limit) if time_limit is not None else None
    resolved = resolve_device(device)  # bad or unavailable devices fail before any data loads
    resolve_precision(precision, resolved)
    trainer = get_trainer(policy)
    preset = _preset(policy, config)  # also refuses an unknown --config, before data loads
    if action_space is not None:
        _check_action_space(policy, preset, action_space)
    config_fields = _checked_fields(preset, set_fields or [])
    for path in data:  # one clear line for an unreadable file, before anything reads it
        check_readable(path)
    if init_from is not None:
        from policies.common.training import load_checkpoint

        load_checkpoint(init_from)
    for line in training_perception_warnings(data):
        typer.echo(f"warning: {line}: `comani evaluate` will refuse the model (or mark its "
                   "records, with --allow-perception-mismatch); regenerate the data with this "
                   "version's `comani generate`", err=True)
    for line in training_cadence_warnings(data):
        typer.echo(f"warning: {line} (`comani generate --points-every`): the model learns from "
                   "points the evaluator never shows it; for a result, generate with the "
                   "default --points-every 1", err=True)
    for line in training_leakage_warnings(data):
        typer.echo(f"leaving out {line}" if exclude_ood_anywhere else
                   f"warning: the data trains {line}: evaluating this checkpoint on that OOD "
                   "composition will be refused (or marked, with --allow-leakage); "
                   "--exclude-ood-anywhere leaves it out", err=True)
    options: dict[str, object] = {"init_from": init_from} if init_from is not None else {}
    if exclude_ood_anywhere:  # only then: plug-in trainers need not know the option
        options["exclude_ood_anywhere"] = True
    if workers:
        options["num_workers"] = workers
    if limit_s is not None:
        options["time_limit_s"] = limit_s
    if action_space is not None:
        options["action_space"] = action_space
    if set_fields:
        options["config_fields"] = config_fields
    from rich.console import Console

    from cli.progress import rich_progress, train_columns
    from comani.progress import use_progress

    with use_progress(rich_progress(train_columns, Console(stderr=True))):
        checkpoint = trainer(
            data=list(data), config=config, steps=steps, out_dir=out, resume=resume,
            variant=variant, device=resolved, precision=precision, **options,
        )
    typer.echo(f"checkpoint: {checkpoint}")
    if export is not None:
        _export(checkpoint, export, half=True)


def _checked_fields(preset: object | None, pairs: list[str]) -> dict[str, object]:
    """``--set`` pairs as config fields, checked against the preset before any data loads
    (a registered policy's; a plug-in trainer without registered configs checks its own)."""
    from comani.policy_registry import parse_policy_args

    fields = parse_policy_args(pairs, option="--set")
    if fields and preset is not None:
        from policies.common.config import checked_overrides

        try:
            return checked_overrides(preset, fields)
        except CoManiValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="'--set'") from None
    return fields


def _preset(policy: str, config: str) -> object | None:
    """The named config ``--config`` picks (None: the policy registers no configs); an unknown
    name is refused here, with the choices, before any data loads."""
    from comani.policy_registry import config_presets

    presets = config_presets(policy)
    if presets is None:
        return None
    if config not in presets:
        raise typer.BadParameter(f"{policy} has no config {config!r}; choose one of: "
                                 f"{', '.join(presets)}", param_hint="'--config'")
    return presets[config]


def _check_action_space(policy: str, preset: object | None, action_space: str) -> None:
    """``--action-space`` sets the config field ``action_space``: refuse it for a policy whose
    config has none, and bad values, before any data loads."""
    from policies.baselines.configuration import ACTION_SPACES

    if preset is not None and not hasattr(preset, "action_space"):
        raise typer.BadParameter(f"{policy} has no action space to choose (its config has no "
                                 "action_space field); drop --action-space for it",
                                 param_hint="'--action-space'")
    if action_space not in ACTION_SPACES:
        raise typer.BadParameter(f"{action_space!r} is not an action space; choose one of: "
                                 f"{', '.join(ACTION_SPACES)}", param_hint="'--action-space'")


def export_checkpoint(
    source: Annotated[Path, typer.Argument(help="A training checkpoint (or its run directory).")],
    target: Annotated[Path, typer.Argument(help="Where to write the inference-only copy.")],
    full_precision: Annotated[bool, typer.Option("--fp32", help="Keep float32 weights.")] = False,
    max_part_mib: Annotated[
        float,
        typer.Option(
            "--max-part-mib",
            min=0.01,
            help="Split the weights into files of at most this many MiB.",
        ),
    ] = 16.0,
) -> None:
    """Strip optimiser state (and halve the weights) so a checkpoint is small enough to ship."""
    _export(source, target, half=not full_precision, max_part_mib=max_part_mib)


def _export(source: Path, target: Path, half: bool, max_part_mib: float = 16.0) -> None:
    from policies.common.training import export_for_inference

    paths = export_for_inference(source, target, half=half,
                                 max_part_bytes=int(max_part_mib * 2**20))
    sizes = ", ".join(f"{p.name} {p.stat().st_size / 2**20:.2f} MiB" for p in paths)
    typer.echo(f"wrote {target} ({sizes})")


def register(app: typer.Typer) -> None:
    app.command("train")(train)
    app.command("export-checkpoint")(export_checkpoint)
