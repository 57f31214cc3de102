"""``comani plot``: figures of evaluation runs (per-task rates with Wilson intervals, ID against
OOD, SR_k/PR, beside the paper's rows) and of training directories (loss and rate curves)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def plot(
    runs: Annotated[
        list[Path],
        typer.Argument(
            help="Run directories (episodes.jsonl) or, with --training, `comani train --out` "
            "directories (metrics.jsonl)."
        ),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the figures.")] = Path(
        "plots"
    ),
    training: Annotated[
        bool, typer.Option("--training", help="The arguments are training directories.")
    ] = False,
    paper: Annotated[
        str,
        typer.Option(
            "--paper",
            help="The paper's rows to draw beside yours: 'auto' (GraphPoint and the methods your "
            "runs evaluated), 'all', 'none', or methods such as 'GraphPoint,DP3'.",
        ),
    ] = "auto",
    formats: Annotated[
        str, typer.Option("--format", help="Comma list of png, pdf, svg.")
    ] = "png,pdf",
) -> None:
    """Write PNG/PDF figures of runs (or training curves) into --out."""
    from comani import plots

    chosen = [f.strip() for f in formats.split(",") if f.strip()]
    bad = [f for f in chosen if f not in ("png", "pdf", "svg")]
    if bad or not chosen:
        raise typer.BadParameter(f"unknown format {', '.join(bad) or '(none)'}; use png, pdf "
                                 "or svg, comma-separated", param_hint="--format")
    choice = {"auto": None, "all": ["all"], "none": []}
    methods = choice[paper] if paper in choice else \
        [m.strip() for m in paper.split(",") if m.strip()]
    if methods and methods != ["all"]:
        from comani.metrics import load_reference

        known = set(load_reference()["method"])
        unknown = sorted(set(methods) - known)
        if unknown:
            raise typer.BadParameter(f"no paper rows for {', '.join(unknown)}; the paper's "
                                     f"methods are {', '.join(sorted(known))}",
                                     param_hint="--paper")
    if training:
        paths = plots.plot_training(runs, out, chosen)
    else:
        paths = plots.plot_runs(runs, out, methods, chosen)
    for path in paths:
        typer.echo(str(path))


def register(app: typer.Typer) -> None:
    app.command("plot")(plot)
