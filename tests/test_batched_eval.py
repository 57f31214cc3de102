"""``comani evaluate --envs-per-worker N``: N environments per worker, one policy call per batch,
and records equal to the unbatched run's (on the fake env; the real simulator at the end)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from test_runner import FAKE_POLICY, records_by_key

from comani.evaluation import fakes
from comani.evaluation.records import EPISODES_FILE, EpisodeKey, compare_runs, read_episodes
from comani.evaluation.runner import evaluate
from comani.evaluation.stepwise import PolicyCall, drive
from comani.evaluation.worker import EvaluationError

BATCH_POLICY = "comani.evaluation.fakes:make_batch_policy"


def run_fake(out: Path, envs: int = 1, **options: Any):
    """evaluate() on the fake env with ``envs`` per worker (the unbatched defaults for 1)."""
    kwargs: dict[str, Any] = dict(
        tasks="0-2", trials=4, max_steps=12, out_dir=out, progress=False,
        env_factory=fakes.make_env, envs_per_worker=envs,
        episode_fn=fakes.run_episode if envs == 1 else fakes.play_episode)
    kwargs.update(options)
    return evaluate(kwargs.pop("policy", FAKE_POLICY), kwargs.pop("suite", "mod"), **kwargs)


def plan_order(out: Path) -> list[EpisodeKey]:
    return [EpisodeKey.of(r) for r in read_episodes(out / EPISODES_FILE)]


# ------------------------------------------------------------------ records identical


def test_without_infer_batch_each_env_calls_infer_and_records_equal_unbatched(
        tmp_path: Path) -> None:
    """The ``uneven`` policy draws from NumPy's global RNG and ends episodes after different
    numbers of steps: interleaving them in one process must change nothing."""
    run_fake(tmp_path / "one", variant="uneven")
    summary = run_fake(tmp_path / "three", envs=3, variant="uneven")
    one, three = records_by_key(tmp_path / "one"), records_by_key(tmp_path / "three")
    assert summary.ran == 12 and len(one) == 12 and one == three
    assert {(k, r["seed"], r["init_index"]) for k, r in one.items()} == {
        (k, r["seed"], r["init_index"]) for k, r in three.items()}
    steps = {r["result"]["steps"] for r in one.values()}
    assert len(steps) > 1  # episodes of different lengths ...
    assert plan_order(tmp_path / "three") != plan_order(tmp_path / "one")  # ... interleaved


def test_infer_batch_answers_all_envs_at_once_and_records_equal_unbatched(
        tmp_path: Path) -> None:
    fakes.BATCH_SIZES.clear()
    run_fake(tmp_path / "one", policy=BATCH_POLICY, tasks="0-4")
    assert set(fakes.BATCH_SIZES) == {1}  # unbatched: infer, a batch of one
    fakes.BATCH_SIZES.clear()
    summary = run_fake(tmp_path / "four", envs=4, policy=BATCH_POLICY, tasks="0-4")
    assert summary.ran == 20 and records_by_key(tmp_path / "one") == records_by_key(
        tmp_path / "four")
    sizes = fakes.BATCH_SIZES
    assert max(sizes) == 4 and sum(sizes) < 4 * len(sizes)  # full batches, then the tail
    # one call per batch: far fewer calls than env steps
    steps = sum(r["result"]["steps"] for r in read_episodes(tmp_path / "four" / EPISODES_FILE))
    assert len(sizes) < steps / 2


def test_several_batched_worker_processes_give_the_same_records(tmp_path: Path) -> None:
    run_fake(tmp_path / "one", policy=BATCH_POLICY)
    summary = run_fake(tmp_path / "pool", envs=2, workers=2, policy=BATCH_POLICY)
    assert summary.ran == 12
    assert compare_runs(tmp_path / "one", tmp_path / "pool") == []


def test_a_stepwise_episode_function_also_runs_unbatched(tmp_path: Path) -> None:
    run_fake(tmp_path / "plain", variant="noisy")
    run_fake(tmp_path / "stepwise", variant="noisy", episode_fn=fakes.play_episode)
    assert records_by_key(tmp_path / "plain") == records_by_key(tmp_path / "stepwise")


def test_drive_throws_the_policys_exception_where_the_episode_asked() -> None:
    class Raising:
        def infer(self, obs: Any) -> None:
            raise RuntimeError("boom")

    def episode():
        try:
            yield PolicyCall("infer", ({},))
        except RuntimeError as exc:
            return f"caught {exc}"
        return "not raised"

    assert drive(episode(), Raising()) == "caught boom"


# ------------------------------------------------------------------ faults


@pytest.mark.parametrize("variant", ["raise", "nan"])
def test_policy_faults_fail_their_episodes_as_unbatched(tmp_path: Path, variant: str) -> None:
    run_fake(tmp_path / "one", variant=variant, trials=2)
    summary = run_fake(tmp_path / "three", envs=3, variant=variant, trials=2)
    assert summary.finished == 6 and summary.successes == 0
    assert records_by_key(tmp_path / "one") == records_by_key(tmp_path / "three")


def test_a_hung_batch_ends_its_episodes_as_errors_and_a_fresh_policy_plays_on(
        tmp_path: Path) -> None:
    summary = run_fake(tmp_path, envs=2, policy=BATCH_POLICY, variant="hang", tasks="0",
                       policy_timeout=0.5)
    # init 0 and 1 share the hung batch; a fresh policy plays init 2 and 3
    assert summary.finished == 2 and summary.not_evaluated == {"PolicyTimeoutError": 2}
    errors = {r["init_index"]: r["error"] for r in read_episodes(tmp_path / EPISODES_FILE)
              if r.get("status") == "error"}
    assert set(errors) == {0, 1}
    assert all("policy.infer_batch took longer than 0.5 s" in e for e in errors.values())


# ------------------------------------------------------------------ resume and kill -9


class Crash(BaseException):
    """Stands in for kill -9: not an Exception, so nothing in the runner catches it."""


def test_records_are_written_as_episodes_end_and_a_crashed_run_resumes(tmp_path: Path) -> None:
    started: list[int] = []

    def crashing_play(*args: Any, **kwargs: Any):
        if len(started) == 7:
            raise Crash
        started.append(args[3])
        return (yield from fakes.play_episode(*args, **kwargs))

    crashed = tmp_path / "crashed"
    with pytest.raises(Crash):
        run_fake(crashed, envs=3, variant="uneven", episode_fn=crashing_play)
    written = read_episodes(crashed / EPISODES_FILE)
    assert 4 <= len(written) < 7  # every episode that ended was on disk before the crash
    with open(crashed / EPISODES_FILE, "a") as handle:  # a record cut off mid-write
        handle.write('{"suite": "mod", "code_id": 3, "init_ind')

    summary = run_fake(crashed, envs=3, variant="uneven")
    assert (summary.skipped, summary.ran) == (len(written), 12 - len(written))
    run_fake(tmp_path / "clean", variant="uneven")
    assert records_by_key(crashed) == records_by_key(tmp_path / "clean")
    assert run_fake(crashed, envs=3, variant="uneven").ran == 0


# ------------------------------------------------------------------ bad input


def make_half_batched(checkpoint: str | None = None, variant: str | None = None,
                      **kwargs: Any) -> Any:
    """A policy with infer_batch but no reset_env (a user's mistake)."""

    class HalfBatched(fakes.FakePolicy):
        def infer_batch(self, observations: Any, envs: Any) -> list[Any]:
            return [self.infer(obs) for obs in observations]

    return HalfBatched()


make_half_batched.observation_keys = fakes.FakePolicy.observation_keys  # type: ignore[attr-defined]


@pytest.mark.parametrize(("options", "message"), [
    ({"envs_per_worker": 0}, "--envs-per-worker must be at least 1"),
    ({"envs_per_worker": 2, "backend": "ray"}, "needs --backend local"),
    ({"envs_per_worker": 2, "isolate": "yes"}, "pass --isolate no"),
    ({"envs_per_worker": 2, "episode_fn": fakes.run_episode}, "written stepwise"),
    ({"envs_per_worker": 2, "policy": "test_batched_eval:make_half_batched", "isolate": "no"},
     "no reset_env"),
])
def test_bad_combinations_are_one_line_before_any_record(tmp_path: Path, options: dict[str, Any],
                                                         message: str) -> None:
    out = tmp_path / "run"
    options = {"episode_fn": fakes.play_episode, **options}
    with pytest.raises(EvaluationError, match=message) as info:
        evaluate(options.pop("policy", FAKE_POLICY), "mod", tasks="0", trials=1, out_dir=out,
                 progress=False, env_factory=fakes.make_env, **options)
    assert "\n" not in str(info.value)
    assert not (out / EPISODES_FILE).exists()


def test_cli_refuses_zero_envs_per_worker_in_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    from cli.main import main

    code = main(["evaluate", "--policy", "scripted", "--suite", "mod", "--envs-per-worker", "0"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert err.startswith("Error: --envs-per-worker must be at least 1"), err


def test_cli_runs_batched(tmp_path: Path) -> None:
    from cli.main import main

    code = main(["evaluate", "--policy", BATCH_POLICY, "--suite", "mod", "--tasks", "0",
                 "--trials", "3", "--out", str(tmp_path), "--no-progress",
                 "--envs-per-worker", "2", "--env-factory", "comani.evaluation.fakes:make_env",
                 "--episode-fn", "comani.evaluation.fakes:play_episode"])
    assert code == 0 and len(read_episodes(tmp_path / EPISODES_FILE)) == 3


# ------------------------------------------------------------------ real simulator


@pytest.mark.sim
@pytest.mark.slow
def test_real_sim_batched_records_equal_unbatched(tmp_path: Path) -> None:
    """The scripted expert (no infer_batch: one instance per env) on the simulator, two short
    episodes in two envs of one worker, against the unbatched run."""
    pytest.importorskip("mujoco")
    common: dict[str, Any] = dict(tasks="0", trials=2, max_steps=30, progress=False)
    evaluate("scripted", "mod", out_dir=tmp_path / "one", **common)
    evaluate("scripted", "mod", out_dir=tmp_path / "two", envs_per_worker=2, **common)
    one, two = records_by_key(tmp_path / "one"), records_by_key(tmp_path / "two")
    assert len(one) == 2 and one == two
    assert all(r["result"]["steps"] > 0 for r in one.values())
