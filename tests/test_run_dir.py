"""The shared run-directory machinery (comani.run_dir), the evaluation request and the progress
interface: one lock, one identity comparison, one resume rule for generate, evaluate and train;
directories written before the redesign still resume."""

from __future__ import annotations

import ast
import json
import os
import re
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from comani.evaluation import fakes
from comani.evaluation.records import (
    EPISODES_FILE,
    LOCK_FILE,
    RUN_FILE,
    RunConflictError,
    RunLockedError,
)
from comani.evaluation.request import EvaluationRequest
from comani.evaluation.runner import evaluate, evaluate_request
from comani.evaluation.worker import EvaluationError
from comani.progress import NoProgress, ProgressBar, use_progress
from comani.run_dir import (
    Difference,
    RunDirConflictError,
    RunDirLockedError,
    check_same_run,
    field_differences,
    remaining,
    run_lock,
    write_atomically,
)

REPO = Path(__file__).resolve().parents[1]
FAKE_POLICY = "comani.evaluation.fakes:make_policy"
FAKES = dict(env_factory=fakes.make_env, episode_fn=fakes.run_episode)


# ------------------------------------------------------------------------------ the lock


def test_a_second_writer_is_refused_naming_the_tool_and_the_fix(tmp_path: Path) -> None:
    with run_lock(tmp_path, tool="comani frob"):
        assert (tmp_path / LOCK_FILE).read_text() == str(os.getpid())
        with pytest.raises(RunDirLockedError) as info, run_lock(tmp_path, tool="comani frob"):
            pass
    message = str(info.value)
    assert "another `comani frob`" in message and f"pid {os.getpid()}" in message
    assert "wait for it to finish, or stop it, then rerun" in message
    assert not (tmp_path / LOCK_FILE).exists()  # released: the next writer starts cleanly
    with run_lock(tmp_path, tool="comani frob"):
        pass


def test_a_lock_held_by_a_killed_process_does_not_block(tmp_path: Path) -> None:
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from pathlib import Path; "
         "from comani.run_dir import run_lock\n"
         "with run_lock(Path(sys.argv[1]), tool='comani frob'):\n"
         "    print('held', flush=True); time.sleep(60)", str(tmp_path)],
        stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunDirLockedError, match=f"pid {holder.pid}"), \
                run_lock(tmp_path, tool="comani frob"):
            pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert (tmp_path / LOCK_FILE).exists()  # kill -9 left it behind...
    with run_lock(tmp_path, tool="comani frob"):  # ...and it binds nothing
        pass


def test_each_tool_raises_its_own_error_type(tmp_path: Path) -> None:
    from comani.datagen.generate import GenerationError, generation_lock
    from policies.common.training import TrainingLockedError

    parts = tmp_path / "mod.hdf5.parts"
    with generation_lock(parts), pytest.raises(GenerationError, match="`comani generate`"), \
            generation_lock(parts):
        pass
    with run_lock(tmp_path, tool="x"), pytest.raises(RunLockedError, match="`comani evaluate`"):
        evaluate(FAKE_POLICY, "mod", tasks="0", trials=1, out_dir=tmp_path, progress=False,
                 **FAKES)
    assert issubclass(TrainingLockedError, RunDirLockedError)
    assert issubclass(RunLockedError, RunDirLockedError)


def test_a_second_training_into_the_same_directory_is_refused(tmp_path: Path) -> None:
    from test_training import Pairs, Regression

    from policies.common.training import TrainConfig, TrainingLockedError, train_loop

    cfg = TrainConfig(steps=2, batch_size=16, warmup_steps=0)
    with run_lock(tmp_path, tool="comani train"), \
            pytest.raises(TrainingLockedError, match="another `comani train`"):
        train_loop(Regression(), Pairs(), cfg, tmp_path, policy="toy", config={},
                   dataset_hash="abc")
    assert not list((tmp_path / "checkpoints").glob("step_*.pt"))
    assert train_loop(Regression(), Pairs(), cfg, tmp_path, policy="toy", config={},
                      dataset_hash="abc").step == 2
    assert not (tmp_path / LOCK_FILE).exists()


# ------------------------------------------------------------------------------ identity


