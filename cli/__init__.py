"""The ``comani`` command line (typer)."""
