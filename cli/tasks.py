"""``comani tasks``: list the suites' tasks (rich table or JSON)."""

from __future__ import annotations

import json
from typing import Annotated

import typer

from cli.choices import SplitChoice, SuiteChoice
from comani.tasks import Split, Suite, suite_tasks


def tasks(
    suite: Annotated[
        SuiteChoice | None, typer.Option("--suite", "-s", help="Only this suite.")
    ] = None,
    split: Annotated[
        SplitChoice | None, typer.Option("--split", help="Only ID or OOD tasks.")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """List CoMani tasks with their paper index (Table I), code ID, split and subtask graph."""
    suites = [Suite(suite.value)] if suite else list(Suite)
    wanted = Split(split.value) if split else None
    rows = [t for s in suites for t in suite_tasks(s, wanted)]
    if as_json:
        typer.echo(json.dumps([t.to_dict() for t in rows], indent=2, ensure_ascii=False))
        return

    from rich.console import Console
    from rich.table import Table

    console = Console()
    for s in suites:
        table = Table(
            title=f"{s.title}  (task = paper index; code ID labelled)", title_justify="left"
        )
        table.add_column("task", justify="right")
        table.add_column("code", justify="right", style="dim")
        table.add_column("split")
        table.add_column("instruction")
        table.add_column("subtask graph(s)", style="cyan")
        for t in rows:
            if t.suite is not s:
                continue
            graph = "  →  ".join(_graph_text(st) for st in t.subtasks)
            split_text = t.id_ood if t.is_sequence else t.split.value.upper()
            style = "yellow" if t.split is Split.OOD else None
            table.add_row(
                str(t.paper_index.value),
                f"code:{t.code_id.value}",
                split_text,
                t.instruction,
                graph,
                style=style,
            )
        console.print(table)


def _graph_text(subtask) -> str:
    target = f" → {subtask.target.value}" if subtask.target else ""
    atomic = f" [mod {subtask.atomic.value}]" if subtask.atomic else ""
    return (
        f"{subtask.action.value}/{subtask.modifier.value}: {subtask.patient.value}{target}{atomic}"
    )


def register(app: typer.Typer) -> None:
    app.command("tasks")(tasks)
