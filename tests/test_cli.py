"""The CLI as a user meets it: JSON schema of `comani tasks`, one-line errors, --version."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cli.main import main
from comani import __version__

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
