"""Backends agree with each other, and a hard kill neither loses records nor leaks workers."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from comani.episode_records import EpisodeRecord
from comani.evaluation.records import EPISODES_FILE, compare_runs, read_episodes
from comani.metrics import synthetic_episode, write_run
from comani.tasks import CodeId, Suite, get_task
from tests.test_runner import FAKE_POLICY, REPO, run_fake

# ------------------------------------------------------------------------------ compare_runs


def record(init: int, success: bool = True, wall_time: float = 1.0) -> EpisodeRecord:
    made = synthetic_episode(get_task(Suite.MOD, CodeId(Suite.MOD, 1)), init, success=success)
    made.result["wall_time"] = wall_time
    return replace(made, wall_time=wall_time)


def test_compare_runs_ignores_order_and_timings(tmp_path: Path) -> None:
    a = write_run(tmp_path / "a", [record(0), record(1)])
    b = write_run(tmp_path / "b", [record(1, wall_time=9.0), record(0, wall_time=3.0)])
    assert compare_runs(a, b) == []


def test_compare_runs_names_missing_duplicate_and_differing_episodes(tmp_path: Path) -> None:
    a = write_run(tmp_path / "a", [record(0), record(1), record(2)])
    b = write_run(tmp_path / "b", [record(0), record(0), record(1, success=False)])
    problems = compare_runs(a, b)
    assert any("init 0 es is recorded more than once" in p for p in problems)
    assert any("init 2 es only in" in p for p in problems)
    assert any("init 1 es: result.success: true != false" in p for p in problems)


def test_compare_runs_cli_exit_code(tmp_path: Path) -> None:
    a = write_run(tmp_path / "a", [record(0)])
    b = write_run(tmp_path / "b", [record(0, success=False)])
    module = [sys.executable, "-m", "comani.evaluation.records"]
    same = subprocess.run([*module, str(a), str(a)], cwd=REPO, capture_output=True, text=True)
    assert same.returncode == 0 and "1 episodes agree" in same.stdout
    differ = subprocess.run([*module, str(a), str(b)], cwd=REPO, capture_output=True, text=True)
    assert differ.returncode == 1 and "result.success" in differ.stdout


# ------------------------------------------------------------------------------ ray vs local


def test_ray_and_local_pool_give_the_same_records(tmp_path: Path) -> None:
    """Two workers each, a policy drawing from the global RNG: seeds are per episode."""
    pytest.importorskip("ray")
    run_fake(tmp_path / "local", variant="noisy", backend="local", workers=2)
    run_fake(tmp_path / "ray", variant="noisy", backend="ray", workers=2)
    assert len(read_episodes(tmp_path / "ray" / EPISODES_FILE)) == 12
    assert compare_runs(tmp_path / "local", tmp_path / "ray") == []
    successes = [r["result"]["success"] for r in read_episodes(tmp_path / "ray" / EPISODES_FILE)]
    assert any(successes) and not all(successes)  # the comparison is not trivially equal


@pytest.mark.sim
@pytest.mark.slow
def test_real_sim_ray_matches_local(tmp_path: Path) -> None:
    """The scripted expert in MuJoCo through `comani evaluate` on both backends."""
    pytest.importorskip("ray")
    pytest.importorskip("mujoco")
    common = ["--policy", "scripted", "--suite", "mod", "--tasks", "0,4", "--trials", "2",
              "--max-steps", "60", "--workers", "2", "--no-progress"]
    comani = Path(sys.executable).with_name("comani")  # the console script, as a user runs it
    if not comani.exists():
        pytest.skip("the comani console script is not installed next to this python")
    for backend in ("local", "ray"):
        done = subprocess.run([str(comani), "evaluate", *common,
                               "--backend", backend, "--out", str(tmp_path / backend)],
                              cwd=REPO, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stdout + done.stderr
    assert len(read_episodes(tmp_path / "ray" / EPISODES_FILE)) == 4
    assert compare_runs(tmp_path / "local", tmp_path / "ray") == []


# ------------------------------------------------------------------------------ kill -9


def session_members(sid: int) -> list[int]:
    """Live (not zombie) processes of session ``sid``, from /proc."""
    members = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        state, _ppid, _pgrp, session = stat.rsplit(")", 1)[1].split()[:4]
        if int(session) == sid and state != "Z":
            members.append(int(entry.name))
    return members


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
def test_kill_9_of_the_main_process_ends_its_workers_and_resume_is_exact(tmp_path: Path) -> None:
    """`kill -9 PID` of `comani evaluate -w 2` (workers not signalled), a record cut off
    mid-write, then the same command again: the workers leave by themselves, the cut record is
    replayed, and the run equals one that was never interrupted."""
    out = tmp_path / "killed"
    script = (
        "from comani.evaluation import fakes\n"
        "from comani.evaluation.runner import evaluate\n"
        f"evaluate({FAKE_POLICY!r}, 'mod', tasks='0-3', trials=10, out_dir={str(out)!r},\n"
        "         variant='slow', workers=2, progress=False, env_factory=fakes.make_env,\n"
        "         episode_fn=fakes.run_episode)\n"
    )
    child = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while len(read_episodes(out / EPISODES_FILE)) < 3:
            assert child.poll() is None and time.monotonic() < deadline, "child ended too early"
            time.sleep(0.02)
        assert len(session_members(child.pid)) >= 3  # the evaluator and its two workers
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
        deadline = time.monotonic() + 15
        while session_members(child.pid):
            assert time.monotonic() < deadline, "worker processes outlived a kill -9"
            time.sleep(0.1)
    finally:
        for pid in session_members(child.pid):  # only on failure: never leave them behind
            os.kill(pid, signal.SIGKILL)

    done_before = read_episodes(out / EPISODES_FILE)
    assert 3 <= len(done_before) < 40
    with open(out / EPISODES_FILE, "a") as handle:  # what a kill during a write leaves
        handle.write('{"suite": "mod", "code_id": 1, "init_index": 9, "swi')
    summary = run_fake(out, tasks="0-3", trials=10, variant="slow", workers=2)
    assert summary.skipped == len(done_before) and summary.ran == 40 - len(done_before)
    run_fake(tmp_path / "clean", tasks="0-3", trials=10, variant="slow")
    assert compare_runs(out, tmp_path / "clean") == []
