"""``comani table``: result tables from run directories, in the layout of the paper's tables."""

from __future__ import annotations

import io
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from cli.choices import SuiteChoice


class ReferenceChoice(str, Enum):
    paper = "paper"
    paper_ablation = "paper-ablation"


class MetricChoice(str, Enum):
    sr = "sr"
    acsr = "acsr"


class Sr3Choice(str, Enum):
    ordered_prefix = "ordered-prefix"
    final_goals = "final-goals"


def table(
    runs: Annotated[
        list[Path] | None,
        typer.Argument(help="Run directories (holding episodes.jsonl) or episodes.jsonl files."),
    ] = None,
    latex: Annotated[
        bool, typer.Option("--latex", help="Print LaTeX (a tabular) instead.")
    ] = False,
    reference: Annotated[
        ReferenceChoice | None,
        typer.Option(
            "--reference",
            help="Add the paper's published rows: 'paper' (Tables II-IV) or 'paper-ablation' "
            "(Table V, Mod).",
        ),
    ] = None,
    metric: Annotated[
        MetricChoice | None,
        typer.Option("--metric", help="Mod/Act metric (default: SR for Mod, ACSR for Act)."),
    ] = None,
    sr3: Annotated[
        Sr3Choice,
        typer.Option(
            "--sr3", help="Seq SR_3: first 3 subtasks in order, or all goals true at the end."
        ),
    ] = Sr3Choice.ordered_prefix,
    suite: Annotated[
        list[SuiteChoice] | None,
        typer.Option(
            "--suite", "-s", help="Only these suites (needed with --reference and no RUN)."
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            "-o",
            help="Write to FILE: .csv = per-task metrics, .tex or --latex = LaTeX, else text.",
        ),
    ] = None,
    compare: Annotated[
        bool,
        typer.Option(
            "--compare",
            help="Paired exact McNemar test of each run against the first (same initial states).",
        ),
    ] = False,
) -> None:
    """Tabulate SR / ACSR / SR_k / PR per task (paper indices), with ID/OOD means."""
    from rich.console import Console

    from comani import metrics, tables

    try:
        episodes = metrics.load_runs(runs) if runs else None
        not_evaluated = metrics.load_error_records(runs) if runs else None
        result_tables = tables.build_tables(
            episodes, [s.value for s in suite] if suite else None,
            metric=metric.value if metric else None,
            reference=reference.value if reference else None,
            sr3=sr3.value.replace("-", "_"),
        )
    except (metrics.RecordError, FileNotFoundError, ValueError) as exc:
        typer.secho(f"error: {exc}", fg="red", err=True)
        raise typer.Exit(2) from None

    if not_evaluated is not None and not not_evaluated.empty:
        _warn_not_evaluated(not_evaluated)
    chosen_metric = metric.value if metric else None
    if out is not None and out.suffix == ".csv":
        if episodes is None:
            typer.secho("error: --out FILE.csv writes per-task metrics; give at least one RUN",
                        fg="red", err=True)
            raise typer.Exit(2)
        metrics.task_metrics(episodes).to_csv(out, index=False)
        typer.echo(f"wrote per-task metrics (paper_index and code_id) to {out}")
    elif latex or (out is not None and out.suffix == ".tex"):
        text = "\n".join(tables.to_latex(t) for t in result_tables)
        if out is None:
            typer.echo(text, nl=False)
        else:
            out.write_text(text, encoding="utf-8")
            typer.echo(f"wrote LaTeX to {out}")
    elif out is not None:
        recorder = Console(record=True, width=240, file=io.StringIO())
        _print_terminal(recorder, result_tables, episodes, chosen_metric)
        out.write_text(recorder.export_text(), encoding="utf-8")
        typer.echo(f"wrote table to {out}")
    else:
        _print_terminal(Console(), result_tables, episodes, chosen_metric)
    if compare:
        _print_comparisons(Console(), episodes, chosen_metric)


def _warn_not_evaluated(not_evaluated) -> None:
    """Error records are counted and named, never folded into a rate."""
    for run, part in not_evaluated.groupby("run", sort=False):
        kinds = ", ".join(f"{kind} x{count}" for kind, count
                          in part["error_type"].value_counts().sort_index().items())
        typer.secho(f"warning: {run}: {len(part)} episode(s) could not be evaluated ({kinds}; "
                    "not counted in any rate, so its tables are partial); rerun the same "
                    "`comani evaluate` to play them", fg="yellow", err=True)


def _print_terminal(console, result_tables, episodes, metric: str | None) -> None:
    from rich.markup import escape  # run labels carry [path] tails, not markup

    from comani import tables

    for result in result_tables:
        for rich_table in tables.to_rich(result, width=console.width):
            console.print(rich_table)
        for note in result.notes:
            console.print(f"[dim]{escape(note)}[/dim]")
        if episodes is not None and (episodes["suite"] == result.suite.value).any():
            console.print(tables.intervals_table(episodes, result.suite, metric))
            switches = tables.switch_table(episodes) if result.suite.value == "seq" else None
            if switches is not None:
                console.print(switches)


def _print_comparisons(console, episodes, metric: str | None) -> None:
    from rich.markup import escape

    from comani import metrics, tables
    from comani.tasks import Suite

    if episodes is None or episodes["run"].nunique() < 2:
        typer.secho("error: --compare needs at least two runs", fg="red", err=True)
        raise typer.Exit(2)
    for suite_name, part in episodes.groupby("suite", sort=False):
        runs = list(part["run"].unique())
        wanted = metric or {Suite.MOD.value: "sr", Suite.ACT.value: "acsr"}.get(
            suite_name, "sr_2_ordered_prefix")
        for other in runs[1:]:
            pair = part[part["run"].isin([runs[0], other])]
            for note in tables.differing_settings(pair):
                console.print(f"[yellow]{Suite(suite_name).title}: {escape(note)}[/yellow]")
            # all tasks, then (when both are there) ID and OOD apart: the benchmark's question
            # is the OOD drop
            groups = [("", pair)]
            if {"id", "ood"} <= set(pair["split"]):
                groups += [(f" {split.upper()}", pair[pair["split"] == split])
                           for split in ("id", "ood")]
            for group, episodes_of in groups:
                try:
                    result = metrics.paired_comparison(episodes_of[episodes_of["run"] == runs[0]],
                                                       episodes_of[episodes_of["run"] == other],
                                                       wanted)
                except ValueError as exc:
                    console.print(f"[yellow]{suite_name}{group}: {escape(str(exc))}[/yellow]")
                    continue
                unmatched = result.unmatched_a + result.unmatched_b
                extra = f" ({unmatched} unpaired episodes ignored)" if unmatched else ""
                console.print(f"{Suite(suite_name).title}{group}: {result.summary()}{extra}",
                              markup=False)


def failures(
    runs: Annotated[
        list[Path],
        typer.Argument(help="Run directories (holding episodes.jsonl) or episodes.jsonl files."),
    ],
    top: Annotated[
        int, typer.Option("--top", min=1, help="Reasons listed per failure class.")
    ] = 3,
) -> None:
    """Why episodes failed: patient never moved, moved without the instructed action, goal met
    by another action, or acted and missed; with the checkers' commonest reasons."""
    from rich.console import Console

    from comani import metrics, tables

    episodes = metrics.load_runs(runs)
    console = Console()
    for rich_table in tables.failure_tables(episodes, top):
        console.print(rich_table)


def register(app: typer.Typer) -> None:
    app.command("table")(table)
    app.command("failures")(failures)
