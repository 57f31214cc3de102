"""Entry point of the ``comani`` console script.

Each command group lives in its own module with a ``register(app)`` function; heavy libraries are
imported inside the commands, so ``comani --help`` and ``comani tasks`` stay fast.
"""

from __future__ import annotations

import importlib

import typer

from comani import __version__

app = typer.Typer(
    name="comani",
    help="CoMani: does your policy follow the instruction, or a visual shortcut?",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

#: Command modules, in the order ``--help`` lists them.
COMMAND_MODULES = ("cli.tasks",)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"comani {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """CoMani benchmark toolkit."""


for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(app)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
