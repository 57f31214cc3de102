"""The evaluation runner on the fake env: protocol, records, resume, failures, workers, errors."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import typer
from typer.testing import CliRunner

from comani.evaluation import fakes
from comani.evaluation.backends import check_backend_options
from comani.evaluation.records import (
    EPISODES_FILE,
    RUN_FILE,
    EpisodeKey,
    EpisodeWriter,
    RecordsCorruptError,
    RunConflictError,
    compare_runs,
    read_episodes,
)
from comani.evaluation.runner import episode_seed, evaluate, plan_episodes
from comani.evaluation.worker import EvaluationError
from comani.tasks import CodeId, PaperIndex, Suite, get_task, parse_task_list
from policies.registry import UnknownPolicyError

FAKE_POLICY = "comani.evaluation.fakes:make_policy"
REPO = Path(__file__).resolve().parents[1]


def run_fake(out: Path, **options: Any):
    """evaluate() on the fake env; options override a small default run."""
    kwargs: dict[str, Any] = dict(tasks="0-2", trials=4, out_dir=out, progress=False,
                                  env_factory=fakes.make_env, episode_fn=fakes.run_episode)
    kwargs.update(options)
    return evaluate(kwargs.pop("policy", FAKE_POLICY), kwargs.pop("suite", "mod"), **kwargs)


def stripped(record: Any) -> Any:
    """A record without what legitimately differs between runs (timings, the output path)."""
    if isinstance(record, dict):
        return {k: stripped(v) for k, v in record.items() if k != "wall_time"}
    if isinstance(record, list):
        return [stripped(v) for v in record]
    return record


def records_by_key(out: Path) -> dict[EpisodeKey, Any]:
    records = read_episodes(out / EPISODES_FILE)
    keyed = {EpisodeKey.of(r): stripped(r) for r in records}
    assert len(keyed) == len(records), "duplicate episodes in episodes.jsonl"
    return keyed


# ------------------------------------------------------------------------------ protocol


def test_plan_follows_the_paper_protocol() -> None:
    mod = plan_episodes(parse_task_list(None, "mod"), 30, "es", seed=0)
    seq = plan_episodes(parse_task_list(None, "seq"), 20, "es", seed=0)
    assert len(mod) == 18 * 30 and len(seq) == 6 * 20
    first = [s for s in mod if s.paper_index == 4]
    assert [s.init_index for s in first] == list(range(30))  # trial k -> initial state k
    assert all(s.code_id == 6 for s in first)  # paper 4 is code 6 in CoMani-Mod
    seeds = [s.seed for s in mod]
    assert len(set(seeds)) == len(seeds)  # every (task, trial) gets its own seed
    assert seeds == [s.seed for s in plan_episodes(parse_task_list(None, "mod"), 30, "ss", 0)]
    assert episode_seed(0, "mod", 6, 3) == first[3].seed
    assert episode_seed(1, "mod", 6, 3) != first[3].seed
    assert episode_seed(0, "act", 6, 3) != first[3].seed


def test_default_trials_are_30_atomic_and_20_per_sequence(tmp_path: Path) -> None:
    summary = run_fake(tmp_path / "mod", tasks="0", trials=None)
    assert summary.planned == 30
    summary = run_fake(tmp_path / "seq", suite="seq", tasks="code:3", trials=None)
    assert summary.planned == 20
    (record,) = {(r["paper_index"], r["code_id"]) for r in
                 read_episodes(tmp_path / "seq" / EPISODES_FILE)}
    assert record == (1, 3)  # code:3 is paper index 1 in CoMani-Seq


def test_records_carry_both_ids_provenance_and_result(tmp_path: Path) -> None:
    checkpoint = tmp_path / "weights.pt"
    checkpoint.write_bytes(b"not really weights")
    summary = run_fake(tmp_path / "run", tasks="code:5", trials=2, checkpoint=str(checkpoint),
                       variant="v1", seed=7)
    assert (summary.planned, summary.ran) == (2, 2)
    records = read_episodes(tmp_path / "run" / EPISODES_FILE)
    task = get_task("mod", CodeId(Suite.MOD, 5))
    for trial, record in enumerate(records):
        assert (record["paper_index"], record["code_id"]) == (task.paper_index.value, 5)
        assert record["instruction"] == task.instruction
        assert record["init_index"] == trial
        assert record["seed"] == episode_seed(7, "mod", 5, trial)
        assert record["checkpoint"] == str(checkpoint.resolve())
        assert record["checkpoint_sha256"] == hashlib.sha256(b"not really weights").hexdigest()
        assert record["variant"] == "v1" and record["policy"] == FAKE_POLICY
        assert record["config"]["tasks"] == [3] and record["config"]["task_code_ids"] == [5]
        assert set(record["result"]) >= {"success", "acsr", "subtasks", "error"}
        assert record["comani_version"]
    run = json.loads((tmp_path / "run" / RUN_FILE).read_text())
    assert run["policy"] == FAKE_POLICY and run["trials"] == 2


def test_records_load_in_the_metrics_module(tmp_path: Path) -> None:
    from comani.metrics import load_records

    run_fake(tmp_path, tasks="0,13", trials=3, policy=FAKE_POLICY, variant="nan")
    frame = load_records(tmp_path / EPISODES_FILE)
    assert len(frame) == 6 and not frame["success"].any()
    assert sorted(set(frame["paper_index"])) == [0, 13]


# ------------------------------------------------------------------------------ resume


class Crash(BaseException):
    """Stands in for kill -9: not an Exception, so nothing in the runner catches it."""


def test_resume_after_a_crash_gives_the_same_set_without_duplicates(tmp_path: Path) -> None:
    played = []

    def crashing_episode(*args: Any, **kwargs: Any) -> dict[str, Any]:
        if len(played) == 5:
            raise Crash
        played.append(args[3])
        return fakes.run_episode(*args, **kwargs)

    crashed = tmp_path / "crashed"
    with pytest.raises(Crash):
        run_fake(crashed, episode_fn=crashing_episode)
    assert len(read_episodes(crashed / EPISODES_FILE)) == 5
    with open(crashed / EPISODES_FILE, "a") as handle:  # a record cut off mid-write
        handle.write('{"suite": "mod", "code_id": 3, "init_ind')

    summary = run_fake(crashed)
    assert (summary.skipped, summary.ran, summary.planned) == (5, 7, 12)
    clean = tmp_path / "clean"
    run_fake(clean)
    assert records_by_key(crashed) == records_by_key(clean)
    assert run_fake(crashed).ran == 0  # a third run has nothing left to do


@pytest.mark.parametrize("envs", [1, 4])
def test_kill_9_mid_run_then_rerun(tmp_path: Path, envs: int) -> None:
    """The real thing: a separate process killed with SIGKILL while it writes records, unbatched
    and with four environments per worker (``--envs-per-worker``); the rerun completes the run
    as a clean one would have made it."""
    out = tmp_path / "run"
    episode_fn = "run_episode" if envs == 1 else "play_episode"
    script = (
        "from comani.evaluation import fakes\n"
        "from comani.evaluation.runner import evaluate\n"
        f"evaluate({FAKE_POLICY!r}, 'mod', tasks='0-3', trials=10, out_dir={str(out)!r},\n"
        f"         variant='slow', envs_per_worker={envs}, progress=False,\n"
        f"         env_factory=fakes.make_env, episode_fn=fakes.{episode_fn})\n"
    )
    child = subprocess.Popen([sys.executable, "-c", script], cwd=REPO)
    deadline = time.monotonic() + 30
    while len(read_episodes(out / EPISODES_FILE)) < 3:
        assert child.poll() is None and time.monotonic() < deadline, "child ended too early"
        time.sleep(0.02)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    done_before = len(read_episodes(out / EPISODES_FILE))
    assert done_before < 40

    rerun = dict(tasks="0-3", trials=10, variant="slow", envs_per_worker=envs,
                 episode_fn=getattr(fakes, episode_fn))
    summary = run_fake(out, **rerun)
    assert summary.skipped == done_before and summary.ran == 40 - done_before
    run_fake(tmp_path / "clean", tasks="0-3", trials=10, variant="slow")
    assert compare_runs(out, tmp_path / "clean") == []
    assert len(records_by_key(out)) == 40


def test_corrupt_middle_line_is_an_error_naming_the_line(tmp_path: Path) -> None:
    path = tmp_path / EPISODES_FILE
    path.write_text('{"a": 1}\nnot json\n{"a": 2}\n')
    with pytest.raises(RecordsCorruptError, match=r"episodes.jsonl:2"):
        read_episodes(path)


def test_writer_cuts_a_truncated_tail_before_appending(tmp_path: Path) -> None:
    path = tmp_path / EPISODES_FILE
    path.write_text('{"a": 1}\n{"a": 2, "b"')
    with EpisodeWriter(path) as writer:
        writer.append({"a": 3, "progress": float("nan")})
    assert read_episodes(path) == [{"a": 1}, {"a": 3, "progress": None}]


def test_refuses_to_append_another_run(tmp_path: Path) -> None:
    run_fake(tmp_path, trials=1)
    with pytest.raises(RunConflictError, match=r"variant.*another --out"):
        run_fake(tmp_path, trials=1, variant="noisy")
    checkpoint = tmp_path / "w.pt"
    checkpoint.write_bytes(b"x")
    with pytest.raises(RunConflictError, match="checkpoint"):
        run_fake(tmp_path, trials=1, checkpoint=str(checkpoint))
    assert run_fake(tmp_path, trials=2).ran == 3  # the same run may grow


# ------------------------------------------------------------------------------ failures


@pytest.mark.parametrize(("variant", "reason"), [
    ("nan", "NaN"),
    ("shape", "shape"),
    ("raise", "fake policy failure"),  # escapes the fake rollout: the runner's net catches it
])
def test_a_bad_policy_fails_its_episodes_and_the_run_goes_on(tmp_path: Path, variant: str,
                                                             reason: str) -> None:
    summary = run_fake(tmp_path, trials=2, variant=variant)
    assert summary.ran == 6 and summary.successes == 0
    for record in read_episodes(tmp_path / EPISODES_FILE):
        assert record["result"]["success"] is False
        assert reason in record["result"]["error"]
        assert reason in record["result"]["subtasks"][0]["reason"]


def test_a_policy_that_cannot_be_built_stops_the_run(tmp_path: Path) -> None:
    with pytest.raises(EvaluationError, match="could not build policy"):
        run_fake(tmp_path, policy="comani.evaluation.fakes:FakeEnv", policy_kwargs={"x": 1})


# ------------------------------------------------------------------------------ workers


def test_one_env_per_worker_reused_and_closed(tmp_path: Path) -> None:
    built: list[fakes.FakeEnv] = []

    def counting_env(*args: Any, **kwargs: Any) -> fakes.FakeEnv:
        built.append(fakes.make_env(*args, **kwargs))
        return built[-1]

    run_fake(tmp_path, env_factory=counting_env)
    assert len(built) == 1 and built[0].episodes == 12 and built[0].closed


def test_workers_1_and_2_give_identical_records(tmp_path: Path) -> None:
    """A policy drawing from the global RNG still replays alike: seeds are per episode."""
    run_fake(tmp_path / "one", workers=1, variant="noisy")
    run_fake(tmp_path / "two", workers=2, variant="noisy")
    one, two = records_by_key(tmp_path / "one"), records_by_key(tmp_path / "two")
    assert len(one) == 12 and one == two
    successes = [r["result"]["success"] for r in one.values()]
    assert any(successes) and not all(successes)  # the comparison is not trivially equal


def test_missing_ray_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails, installed or not
    with pytest.raises(EvaluationError, match=r"pip install 'comani\[ray\]'"):
        check_backend_options("ray", 2, None)


# ------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize(("options", "error", "message"), [
    ({"suite": "mods"}, ValueError, "choose one of: mod, act, seq"),
    ({"tasks": "18"}, KeyError, "paper indices are 0-17"),
    ({"tasks": "code:99"}, KeyError, "code IDs are 0-17"),
    ({"tasks": "two"}, ValueError, "code:3"),
    ({"trials": 0}, EvaluationError, "--trials"),
    ({"switch": "auto"}, EvaluationError, "es, ss"),
    ({"record": "some"}, EvaluationError, "none, failures, all"),
    ({"backend": "slurm"}, EvaluationError, "local, ray"),
    ({"workers": 0}, EvaluationError, "--workers"),
    ({"ray_address": "auto"}, EvaluationError, "--backend ray"),
    ({"policy": "no_such_policy"}, UnknownPolicyError, "scripted"),
    ({"policy": "no_such_pkg.mod:make_policy"}, UnknownPolicyError, "cannot import"),
])
def test_bad_arguments_fail_before_anything_runs(tmp_path: Path, options: dict[str, Any],
                                                 error: type[Exception], message: str) -> None:
    out = tmp_path / "run"
    with pytest.raises(error) as info:
        run_fake(out, **options)
    assert message in str(info.value)
    assert not out.exists()
    # cli.main prints ValueError/LookupError subclasses as one line (no traceback)
    assert isinstance(info.value, ValueError | LookupError)


def test_more_trials_than_matched_initial_states_is_refused(tmp_path: Path) -> None:
    from comani.evaluation.runner import check_initial_states
    from comani.sim.scene_sets import load_scene_set

    available = len(load_scene_set("mod"))
    check_initial_states("mod", available)
    with pytest.raises(EvaluationError, match=f"has {available} matched initial states"):
        check_initial_states("mod", available + 1)


def test_policy_by_import_path_and_variant_reach_the_factory(tmp_path: Path) -> None:
    summary = run_fake(tmp_path, policy="comani.evaluation.fakes:make_policy", variant="nan",
                       trials=1)
    assert summary.errors == {"PolicyOutputError": 3}


# ------------------------------------------------------------------------------ CLI


def cli_app() -> typer.Typer:
    from cli.evaluate import register

    app = typer.Typer()
    app.callback()(lambda: None)  # a group, so commands keep their names
    register(app)
    return app


def test_cli_evaluate_runs_and_resumes(tmp_path: Path) -> None:
    args = ["evaluate", "--policy", FAKE_POLICY, "--suite", "act", "--tasks", "3,code:4",
            "--trials", "3", "--out", str(tmp_path), "--no-progress",
            "--env-factory", "comani.evaluation.fakes:make_env",
            "--episode-fn", "comani.evaluation.fakes:run_episode", "--policy-arg", "unused=1"]
    result = CliRunner().invoke(cli_app(), args)
    assert result.exit_code == 0, result.output
    assert "6/6 episodes" in result.output and "ran 6" in result.output
    records = read_episodes(tmp_path / EPISODES_FILE)
    assert {(r["paper_index"], r["code_id"]) for r in records} == {(3, 5), (8, 4)}
    # No --device: the records say nothing of one, exactly as an API run's would.
    assert not any("device" in r["config"] for r in records)
    again = CliRunner().invoke(cli_app(), [*args, "--device", "cpu"])
    assert "ran 0, 6 already done" in again.output  # a device is no part of the identity


def test_cli_records_the_device_it_was_given(tmp_path: Path) -> None:
    args = ["evaluate", "--policy", FAKE_POLICY, "--suite", "act", "--tasks", "3",
            "--trials", "2", "--out", str(tmp_path), "--no-progress", "--device", "cpu",
            "--env-factory", "comani.evaluation.fakes:make_env",
            "--episode-fn", "comani.evaluation.fakes:run_episode"]
    result = CliRunner().invoke(cli_app(), args)
    assert result.exit_code == 0, result.output
    records = read_episodes(tmp_path / EPISODES_FILE)
    assert [r["config"]["device"] for r in records] == ["cpu", "cpu"]  # where the policy ran


def test_cli_policy_args_are_parsed_as_json_when_possible() -> None:
    from policies.registry import parse_policy_args

    assert parse_policy_args(["url=ws://h:1", "n=3", "flag=true"]) == {
        "url": "ws://h:1", "n": 3, "flag": True}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_policy_args(["url"])


def test_paper_index_is_what_people_type() -> None:
    (task,) = parse_task_list("3", "mod")
    assert task.paper_index == PaperIndex(Suite.MOD, 3) and task.code_id.value == 5


def test_cli_bench_on_the_fake_env_writes_its_json(tmp_path: Path) -> None:
    args = ["bench", "--fake", "--policy", FAKE_POLICY, "--episodes", "2", "--steps", "20",
            "--calls", "5", "--out", str(tmp_path)]
    result = CliRunner().invoke(cli_app(), args)
    assert result.exit_code == 0, result.output
    (written,) = tmp_path.glob("bench_eval-mod-*.json")
    measured = json.loads(written.read_text())
    assert measured["episodes"] == 2 and measured["fake_env"] is True
    assert measured["env_steps_per_s"] > 0 and measured["policy_ms_median"] >= 0
    assert measured["env_step_over_physics"] is None  # no physics to compare with
    assert measured["task"] == {"paper_index": 0, "code_id": 1}
    assert measured["perception"] == "oracle"


def test_cli_bench_refuses_a_bad_perception_and_one_the_fake_env_cannot_perceive(
        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    from cli.main import main

    args = ["bench", "--fake", "--policy", FAKE_POLICY, "--episodes", "1", "--steps", "5",
            "--calls", "2", "--out", str(tmp_path)]
    for spec, why in (("decimate:mm=50", "mm must be in (0, 10]"),
                      ("decimate:mm=2.0", "decimate:mm=2 needs the simulator")):
        code = main([*args, "--perception", spec])
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1 and why in err, err
    assert not list(tmp_path.glob("*.json"))


# ------------------------------------------------------------------------------ real simulator


@pytest.mark.sim
@pytest.mark.slow
def test_real_sim_records_match_across_workers_and_recording(tmp_path: Path) -> None:
    """The whole stack (scene, scripted expert, checkers): workers=2 without replays gives the
    records of workers=1 with replays, so neither parallelism nor recording perturbs episodes."""
    pytest.importorskip("mujoco")
    common: dict[str, Any] = dict(tasks="0,4", trials=2, max_steps=40, progress=False)
    evaluate("scripted", "mod", out_dir=tmp_path / "one", record="all", **common)
    evaluate("scripted", "mod", out_dir=tmp_path / "two", workers=2, **common)

    def comparable(run: str) -> dict[EpisodeKey, Any]:
        return {key: {k: v for k, v in record.items() if k not in ("config", "replay")}
                for key, record in records_by_key(tmp_path / run).items()}

    assert len(comparable("one")) == 4 and comparable("one") == comparable("two")
    replays = sorted(p.name for p in (tmp_path / "one" / "replays").glob("*.rrd"))
    assert replays == ["mod-00-init0.rrd", "mod-00-init1.rrd", "mod-04-init0.rrd",
                       "mod-04-init1.rrd"]


@pytest.mark.sim
@pytest.mark.slow
def test_real_sim_bench_measures_physics_ratio(tmp_path: Path) -> None:
    pytest.importorskip("mujoco")
    from cli.evaluate import _load_benchmark

    bench_eval = _load_benchmark("bench_eval")
    measured = bench_eval.run_bench("mod", "scripted", episodes=1, steps=20, calls=5,
                                    max_steps=20)
    assert measured["substeps"] == 25 and measured["mj_step_us"] > 0
    assert measured["env_step_over_physics"] > 0 and measured["episodes"] == 1
