"""Entry point of the ``comani`` console script.

Each command group lives in its own module with a ``register(app)`` function; heavy libraries are
imported inside the commands, so ``comani --help`` and ``comani tasks`` stay fast.
"""

from __future__ import annotations

import importlib
import os
import sys
from typing import Annotated

# Idle OpenMP threads spin by default; on a loaded 2-core machine that made torch inference
# 10-100x slower (measured in benchmarks/bench_policy.py). Set before anything imports torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import typer

try:  # typer >= 0.20 vendors click; older ones use the click package
    from typer._click import exceptions as click_exceptions
except ImportError:  # pragma: no cover
    from click import exceptions as click_exceptions

from comani import __version__
from comani.errors import CoManiError

app = typer.Typer(
    name="comani",
    help="CoMani: does your policy follow the instruction, or a visual shortcut?",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

#: Command modules, in the order ``--help`` lists them.
COMMAND_MODULES = ("cli.tasks", "cli.sim", "cli.datagen", "cli.evaluate", "cli.table", "cli.train",
                   "cli.plot", "cli.doctor", "cli.perception")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"comani {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_version, is_eager=True, help="Print the version and exit."
        ),
    ] = False,
) -> None:
    """CoMani benchmark toolkit."""


for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(app)


def is_user_error(exc: BaseException) -> bool:
    """A mistake in what the user typed or pointed at (printed as one line), not a bug."""
    return isinstance(exc, CoManiError)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; user errors become one line (``Error: ...``) and exit code 2, bugs raise.

    COMANI_DEBUG=1 shows the traceback of user errors too."""
    try:
        result = app(args=argv, standalone_mode=False)
    except typer.Abort:
        typer.echo("Aborted.", err=True)
        return 130
    except click_exceptions.ClickException as exc:
        if type(exc).__name__ == "NoArgsIsHelpError":
            return 0
        hint = f" (see '{exc.ctx.command_path} --help')" if getattr(exc, "ctx", None) else ""
        message = exc.format_message().replace("Value error, ", "")
        typer.echo(f"Error: {message}{hint}", err=True)
        return exc.exit_code
    except Exception as exc:
        if not is_user_error(exc) or os.environ.get("COMANI_DEBUG"):
            raise  # a bug: its traceback is what a report needs
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        typer.echo(f"Error: {message}", err=True)
        return 2
    return result if isinstance(result, int) else 0


if __name__ == "__main__":
    sys.exit(main())


def run() -> None:
    """Console-script entry point."""
    sys.exit(main())
