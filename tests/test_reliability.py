"""Issue 16: a run directory never holds a wrong or mixed result, and every failure is named.

Each test injects one fault (a lost server, a hung policy, a full disk, a second evaluator, a
changed option, a moved checkout) into an evaluation on the fake env and checks the behaviour.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from comani import episode_records
from comani.checkers import CHECKERS_VERSION
from comani.evaluation import fakes
from comani.evaluation.records import (
    EPISODES_FILE,
    LOCK_FILE,
    RUN_FILE,
    DiskFullError,
    RunConfig,
    RunConflictError,
    RunLockedError,
    compare_runs,
    identity_of,
    portable_path,
    read_episodes,
    run_lock,
    sha256_of,
)
from comani.evaluation.runner import evaluate
from comani.evaluation.worker import EvaluationError

FAKE_POLICY = "comani.evaluation.fakes:make_policy"
REPO = Path(__file__).resolve().parents[1]
FAKE_ENV_ARGS = ["--env-factory", "comani.evaluation.fakes:make_env",
                 "--episode-fn", "comani.evaluation.fakes:run_episode"]


def run_fake(out: Path, **options: Any):
    kwargs: dict[str, Any] = dict(tasks="0-2", trials=3, out_dir=out, progress=False,
                                  env_factory=fakes.make_env, episode_fn=fakes.run_episode)
    kwargs.update(options)
    return evaluate(kwargs.pop("policy", FAKE_POLICY), kwargs.pop("suite", "mod"), **kwargs)


def cli(*args: str) -> tuple[int, str, str]:
    """``comani ARGS`` in this process: (exit code, stdout, stderr)."""
    import contextlib
    import io

    from cli.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(args))
    return code, out.getvalue(), err.getvalue()


# ------------------------------------------------------------------ 1: error records


def test_a_lost_server_makes_error_records_that_a_rerun_replaces(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    clean = run_fake(tmp_path / "clean", variant="lost")
    monkeypatch.setattr(fakes, "SERVER_DOWN", True)
    down = run_fake(tmp_path / "run", variant="lost")
    assert down.ran == 9 and down.finished == 0 and down.unevaluated == 9
    assert down.not_evaluated == {"FakeServerLost": 9}
    assert "lost the policy server" in down.not_evaluated_reasons["FakeServerLost"]
    records = read_episodes(tmp_path / "run" / EPISODES_FILE)
    assert all(r["status"] == "error" and r["result"] is None for r in records)
    monkeypatch.setattr(fakes, "SERVER_DOWN", False)
    back = run_fake(tmp_path / "run", variant="lost")
    assert back.ran == 9 and back.skipped == 0 and back.unevaluated == 0
    assert back.successes == clean.successes and back.finished == 9
    assert compare_runs(tmp_path / "clean", tmp_path / "run") == []
    assert run_fake(tmp_path / "run", variant="lost").ran == 0


def test_cli_exits_non_zero_naming_what_could_not_be_evaluated(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(fakes, "SERVER_DOWN", True)
    code, out, _ = cli("evaluate", "-p", FAKE_POLICY, "-s", "mod", "-t", "0", "-n", "2",
                       "--variant", "lost", "--out", str(tmp_path), "--no-progress",
                       *FAKE_ENV_ARGS)
    assert code == 1
    assert "2 episode(s) could not be evaluated" in " ".join(out.split())
    assert "FakeServerLost x2" in out


def test_table_counts_error_records_and_never_folds_them_into_sr(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from comani import metrics

    run_fake(tmp_path, tasks="0", trials=2, variant="lost")
    monkeypatch.setattr(fakes, "SERVER_DOWN", True)
    run_fake(tmp_path, tasks="0", trials=4, variant="lost")  # trials 2-3 cannot be evaluated
    episodes = metrics.load_runs([tmp_path])
    assert len(episodes) == 2
    errors = metrics.load_error_records([tmp_path])
    assert sorted(errors["init_index"]) == [2, 3]
    code, _, err = cli("table", str(tmp_path))
    assert code == 0
    assert "2 episode(s) could not be evaluated (FakeServerLost x2" in " ".join(err.split())


def test_invalid_option_is_refused_before_the_first_episode(tmp_path: Path) -> None:
    with pytest.raises(EvaluationError, match="--image-size must be at least 1"):
        run_fake(tmp_path / "run", image_size=0)
    with pytest.raises(EvaluationError, match="--policy-timeout"):
        run_fake(tmp_path / "run", policy_timeout=0)
    assert not (tmp_path / "run").exists()


def test_a_simulator_error_is_an_error_record_not_a_failure(tmp_path: Path) -> None:
    def broken_rollout(env: Any, policy: Any, task: Any, init_index: int, **kw: Any) -> Any:
        if init_index == 1:
            raise RuntimeError("MuJoCo: simulation unstable")
        return fakes.run_episode(env, policy, task, init_index, **kw)

    summary = run_fake(tmp_path, episode_fn=broken_rollout)
    assert summary.finished == 6 and summary.unevaluated == 3
    record = next(r for r in read_episodes(tmp_path / EPISODES_FILE) if r["init_index"] == 1)
    assert record["status"] == "error" and "simulation unstable" in record["error"]


def test_policy_faults_stay_episode_failures(tmp_path: Path) -> None:
    summary = run_fake(tmp_path, variant="exit")  # sys.exit inside infer
    assert summary.finished == 9 and summary.successes == 0 and summary.unevaluated == 0
    record = read_episodes(tmp_path / EPISODES_FILE)[0]
    assert "status" not in record and "sys.exit(3)" in record["result"]["error"]


# ------------------------------------------------------------------ 3, 4: run identity


@pytest.mark.parametrize(("change", "named"), [
    ({"seed": 7}, "seed: 0 there, 7 now"),
    ({"max_steps": 5}, "max_steps: None there, 5 now"),
    ({"policy_kwargs": {"gain": 2}}, "policy_kwargs"),
    ({"image_size": 64}, "image_size: 128 there, 64 now"),
    ({"switch": "ss"}, "switch"),
    ({"variant": "noisy"}, "variant"),
    # an injected world, then CoMani's simulator: two worlds in one SR
    ({"env_factory": None}, "env_factory: 'comani.evaluation.fakes:make_env' there, None now"),
])
def test_resume_with_other_settings_is_refused_and_run_json_kept(
        tmp_path: Path, change: dict[str, Any], named: str) -> None:
    run_fake(tmp_path, trials=1)
    before = (tmp_path / RUN_FILE).read_bytes()
    with pytest.raises(RunConflictError, match="holds a different run") as info:
        run_fake(tmp_path, trials=1, **change)
    assert named in str(info.value)
    assert (tmp_path / RUN_FILE).read_bytes() == before
    assert len(read_episodes(tmp_path / EPISODES_FILE)) == 3


def test_injected_functions_are_named_alike_from_python_and_the_cli() -> None:
    from comani.evaluation.request import injected
    from comani.evaluation.worker import DEFAULT_ENV_FACTORY

    assert injected(fakes.make_env) == "comani.evaluation.fakes:make_env"
    assert injected("comani.evaluation.fakes:make_env") == "comani.evaluation.fakes:make_env"
    assert injected(DEFAULT_ENV_FACTORY) is None  # CoMani's own is recorded as nothing
    assert injected(None) is None


def test_records_judged_by_other_checkers_are_not_resumed_into(tmp_path: Path) -> None:
    run_fake(tmp_path, trials=1)
    for name in (EPISODES_FILE, RUN_FILE):
        path = tmp_path / name
        path.write_text(path.read_text().replace(f'"checkers_version": "{CHECKERS_VERSION}"',
                                                 '"checkers_version": "0"'))
    with pytest.raises(RunConflictError, match="checkers_version: '0' there"):
        run_fake(tmp_path, trials=2)


def test_each_record_is_checked_even_without_run_json(tmp_path: Path) -> None:
    run_fake(tmp_path, trials=1)
    (tmp_path / RUN_FILE).unlink()
    with pytest.raises(RunConflictError, match=r"policy: .* there"):
        run_fake(tmp_path, trials=1, policy="comani.evaluation.fakes:make_not_a_policy")


def test_identity_reads_legacy_records_and_new_fields_are_one_line() -> None:
    legacy = {"policy": "scripted", "suite": "mod", "switch": "es", "seed": 0,
              "checkpoint": None, "checkpoint_sha256": None, "variant": None,
              "max_steps": None, "policy_kwargs": {}}
    identity = identity_of(legacy)
    assert identity["image_size"] == 128 and identity["checkers_version"] == "1"
    assert set(identity) == set(RunConfig(policy="scripted", suite="mod").identity())


# ------------------------------------------------------------------ 5, 6: lock and failed starts


def test_a_second_evaluator_on_the_same_directory_is_refused(tmp_path: Path) -> None:
    tmp_path.mkdir(exist_ok=True)
    with run_lock(tmp_path), pytest.raises(RunLockedError, match="another `comani evaluate`"):
        run_fake(tmp_path)
    assert not (tmp_path / LOCK_FILE).exists()
    assert run_fake(tmp_path).ran == 9


def test_a_stale_lock_after_kill_9_does_not_block(tmp_path: Path) -> None:
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / LOCK_FILE).write_text(str(dead.pid))  # a lock file nobody holds any more
    assert run_fake(tmp_path).ran == 9


def test_two_cli_evaluators_run_each_episode_once(tmp_path: Path) -> None:
    command = [sys.executable, "-m", "cli.main", "evaluate", "-p", FAKE_POLICY, "-s", "mod",
               "-t", "0-2", "-n", "20", "--variant", "slow", "--out", str(tmp_path),
               "--no-progress", *FAKE_ENV_ARGS]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    first = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (tmp_path / LOCK_FILE).exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    second = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True)
    first.communicate(timeout=120)
    assert first.returncode == 0
    if second.returncode == 2:  # started while the first held the directory
        assert "another `comani evaluate`" in second.stderr
        assert len(second.stderr.strip().splitlines()) == 1
    else:  # the first had finished already: the second found nothing to do
        assert "ran 0" in second.stdout
    assert len(read_episodes(tmp_path / EPISODES_FILE)) == 60


def test_a_failed_start_does_not_block_its_out(tmp_path: Path) -> None:
    with pytest.raises(EvaluationError, match="not a policy"):
        run_fake(tmp_path, policy="comani.evaluation.fakes:make_not_a_policy")
    assert not read_episodes(tmp_path / EPISODES_FILE)
    assert run_fake(tmp_path).ran == 9  # the corrected command is not refused


# ------------------------------------------------------------------ 9, 11, 12


def test_a_hung_policy_call_ends_its_episode_as_an_error(tmp_path: Path) -> None:
    summary = run_fake(tmp_path, tasks="0", variant="hang", policy_timeout=0.5)
    assert summary.finished == 2 and summary.not_evaluated == {"PolicyTimeoutError": 1}
    hung = next(r for r in read_episodes(tmp_path / EPISODES_FILE) if r["init_index"] == 1)
    assert "took longer than 0.5 s (--policy-timeout)" in hung["error"]


class _FillingFile:
    """A file on a disk that fills up after ``room`` bytes (like a tiny filesystem)."""

    def __init__(self, path: Path, room: int) -> None:
        self._file = open(path, "a", encoding="utf-8")  # noqa: SIM115
        self.room = room

    def write(self, text: str) -> int:
        if len(text) > self.room:
            self._file.write(text[: self.room])
            self._file.flush()
            self.room = 0
            raise OSError(errno.ENOSPC, "No space left on device")
        self.room -= len(text)
        return self._file.write(text)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._file, name)


def test_a_full_disk_stops_with_one_line_and_keeps_whole_records(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run_fake(tmp_path / "probe", trials=1, tasks="0")
    size = (tmp_path / "probe" / EPISODES_FILE).stat().st_size
    monkeypatch.setattr(episode_records, "_open_for_append",
                        lambda path: _FillingFile(path, int(2.5 * size)))
    with pytest.raises(DiskFullError, match=r"no space left on .*the 2 episode"):
        run_fake(tmp_path / "run")
    data = (tmp_path / "run" / EPISODES_FILE).read_bytes()
    assert data.endswith(b"\n") and len(read_episodes(tmp_path / "run" / EPISODES_FILE)) == 2
    assert not (tmp_path / "run" / LOCK_FILE).exists()
    monkeypatch.undo()
    assert run_fake(tmp_path / "run").ran == 7


def test_duplicated_records_are_counted_once(tmp_path: Path) -> None:
    run_fake(tmp_path)
    path = tmp_path / EPISODES_FILE
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines + lines[:2]))
    summary = run_fake(tmp_path)
    assert summary.finished == 9 and summary.planned == 9 and summary.ran == 0


def test_a_finished_run_is_resumed_and_tabled_without_writing(tmp_path: Path) -> None:
    run_fake(tmp_path)
    before = {p.name: p.stat().st_mtime_ns for p in tmp_path.iterdir()}
    assert run_fake(tmp_path).ran == 0
    code, _, _ = cli("table", str(tmp_path))
    assert code == 0
    assert {p.name: p.stat().st_mtime_ns for p in tmp_path.iterdir()} == before


def test_a_grown_run_says_so_in_run_json_and_keeps_its_identity(tmp_path: Path) -> None:
    run_fake(tmp_path, tasks="0-2", trials=1)
    first = json.loads((tmp_path / RUN_FILE).read_text())
    run_fake(tmp_path, tasks="0-2", trials=2)  # more trials
    run_fake(tmp_path, tasks="1,3", trials=1)  # another task
    grown = json.loads((tmp_path / RUN_FILE).read_text())
    assert grown["trials"] == 2 and grown["tasks"] == [0, 1, 2, 3]
    assert len(grown["task_code_ids"]) == 4 and grown["task_code_ids"][:3] == \
        first["task_code_ids"]
    assert {k: v for k, v in grown.items() if k not in ("tasks", "task_code_ids", "trials")} \
        == {k: v for k, v in first.items() if k not in ("tasks", "task_code_ids", "trials")}
    before = (tmp_path / RUN_FILE).read_bytes()
    run_fake(tmp_path, tasks="4", trials=1)  # a task that plays, inside the widest trials
    run_fake(tmp_path, tasks="0", trials=2)  # a subset: nothing to play, nothing rewritten
    assert json.loads((tmp_path / RUN_FILE).read_text())["tasks"] == [0, 1, 2, 3, 4]
    assert json.loads(before)["tasks"] == [0, 1, 2, 3]


# ------------------------------------------------------------------ 13: portable records


def test_checkpoints_are_stored_relative_to_the_checkout_and_identified_by_hash(
        tmp_path: Path) -> None:
    assert portable_path(REPO / "policies" / "x.pt") == "policies/x.pt"
    here, there = tmp_path / "clone_a", tmp_path / "clone_b"
    (here / "weights").mkdir(parents=True)
    (here / "weights" / "w.pt").write_bytes(b"weights")
    run_fake(here / "run", checkpoint=str(here / "weights" / "w.pt"))
    shutil.copytree(here, there)
    shutil.rmtree(here)  # the original checkout is gone
    assert run_fake(there / "run", checkpoint=str(there / "weights" / "w.pt")).ran == 0
    (there / "weights" / "w.pt").write_bytes(b"retrained")
    with pytest.raises(RunConflictError, match="checkpoint"):
        run_fake(there / "run", checkpoint=str(there / "weights" / "w.pt"))


def _committed_runs() -> list[Path]:
    """The run directories git tracks under results/runs (all of them outside a git checkout):
    a run still being evaluated there is not committed yet."""
    runs = sorted(p for p in (REPO / "results" / "runs").glob("*") if (p / RUN_FILE).exists())
    listed = subprocess.run(["git", "ls-files", "results/runs"], cwd=REPO, capture_output=True,
                            text=True)
    if listed.returncode != 0:
        return runs
    tracked = set(listed.stdout.split())
    return [run for run in runs if f"results/runs/{run.name}/{RUN_FILE}" in tracked]


def test_committed_runs_store_no_absolute_paths_and_still_load() -> None:
    from comani import metrics

    runs = _committed_runs()
    assert runs
    for run in runs:
        config = json.loads((run / RUN_FILE).read_text())
        checkpoint = config.get("checkpoint")
        assert checkpoint is None or not Path(checkpoint).is_absolute(), run
    assert len(metrics.load_runs(runs)) > 0


#: Committed runs whose weights a clone does not have, and why. Every other committed run's
#: checkpoint is in the repository with the hash its records cite, so it re-runs from a clone.
WEIGHTS_NOT_COMMITTED = {
    **dict.fromkeys(
        [f"table-v-{variant}-2500-mod"
         for variant in ("full", "no_language", "raw_language", "absolute_coords")],
        "Table V at one CPU budget: the four training checkpoints (optimiser state included, "
        "which the records' hashes cover) stay out of git; scripts/table_v.sh retrains them"),
    **dict.fromkeys(
        [f"{name}-small-mod" for name in ("act", "diffusion_policy", "dp3", "point_policy")],
        "smoke runs under checkers version 1 (docs/baselines.md), kept as the record of what "
        "was measured then; their weights were never committed"),
}


def test_every_committed_run_cites_weights_a_clone_has() -> None:
    """#20: a committed run names a checkpoint tracked by git, with the hash its records cite."""
    listed = subprocess.run(["git", "ls-files", "-z", "policies", "results"], cwd=REPO,
                            capture_output=True, text=True)
    if listed.returncode != 0:
        pytest.skip("not a git checkout")
    tracked = set(listed.stdout.split("\0"))
    for run in _committed_runs():
        config = json.loads((run / RUN_FILE).read_text())
        checkpoint = config.get("checkpoint")
        if checkpoint is None or run.name in WEIGHTS_NOT_COMMITTED:
            continue
        assert checkpoint in tracked, (
            f"results/runs/{run.name} cites {checkpoint}, which git does not track: export it "
            "(comani export-checkpoint) into policies/, commit it and evaluate from the export")
        assert sha256_of(REPO / checkpoint) == config["checkpoint_sha256"], run.name
    assert set(WEIGHTS_NOT_COMMITTED) <= {run.name for run in _committed_runs()}


