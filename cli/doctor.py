"""``comani doctor``: check the stack (Python, mujoco, robosuite, rendering, assets, torch,
extras) and print each problem with its fix."""

from __future__ import annotations

from typing import Annotated

import typer


def doctor(
    render: Annotated[
        bool,
        typer.Option("--render/--no-render", help="Try a test render with the MUJOCO_GL backend."),
    ] = True,
) -> None:
    """Check this machine's stack; exit 1 when something CoMani needs is broken."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from comani.doctor import Status, run_checks

    checks = run_checks(render=render)
    table = Table(title="comani doctor", show_lines=False)
    for column in ("check", "status", "found", "fix"):
        table.add_column(column, overflow="fold")
    style = {Status.OK: "green", Status.WARN: "yellow", Status.FAIL: "bold red"}
    for check in checks:
        table.add_row(escape(check.name), f"[{style[check.status]}]{check.status.value}[/]",
                      escape(check.found), escape(check.fix))
    Console(width=160).print(table)
    failed = [c for c in checks if c.status is Status.FAIL]
    if failed:
        typer.echo(f"{len(failed)} problem(s): " + "; ".join(f"{c.name}: {c.fix}" for c in failed),
                   err=True)
        raise typer.Exit(1)
    typer.echo("everything CoMani needs works")


def register(app: typer.Typer) -> None:
    app.command("doctor")(doctor)