def test_differences_are_named_field_by_field_in_one_format() -> None:
    before = {"seed": 0, "policy": "a", "gone": 1}
    now = {"policy": "a", "seed": 7, "new": [1]}
    found = field_differences(before, now)
    assert found == [Difference("seed", 0, 7), Difference("new", None, [1]),
                     Difference("gone", 1, None)]
    assert str(found[0]) == "seed: 0 there, 7 now"
    assert field_differences(before, now, ignore={"seed", "new", "gone"}) == []
    with pytest.raises(RunDirConflictError) as info:
        check_same_run("runs/x", before, now, fix="pass another --out", source="run.json")
    assert str(info.value) == ("runs/x holds a different run (seed: 0 there, 7 now; new: None "
                               "there, [1] now; gone: 1 there, None now; in run.json); pass "
                               "another --out")
    check_same_run("runs/x", now, dict(now), fix="unused")


def test_identity_files_are_replaced_atomically(tmp_path: Path) -> None:
    path = tmp_path / "run.json"
    write_atomically(path, "one\n")
    write_atomically(path, "two\n")
    assert path.read_text() == "two\n" and sorted(p.name for p in tmp_path.iterdir()) == [
        "run.json"]
    with pytest.raises(OSError):
        write_atomically(tmp_path / "missing" / "run.json", "x")
    assert remaining([1, 2, 3, 4], lambda n: n % 2 == 0) == [1, 3]


def test_generation_refuses_other_settings_in_the_shared_format(tmp_path: Path) -> None:
    from test_datagen import settings

    from comani.datagen.generate import GenerationError, run_generation

    run_generation(settings(tmp_path, demos=1))
    changed = replace(settings(tmp_path, demos=1), identity={"obs": ["rgb"]})
    with pytest.raises(GenerationError) as info:
        run_generation(changed)
    assert str(info.value) == (
        f"{tmp_path / 'mod.hdf5.parts'} holds a different run (obs: ['points'] there, ['rgb'] "
        "now); rerun with the original settings to resume, pass --fresh to discard them, or "
        "choose another --out")
    (tmp_path / "mod.hdf5.parts" / "plan.json").write_text('{"seed": 0, "su')  # torn
    with pytest.raises(GenerationError, match=r"plan.json cannot be read .*--fresh"):
        run_generation(settings(tmp_path, demos=1))


# ------------------------------------------------------------------------------ old directories


def test_a_generation_left_by_the_previous_code_resumes(tmp_path: Path) -> None:
    """The pid-file LOCK of the code before the shared lock (its writer killed) and its
    plan.json: the rerun takes over and generates only the missing demos."""
    from test_datagen import settings

    from comani.datagen.generate import run_generation

    first = settings(tmp_path, demos=2)
    run_generation(first)
    parts = tmp_path / "mod.hdf5.parts"
    plan = json.loads((parts / "plan.json").read_text())
    assert (parts / "plan.json").read_text() == json.dumps(plan, indent=2, sort_keys=True) + "\n"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (parts / "LOCK").write_text(str(dead.pid))  # what the old acquire_lock left after kill -9
    next(iter((parts / "demos").glob("*.hdf5"))).unlink()
    report = run_generation(settings(tmp_path, demos=2))
    assert (report.demos, report.new_demos) == (4, 1)
    assert not (parts / "LOCK").exists()


def test_a_committed_simulator_run_is_not_extended_in_a_stand_in_world(tmp_path: Path) -> None:
    """A committed run (records of CoMani's simulator, written before runs named their world)
    resumed with an injected env factory is refused, and nothing is written: the stand-in's
    episodes would be counted in the simulator's SR. (Resuming committed runs on the simulator
    itself, an episode removed and played again: tests/test_records_bit_equal.py.)"""
    import shutil

    committed = REPO / "results" / "runs" / "scripted-mod"
    if not (committed / RUN_FILE).exists():
        pytest.skip(f"{committed} is not in this checkout")
    run = tmp_path / "run"
    shutil.copytree(committed, run)
    stored = json.loads((run / RUN_FILE).read_text())
    lines = (run / EPISODES_FILE).read_text().splitlines(keepends=True)
    (run / EPISODES_FILE).write_text("".join(lines[1:]))
    (run / LOCK_FILE).write_text("999999999")  # a LOCK its killed writer left
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    tasks = ",".join(map(str, stored["tasks"]))
    request = EvaluationRequest("scripted", "mod", tasks=tasks, trials=stored["trials"],
                                seed=stored["seed"], out_dir=run, **FAKES)
    with pytest.raises(RunConflictError,
                       match=re.escape("env_factory: None there, "
                                       "'comani.evaluation.fakes:make_env' now")):
        evaluate_request(request, progress=NoProgress)
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before