def test_a_committed_run_resumes_from_a_clone_elsewhere(tmp_path: Path) -> None:
    """Copied out of the checkout, the committed scripted-mod run needs nothing new: "ran 0".
    When the checkers change, this fails until the committed run is re-evaluated under them."""
    run = REPO / "results" / "runs" / "scripted-mod"
    shutil.copytree(run, tmp_path / "scripted-mod")
    judged_by = identity_of(read_episodes(run / EPISODES_FILE)[0]["config"])["checkers_version"]
    assert judged_by == CHECKERS_VERSION, (
        f"results/runs/scripted-mod was judged by checkers {judged_by}; re-run it "
        f"(comani evaluate --policy scripted --suite mod --out results/runs/scripted-mod)")
    code, out, err = cli("evaluate", "-p", "scripted", "-s", "mod", "--out",
                         str(tmp_path / "scripted-mod"), "--no-progress")
    assert code == 0 and "(ran 0, 540 already done)" in " ".join(out.split()), err


def test_a_run_judged_by_other_checkers_is_refused(tmp_path: Path) -> None:
    """A committed run from before checkers version 2 (its records carry no version) names the
    version difference."""
    run = REPO / "results" / "runs" / "act-small-mod"
    shutil.copytree(run, tmp_path / "old")
    config = json.loads((run / RUN_FILE).read_text())
    assert "checkers_version" not in config  # judged by version 1
    code, _, err = cli("evaluate", "-p", config["policy"], "-s", "mod", "--out",
                       str(tmp_path / "old"), "--no-progress")
    assert code == 2 and "checkers_version: '1' there" in err, err


