"""The CLI as a user meets it: JSON schema of `comani tasks`, one-line errors, --version."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cli.main import main
from comani import __version__
from comani.errors import CoManiError

SUBTASK_KEYS = {"action", "modifier", "patient", "target"}


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize(("suite", "count"), [("mod", 18), ("act", 10), ("seq", 6)])
def test_tasks_json_schema(capsys, suite, count):
    code, out, _ = run(capsys, "tasks", "--suite", suite, "--json")
    assert code == 0
    rows = json.loads(out)
    assert len(rows) == count
    assert [r["paper_index"] for r in rows] == list(range(count))
    for row in rows:
        assert {"suite", "paper_index", "code_id", "instruction", "split", "subtasks"} <= set(row)
        assert row["suite"] == suite and row["split"] in ("id", "ood")
        assert isinstance(row["code_id"], int)
        for sub in row["subtasks"]:
            keys = SUBTASK_KEYS | ({"atomic_paper_index"} if suite == "seq" else set())
            assert set(sub) == keys
            assert sub["action"] in ("put", "sweep", "rotate")
            assert sub["modifier"] in ("on", "right")
            assert (sub["target"] is None) == (sub["action"] == "rotate")


def test_tasks_json_matches_paper_rows(capsys):
    _, out, _ = run(capsys, "tasks", "--suite", "act", "--split", "ood", "--json")
    rows = json.loads(out)
    assert [(r["paper_index"], r["code_id"], r["instruction"]) for r in rows] == [
        (7, 3, "Put the cream cheese to the right of the stove."),
        (8, 4, "Rotate the cream cheese right."),
        (9, 6, "Sweep the bowl to the right of the plate."),
    ]


def test_tasks_table_lists_every_suite(capsys):
    code, out, _ = run(capsys, "tasks")
    assert code == 0
    assert all(title in out for title in ("CoMani-Mod", "CoMani-Act", "CoMani-Seq"))


def test_wrong_suite_is_one_line_naming_choices(capsys):
    code, _, err = run(capsys, "tasks", "--suite", "foo")
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "mod" in lines[0] and "seq" in lines[0]


def test_version(capsys):
    code, out, _ = run(capsys, "--version")
    assert code == 0 and __version__ in out


def test_bench_graphpoint_sizes_times_the_policy_alone(capsys, tmp_path):
    code, out, _ = run(capsys, "bench", "--graphpoint-sizes", "tiny", "--calls", "3",
                       "--out", str(tmp_path))
    assert code == 0, out
    assert "per 10-action chunk" in out
    (path,) = tmp_path.glob("bench_policy-*.json")
    report = json.loads(path.read_text())
    (row,) = report["results"]
    assert row["config"] == "tiny" and row["median_ms"] > 0
    repo = Path(__file__).resolve().parent.parent
    if (repo / ".git").exists():  # the record names the code it measured
        head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], check=True,
                              capture_output=True, text=True).stdout.strip()
        assert report["source_revision"] in (head, f"{head}-dirty")


def test_bench_graphpoint_sizes_honours_threads_and_encoder_precision(capsys, tmp_path):
    import torch

    try:
        code, out, _ = run(capsys, "bench", "--graphpoint-sizes", "tiny", "--calls", "2",
                           "--threads", "2", "--encoder-precision", "float32,bfloat16",
                           "--out", str(tmp_path))
    finally:
        torch.set_num_threads(1)
    assert code == 0, out
    (path,) = tmp_path.glob("bench_policy-*.json")
    rows = json.loads(path.read_text())["results"]
    assert [(r["encoder_precision"], r["threads"]) for r in rows] == [("float32", 2),
                                                                      ("bfloat16", 2)]


def test_train_with_an_incompatible_init_checkpoint_is_one_clear_error(capsys, tmp_path):
    from comani.tasks import suite_tasks
    from policies.common.dataset import write_synthetic_dataset

    data = write_synthetic_dataset(tmp_path / "d.hdf5", suite_tasks("act")[:1],
                                   demos_per_task=2, length=24)
    code, _, err = run(capsys, "train", "--policy", "graphpoint", "--data", str(data),
                         "--config", "tiny", "--steps", "2", "--out", str(tmp_path / "a"))
    assert code == 0, err
    code, _, err = run(capsys, "train", "--policy", "graphpoint", "--data", str(data),
                         "--config", "tiny", "--variant", "no_rpc", "--steps", "2",
                         "--init-from", str(tmp_path / "a"), "--out", str(tmp_path / "b"))
    assert code == 2 and "Traceback" not in err
    assert "config.rpc_prob" in err and "--init-from checkpoint was trained with" in err


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the EGL default is Linux-only")
@pytest.mark.parametrize(("given", "expected"), [(None, "egl"), ("osmesa", "osmesa")])
def test_importing_comani_picks_headless_rendering_unless_told(given, expected):
    """MuJoCo reads MUJOCO_GL at import: without this default every episode on a headless
    machine failed with 'gladLoadGL error' when the variable was not exported."""
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    if given:
        env["MUJOCO_GL"] = given
    code = "import comani, os; print(os.environ['MUJOCO_GL'])"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == expected


def _app_raising(monkeypatch, make_error):
    """``main`` runs the Typer app; swap it for one whose only command raises ``make_error()``."""
    import typer

    import cli.main

    app = typer.Typer(pretty_exceptions_enable=False)

    @app.command()
    def fail() -> None:
        raise make_error()

    @app.command()
    def other() -> None:  # two commands, so the command name is part of the argv
        pass

    monkeypatch.setattr(cli.main, "app", app)
    monkeypatch.delenv("COMANI_DEBUG", raising=False)


def test_comani_errors_are_one_line_even_when_not_value_errors(capsys, monkeypatch):
    from comani.datagen.generate import GenerationError

    _app_raising(monkeypatch, lambda: GenerationError("the run is locked; pass --fresh"))
    code, _, err = run(capsys, "fail")
    assert code == 2 and err == "Error: the run is locked; pass --fresh\n"


def test_a_library_bug_keeps_its_traceback(capsys, monkeypatch):
    """A ValueError from numpy is a bug, not a user mistake: it is raised, not one-lined."""
    import numpy as np

    _app_raising(monkeypatch, lambda: np.reshape(np.zeros(3), (2, 2)))
    with pytest.raises(ValueError, match="reshape"):
        main(["fail"])


def test_a_bare_value_error_raised_by_comani_code_keeps_its_traceback(capsys, monkeypatch):
    """Only a CoManiError is a user mistake: a bare ValueError, even one CoMani's own code
    raises (here an internal invariant of the statistics), is a bug and is raised."""
    from comani.metrics import wilson_interval

    _app_raising(monkeypatch, lambda: wilson_interval(0, 0))
    with pytest.raises(ValueError, match="at least one episode") as raised:
        main(["fail"])
    assert not isinstance(raised.value, CoManiError)
    assert capsys.readouterr().err == ""


def test_a_comani_value_error_for_a_user_mistake_is_one_line(capsys, monkeypatch):
    """A user mistake CoMani reports (a task number of another suite) is a CoManiError that
    still is a ValueError for ``except ValueError`` callers, and prints as one line."""
    from comani.tasks import PaperIndex, Suite, get_task

    with pytest.raises(ValueError) as raised:
        get_task(Suite.MOD, PaperIndex(Suite.ACT, 1))
    assert isinstance(raised.value, CoManiError)
    _app_raising(monkeypatch, lambda: get_task(Suite.MOD, PaperIndex(Suite.ACT, 1)))
    code, _, err = run(capsys, "fail")
    assert code == 2 and err == f"Error: {raised.value}\n" and "belongs to suite act" in err


def test_comani_debug_shows_the_traceback_of_user_errors(monkeypatch):
    from comani.tasks import UnknownTaskError

    _app_raising(monkeypatch, lambda: UnknownTaskError("no task 99"))
    monkeypatch.setenv("COMANI_DEBUG", "1")
    with pytest.raises(UnknownTaskError):
        main(["fail"])


def test_user_facing_error_classes_derive_from_comani_error():
    from comani.datagen.generate import GenerationError
    from comani.datagen.hdf5 import DatasetError
    from comani.errors import CoManiError
    from comani.evaluation.worker import EvaluationError
    from comani.protocol import PolicyOutputError
    from comani.replay import ReplayError
    from comani.sim.assets import AssetsMissingError
    from comani.sim.perception_spec import PerceptionSpecError
    from comani.sim.scene_sets import SceneFileError
    from comani.tasks import InstructionParseError, UnknownTaskError
    from comani.tasks.leakage import LeakageError
    from policies.common.dataset import DatasetFormatError
    from policies.common.training import (
        CheckpointMismatchError,
        CheckpointReadError,
        TrainingDivergedError,
    )
    from policies.remote import RemotePolicyError, ServeError

    classes = (GenerationError, DatasetError, EvaluationError, PolicyOutputError, ReplayError,
               AssetsMissingError, PerceptionSpecError, SceneFileError, InstructionParseError,
               UnknownTaskError, LeakageError, DatasetFormatError, CheckpointMismatchError,
               CheckpointReadError, TrainingDivergedError, RemotePolicyError, ServeError)
    assert [c.__name__ for c in classes if not issubclass(c, CoManiError)] == []
    # The builtin bases callers catch are kept.
    assert issubclass(DatasetError, ValueError) and issubclass(UnknownTaskError, KeyError)
    assert issubclass(SceneFileError, RuntimeError)
    assert str(UnknownTaskError("no task 99")) == "no task 99"  # not KeyError's quoted repr


def _option_help(command: str, option: str) -> str:
    """The help text of ``option`` of ``comani <command>`` (a space separates subcommands)."""
    from typer.main import get_command

    import cli.main

    click_command = get_command(cli.main.app)
    for name in command.split():
        click_command = click_command.commands[name]
    (param,) = [p for p in click_command.params if option in p.opts]
    return param.help or ""


def test_suite_choices_and_help_come_from_the_vocabulary():
    from typing import get_args

    from typer.main import get_command

    import cli.main
    from cli.choices import SuiteChoice
    from comani.tasks import Suite

    def types_in(annotation) -> set:
        return {annotation, *(t for arg in get_args(annotation) for t in types_in(arg))}

    assert [member.value for member in SuiteChoice] == [suite.value for suite in Suite]
    for command in ("tasks", "generate", "scenes", "render", "table"):  # one choice type
        (param,) = [p for p in get_command(cli.main.app).commands[command].params
                    if "--suite" in p.opts]
        assert SuiteChoice in types_in(param.type_descriptor.annotation), command
    for command in ("evaluate", "sweep", "perception"):
        assert _option_help(command, "--suite").startswith("mod, act or seq"), command


def test_help_texts_name_what_the_registries_hold():
    """Names that live in modules too heavy to import for ``--help`` are written out in the
    commands; this keeps those texts in step with their registries."""
    import importlib

    from comani.datagen.hdf5 import OPTIONAL_OBS
    from comani.evaluation.backends import BACKENDS
    from comani.evaluation.runner import RECORD_MODES, SWITCHES
    from comani.evaluation.sweep import DEFAULT_SWEEP
    from comani.policy_registry import TRAINERS
    from comani.sim.perception import SAMPLINGS
    from comani.sim.perception_spec import CAMERA_ALIASES

    expected = {
        ("evaluate", "--record"): RECORD_MODES,
        ("evaluate", "--switch"): SWITCHES,
        ("evaluate", "--backend"): BACKENDS,
        ("evaluate", "--perception"): CAMERA_ALIASES,
        ("sweep", "--settings"): DEFAULT_SWEEP,
        ("perception", "--sampling"): SAMPLINGS,
        ("perception", "--cameras"): CAMERA_ALIASES,
        ("generate", "--obs"): OPTIONAL_OBS,
        ("dataset add-obs", "--obs"): OPTIONAL_OBS,
    }
    configs = None  # the configs every trainer has
    for target in TRAINERS.values():
        package = importlib.import_module(target.partition(":")[0].removesuffix(".training"))
        names = set(package.PRESETS)
        configs = names if configs is None else configs & names
    expected[("train", "--config")] = tuple(sorted(configs))
    for (command, option), names in expected.items():
        text = _option_help(command, option)
        missing = [name for name in names if name not in text]
        assert not missing, f"comani {command} {option} help lacks {missing}: {text!r}"