# ------------------------------------------------------------------------------ the request


def test_the_request_checks_each_option_once_with_the_option_named() -> None:
    for options, named in [({"image_size": 0}, "--image-size"), ({"trials": 0}, "--trials"),
                           ({"max_steps": 0}, "--max-steps"), ({"switch": "xx"}, "switch"),
                           ({"record": "some"}, "record mode"),
                           ({"policy_timeout": 0}, "--policy-timeout")]:
        with pytest.raises(EvaluationError, match=named):
            EvaluationRequest(FAKE_POLICY, "mod", **options)


def test_run_and_worker_configs_are_derived_from_the_request(tmp_path: Path) -> None:
    request = EvaluationRequest(FAKE_POLICY, "act", tasks="0,2", trials=3, seed=5,
                                max_steps=7, image_size=64, policy_kwargs={"gain": 2},
                                out_dir=tmp_path, perception=" oracle ", policy_timeout=2.0,
                                **FAKES)
    config, chosen, checkpoint = request.run_config()
    assert (config.suite, config.tasks, config.trials, config.seed, config.max_steps,
            config.image_size, config.policy_kwargs, config.perception) == (
        "act", (0, 2), 3, 5, 7, 64, {"gain": 2}, "oracle")
    assert [t.paper_index.value for t in chosen] == [0, 2] and checkpoint is None
    worker = request.worker_config(config, checkpoint, request.run_dir())
    assert (worker.policy, worker.suite, worker.out_dir, worker.seed, worker.max_steps,
            worker.image_size, dict(worker.policy_kwargs), worker.policy_timeout_s,
            worker.env_factory) == (FAKE_POLICY, "act", str(tmp_path.resolve()), 5, 7, 64,
                                    {"gain": 2}, 2.0, fakes.make_env)
    assert EvaluationRequest(FAKE_POLICY, "mod", variant="v").run_dir() == (
        Path.cwd() / "runs" / "comani.evaluation.fakes_make_policy-v-mod")


def test_keyword_evaluate_is_the_request_played(tmp_path: Path) -> None:
    by_keywords = evaluate(FAKE_POLICY, "mod", tasks="0-1", trials=2, out_dir=tmp_path / "a",
                           progress=False, **FAKES)
    by_request = evaluate_request(EvaluationRequest(FAKE_POLICY, "mod", tasks="0-1", trials=2,
                                                    out_dir=tmp_path / "b", **FAKES))
    assert (by_keywords.ran, by_keywords.successes) == (by_request.ran, by_request.successes)
    a, b = ((tmp_path / name / RUN_FILE).read_text() for name in "ab")
    assert a == b


# ------------------------------------------------------------------------------ progress


class RecordingBar(ProgressBar):
    """A renderer that remembers what library code reported."""

    def __init__(self, log: list[tuple[Any, ...]]) -> None:
        self.log = log

    def start(self, total: int, description: str, *, completed: int = 0,
              **fields: Any) -> None:
        self.log.append(("start", total, description, completed, fields))

    def advance(self, n: int = 1, **fields: Any) -> None:
        self.log.append(("advance", n, fields))

    def close(self) -> None:
        self.log.append(("close",))


def test_evaluation_reports_progress_through_the_interface(tmp_path: Path) -> None:
    log: list[tuple[Any, ...]] = []
    options = dict(tasks="0-1", trials=2, out_dir=tmp_path, **FAKES)
    evaluate(FAKE_POLICY, "mod", progress=False, **{**options, "trials": 1})
    summary = evaluate_request(EvaluationRequest(FAKE_POLICY, "mod", **options),
                               progress=lambda: RecordingBar(log))
    kind, total, description, completed, fields = log[0]
    assert (kind, total, description, completed) == ("start", 2, "episodes (2 done before)", 0)
    assert fields["rate"] == "-- ep/min" and fields["sr"].endswith("%")
    advances = [entry for entry in log if entry[0] == "advance"]
    assert len(advances) == summary.ran == 2 and all(entry[1] == 1 for entry in advances)
    assert advances[-1][2]["sr"] == f"{100 * summary.success_rate:.1f}%"
    assert log[-1] == ("close",)