# ------------------------------------------------------------------ 10: no tracebacks


def test_records_module_names_a_missing_or_corrupt_directory(tmp_path: Path) -> None:
    run_fake(tmp_path / "good", trials=1)
    (tmp_path / "corrupt").mkdir()
    (tmp_path / "corrupt" / EPISODES_FILE).write_text("{not json\n{}\n")
    for other in ("missing", "corrupt"):
        done = subprocess.run([sys.executable, "-m", "comani.evaluation.records",
                               str(tmp_path / "good"), str(tmp_path / other)],
                              capture_output=True, text=True, cwd=REPO)
        assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
        assert "Traceback" not in done.stderr and "differences" not in done.stdout


def test_replay_of_a_garbage_file_is_one_line(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    garbage = tmp_path / "garbage.rrd"
    garbage.write_bytes(os.urandom(256))
    code, _, err = cli("replay", str(garbage), "--export", str(tmp_path / "x.mp4"))
    assert code == 2 and len(err.strip().splitlines()) == 1 and "not a readable" in err


# ------------------------------------------------------------------ 12: smaller ones


def test_a_wrong_shape_is_reported_as_returned() -> None:
    import numpy as np

    from comani.protocol import PolicyOutputError, validate_output

    with pytest.raises(PolicyOutputError, match=r"got \(3,\)$"):
        validate_output({"actions": np.zeros(3)})
    assert validate_output({"actions": np.zeros(7)})[0].shape == (1, 7)


def test_a_record_of_another_suite_in_a_run_is_named_not_tabled(tmp_path: Path) -> None:
    run_fake(tmp_path / "mod", trials=1)
    run_fake(tmp_path / "act", suite="act", tasks="0", trials=1)
    odd = read_episodes(tmp_path / "act" / EPISODES_FILE)[0]
    with (tmp_path / "mod" / EPISODES_FILE).open("a") as handle:
        handle.write(json.dumps(odd) + "\n")
    code, _, err = cli("table", str(tmp_path / "mod"))
    assert code == 2 and "a act record in a mod run" in err and len(err.splitlines()) == 1


def _tiny_dataset(path: Path, demos: int = 2) -> Path:
    from test_hdf5 import make_demo, write  # tests/ is on sys.path (pytest's rootdir import)

    return write(path, [make_demo(3, 6, seed) for seed in range(demos)])


def test_dataset_info_names_a_deleted_demo(tmp_path: Path) -> None:
    import h5py

    path = _tiny_dataset(tmp_path / "d.hdf5")
    with h5py.File(path, "r+") as handle:
        del handle["data"]["demo_1"]
    code, out, _ = cli("dataset", "info", str(path))
    assert code == 0 and "lacks (demo_1)" in " ".join(out.split())
    code, out, _ = cli("dataset", "info", str(path), "--json")
    assert json.loads(out)["missing_demos"] == ["demo_1"]


def test_dataset_verify_refuses_a_negative_limit(tmp_path: Path) -> None:
    code, _, err = cli("dataset", "verify", str(_tiny_dataset(tmp_path / "d.hdf5")),
                       "--limit", "-1")
    assert code == 2 and "--limit" in err and len(err.strip().splitlines()) == 1


@pytest.mark.sim
def test_dataset_verify_names_an_unreadable_demo_and_checks_the_rest(tmp_path: Path) -> None:
    import h5py

    path = _tiny_dataset(tmp_path / "d.hdf5", demos=3)
    with h5py.File(path, "r+") as handle:
        del handle["data"]["demo_0"]["obs"]["object_poses"]
    code, out, _ = cli("dataset", "verify", str(path))
    text = " ".join(out.split())
    assert code == 1 and "demo_0: cannot be replayed" in text
    assert "/3 demos replay" in text  # every demo was tried


# ------------------------------------------------------------------ 9: a real tiny filesystem


@pytest.fixture
def tiny_disk(tmp_path: Path):
    """A 256 KiB tmpfs (needs mount rights: root in a container with CAP_SYS_ADMIN)."""
    mount = tmp_path / "tiny"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tiny tmpfs here: {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=False)


def test_evaluate_on_a_full_disk_is_one_line_and_resumes(tiny_disk: Path) -> None:
    filler = tiny_disk / "filler"
    out = tiny_disk / "run"
    filler.write_bytes(b"\0" * (200 * 1024))
    with pytest.raises(DiskFullError, match="no space left on"):
        run_fake(out, tasks="0-17", trials=3)
    kept = read_episodes(out / EPISODES_FILE)
    assert 0 < len(kept) < 54 and (out / EPISODES_FILE).read_bytes().endswith(b"\n")
    filler.unlink()
    assert run_fake(out, tasks="0-17", trials=3).ran == 54 - len(kept)


def test_generate_on_a_full_disk_names_it_and_leaves_no_temporaries(tiny_disk: Path) -> None:
    from test_datagen import settings

    from cli.datagen import generation_failure
    from comani.datagen.generate import GenerationError, demos_dir, run_generation

    with pytest.raises((GenerationError, OSError)) as info:
        run_generation(settings(tiny_disk, demos=40, workers=2))
    message = generation_failure(tiny_disk / "mod.hdf5", info.value)
    print(f"{type(info.value).__name__}: {str(info.value)[:200]!r} -> {message}")
    assert message.startswith(f"no space left on {tiny_disk}")
    leftovers = [p.name for p in tiny_disk.rglob("*.tmp")]
    assert leftovers == []
    assert f"{len(list(demos_dir(tiny_disk / 'mod.hdf5').glob('*.hdf5')))} finished" in message


def test_unknown_observation_keys_are_refused_before_the_first_episode(tmp_path: Path) -> None:
    with pytest.raises(EvaluationError, match=r"unknown observation keys \['rgbd'\]"):
        run_fake(tmp_path, variant="typo_keys")
    assert not read_episodes(tmp_path / EPISODES_FILE)


def test_fake_env_knows_the_real_envs_keys() -> None:
    pytest.importorskip("mujoco")
    from comani.sim.env import CAMERA_KEYS

    assert fakes.CAMERA_KEYS == CAMERA_KEYS


@pytest.mark.parametrize("contents", [b"", b"hello, a text file\n", bytes(range(256)) * 2])
def test_a_corrupt_checkpoint_is_one_line_and_blocks_nothing(tmp_path: Path,
                                                              contents: bytes) -> None:
    pytest.importorskip("torch")
    checkpoint = tmp_path / "bad.pt"
    checkpoint.write_bytes(contents)
    out = tmp_path / "run"
    code, _, err = cli("evaluate", "-p", "graphpoint", "-s", "mod", "-t", "0", "-n", "1",
                       "-c", str(checkpoint), "--out", str(out), "--no-progress", *FAKE_ENV_ARGS)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "not a readable checkpoint" in err or "empty file" in err
    assert "weights_only" not in err and not (out / RUN_FILE).exists()
    code, out_text, _ = cli("evaluate", "-p", FAKE_POLICY, "-s", "mod", "-t", "0", "-n", "1",
                            "--out", str(out), "--no-progress", *FAKE_ENV_ARGS)
    assert code == 0 and "ran 1" in out_text


def test_weights_changed_during_a_run_are_refused_when_a_policy_is_built(tmp_path: Path) -> None:
    """A worker builds its policy on its first episode, and again after a timeout: if the file
    at the checkpoint path changed since the run began (a trainer writing it), the records would
    name weights that did not play; the build refuses instead."""
    from comani.evaluation.request import EvaluationRequest
    from comani.evaluation.worker import build_policy

    weights = tmp_path / "weights.pt"
    weights.write_bytes(b"the weights the run began with")
    request = EvaluationRequest(FAKE_POLICY, "mod", tasks="0", trials=1, checkpoint=str(weights),
                                out_dir=tmp_path / "run")
    config, _, checkpoint = request.run_config()
    worker = request.worker_config(config, checkpoint, tmp_path / "run")
    build_policy(worker)  # the same weights: built
    weights.write_bytes(b"a trainer's newer weights")
    with pytest.raises(EvaluationError, match="changed during the run"):
        build_policy(worker)
