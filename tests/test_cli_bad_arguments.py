"""Every command the README lists, given bad arguments, answers one line and exit code 2."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MISSING = "/nonexistent/comani-test"
#: README command (as its table writes it) -> a bad invocation of it.
BAD_INVOCATIONS = {
    "tasks": ["tasks", "--suite", "bogus"],
    "scenes": ["scenes", "--suite", "bogus"],
    "render": ["render", "--suite", "mod", "--task", "99", "--init", "0", "--out", "x.png"],
    "generate": ["generate", "--suite", "bogus"],
    "dataset info": ["dataset", "info", f"{MISSING}.hdf5"],
    "dataset verify": ["dataset", "verify", f"{MISSING}.hdf5"],
    "dataset add-obs": ["dataset", "add-obs", f"{MISSING}.hdf5", "--obs", "rgb", "--out",
                        f"{MISSING}-2.hdf5"],
    "dataset export-lerobot": ["dataset", "export-lerobot", f"{MISSING}.hdf5", "--out", MISSING],
    "train": ["train", "--policy", "graphpoint", "--data", f"{MISSING}.hdf5"],
    "evaluate": ["evaluate", "--policy", "scripted", "--suite", "mod", "--image-size", "0"],
    "table": ["table", MISSING],
    "failures": ["failures", MISSING],
    "replay": ["replay", f"{MISSING}.rrd", "--export", "x.mp4"],
    "bench": ["bench", "--suite", "bogus", "--fake"],
    "serve": ["serve", "--policy", "no_such_policy"],
    "dataset pack": ["dataset", "pack", f"{MISSING}.hdf5", "--out", f"{MISSING}.pack.hdf5"],
    "perception": ["perception", "--suite", "bogus"],
    "plot": ["plot", str(REPO / "results" / "runs" / "scripted-mod"), "--paper", "NoSuchMethod",
             "--out", MISSING],
    "doctor": ["doctor", "--no-such-option"],
}


def readme_commands() -> set[str]:
    """The commands of the README's command table (``| `comani NAME [SUB]...` |`` rows)."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    found = set()
    for row in re.findall(r"^\| `comani ([^`]+)`", text, flags=re.MULTILINE):
        words = row.split()
        if words[0] == "dataset":
            found.update(f"dataset {sub}" for sub in words[1].split("\\|"))
        else:
            found.add(words[0])
    return found


def test_every_readme_command_is_walked() -> None:
    assert readme_commands() and readme_commands() <= set(BAD_INVOCATIONS)


@pytest.mark.parametrize("name", sorted(BAD_INVOCATIONS))
def test_bad_arguments_are_one_line_and_exit_code_2(
        name: str, capsys: pytest.CaptureFixture[str]) -> None:
    from cli.main import main

    code = main(BAD_INVOCATIONS[name])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert err.lower().startswith("error:"), err