def test_generation_and_training_report_through_the_installed_renderer(tmp_path: Path) -> None:
    from test_datagen import settings
    from test_training import Pairs, Regression

    from comani.datagen.generate import run_generation
    from policies.common.training import TrainConfig, train_loop

    log: list[tuple[Any, ...]] = []
    with use_progress(lambda: RecordingBar(log)):
        run_generation(settings(tmp_path / "gen", demos=2))
        starts = [entry for entry in log if entry[0] == "start"]
        assert [(s[1], s[3]) for s in starts] == [(2, 0), (2, 0)]  # one bar per task
        assert sum(entry[1] for entry in log if entry[0] == "advance") == 4
        log.clear()
        train_loop(Regression(), Pairs(), TrainConfig(steps=4, batch_size=16, log_every=2),
                   tmp_path / "train", policy="toy", config={}, dataset_hash="abc")
    assert log[0] == ("start", 4, "train", 0, {"loss": "-", "rate": ""})
    assert sum(entry[1] for entry in log if entry[0] == "advance") == 4
    assert [e[2]["loss"] for e in log if e[0] == "advance" and e[2]] == [
        e[2]["loss"] for e in log if e[0] == "advance" and "loss" in e[2]]
    assert log[-1] == ("close",)


#: Library modules outside this change that still draw their own bars, and why.
KNOWN_RICH_PROGRESS = {
    "comani/experts/check.py": "issue 18 item 6 splits comani/experts; it moves to the "
                               "interface with that split",
}


def test_library_code_draws_no_progress_of_its_own() -> None:
    """comani/ and policies/ report through comani.progress; only cli/ imports rich.progress."""
    offenders = set()
    for package in ("comani", "policies"):
        for path in sorted((REPO / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names = ([node.module or ""] if isinstance(node, ast.ImportFrom)
                         else [a.name for a in node.names] if isinstance(node, ast.Import)
                         else [])
                if "rich.progress" in names:
                    offenders.add(path.relative_to(REPO).as_posix())
    assert offenders - set(KNOWN_RICH_PROGRESS) == set(), "library code builds rich bars"


def test_without_a_terminal_progress_is_written_as_plain_lines(tmp_path: Path,
                                                               monkeypatch) -> None:
    """A log file (nohup, CI) gets a line every interval and one at the end, not an empty
    live display that prints only when the job is over."""
    import io

    from rich.console import Console

    import cli.progress as cli_progress

    out = io.StringIO()
    console = Console(file=out, force_terminal=False, width=200)
    monkeypatch.setattr(cli_progress, "LINE_INTERVAL_S", 0.0)  # every advance writes
    summary = evaluate_request(EvaluationRequest(FAKE_POLICY, "mod", tasks="0", trials=3,
                                                 out_dir=tmp_path, **FAKES),
                               progress=cli_progress.rich_progress(cli_progress.evaluate_columns,
                                                                   console))
    lines = out.getvalue().splitlines()
    assert len(lines) == summary.ran == 3
    assert lines[0].startswith("episodes: 1/3 (33%), rate ") and "ETA" in lines[0]
    assert lines[-1].startswith("episodes: 3/3 (100%)") and "ETA" not in lines[-1]
    assert f"sr {100 * summary.success_rate:.1f}%" in lines[-1]

    monkeypatch.setattr(cli_progress, "LINE_INTERVAL_S", 3600.0)  # only the end is written
    out.truncate(0), out.seek(0)
    bar = cli_progress.rich_progress(cli_progress.train_columns, console)()
    bar.start(4, "train", loss="-", rate="")
    for _ in range(4):
        bar.advance(1, loss="0.1")
    assert out.getvalue().splitlines() == [out.getvalue().splitlines()[-1]]
    assert out.getvalue().startswith("train: 4/4 (100%), loss 0.1, 0:00:00 elapsed")


def test_a_resumed_bars_eta_counts_only_its_own_steps(monkeypatch) -> None:
    """A training resumed at step 8,000 of 12,000 that does 100 steps in its first minute has
    40 minutes left, not the seconds that 8,100 steps a minute would give."""
    import io

    from rich.console import Console

    import cli.progress as cli_progress

    now = [1000.0]
    monkeypatch.setattr(cli_progress.time, "monotonic", lambda: now[0])
    out = io.StringIO()
    bar = cli_progress.rich_progress(cli_progress.train_columns,
                                     Console(file=out, force_terminal=False, width=200))()
    bar.start(12_000, "train", completed=8_000, loss="-", rate="")
    now[0] += 60.0
    bar.advance(100, loss="0.1")
    assert out.getvalue().strip() == ("train: 8100/12000 (68%), loss 0.1, 0:01:00 elapsed, "
                                      "ETA 0:39:00")
