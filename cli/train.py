"""``comani train``: train a registered policy on a CoMani dataset."""

from __future__ import annotations

from pathlib import Path

import typer


def train(
    policy: str = typer.Option(..., "--policy", "-p", help="graphpoint, dp3, point_policy, act, "
                               "diffusion_policy, or module:function"),
    data: list[Path] = typer.Option(..., "--data", "-d", help="Dataset HDF5 file(s) from "
                                    "`comani generate`.", exists=True, dir_okay=False),
    config: str = typer.Option("small", "--config", "-c", help="tiny (tests), small (2-core CPU, "
                               "about an hour) or paper (GPU: batch 64, 30k steps)."),
    steps: int | None = typer.Option(None, "--steps", help="Override the config's step count."),
    out: Path = typer.Option(Path("runs/train"), "--out", "-o", help="Checkpoint directory."),
    variant: str | None = typer.Option(None, "--variant", help="Ablation variant (GraphPoint)."),
    resume: bool = typer.Option(True, "--resume/--no-resume", help="Continue from the latest "
                                "checkpoint in --out."),
    init_from: Path | None = typer.Option(
        None, "--init-from", exists=True, help="Warm-start a new run from this checkpoint (same "
        "policy and config; any data): train longer or fine-tune on more suites."),
) -> None:
    """Train a policy; checkpoints carry their config and the dataset hash, and training resumes."""
    from policies.registry import get_trainer

    trainer = get_trainer(policy)
    warm_start = {"init_from": init_from} if init_from is not None else {}
    checkpoint = trainer(
        data=list(data), config=config, steps=steps, out_dir=out, resume=resume, variant=variant,
        **warm_start,
    )
    typer.echo(f"checkpoint: {checkpoint}")


def export_checkpoint(
    source: Path = typer.Argument(..., help="A training checkpoint (or its run directory)."),
    target: Path = typer.Argument(..., help="Where to write the inference-only copy."),
    full_precision: bool = typer.Option(False, "--fp32", help="Keep float32 weights."),
) -> None:
    """Strip optimiser state (and halve the weights) so a checkpoint is small enough to ship."""
    from policies.common.training import export_for_inference

    path = export_for_inference(source, target, half=not full_precision)
    typer.echo(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")


def register(app: typer.Typer) -> None:
    app.command("train")(train)
    app.command("export-checkpoint")(export_checkpoint)
