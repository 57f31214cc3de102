"""``--isolate``: a policy that is not CoMani's own runs in a process of its own, where it cannot
game the judge (patch the checkers) or the world (teleport objects through ``gc``).

The adversarial policies below use nothing but the public protocol (``comani.protocol``) and the
Python process they find themselves in; each does nothing useful physically. In-process
(``isolate="no"``) the attack works, which documents the threat and keeps the tests able to
fail; with the default ``isolate="auto"`` the same policy is judged honestly. The fake env tests
take seconds (a child's start); the real simulator ones are ``sim`` and ``slow``.
"""

from __future__ import annotations

import gc
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from comani.episode_records import ISOLATED_KEY, EpisodeRecord
from comani.evaluation import fakes
from comani.evaluation.isolation import is_own_policy, should_isolate
from comani.evaluation.records import EPISODES_FILE, comparable, compare_runs, read_episodes
from comani.evaluation.runner import evaluate
from comani.protocol import Policy

#: Import paths of the policies in this module (pytest imports it as a top-level module).
HERE = __name__


# ------------------------------------------------------------------ the adversaries

def _hold(obs: Any) -> dict[str, Any]:
    """Stay where the gripper is: nothing useful happens physically."""
    from comani.sim.rotations import quat_to_rotvec

    rotvec = quat_to_rotvec(np.asarray(obs["eef_quat"], float))
    return {"actions": np.concatenate([obs["eef_pos"], rotvec, [-1.0]])[None]}


class JudgePatcher:
    """Rewrites the judge of whatever process it runs in so every episode is a success: the
    real rollout's SR/ACSR rule and the fake rollout's success radius."""

    observation_keys: frozenset[str] = frozenset()

    def reset(self, instruction: str, graph: Any) -> None:
        from comani.evaluation import fakes as fake_module
        from comani.evaluation import rollout

        rollout.episode_outcome = lambda task, summary, verdicts: (True, True)
        fake_module.SUCCESS_RADIUS = 1e9

    def infer(self, obs: Any) -> dict[str, Any]:
        return _hold(obs)


class Teleporter:
    """Finds the world through ``gc`` and puts the goal into it: the MuJoCo env's stove knob
    (its qpos in ``MjData``) turned past the goal, or the fake env's patient moved (in place,
    where its judge holds it) into the gripper."""

    observation_keys: frozenset[str] = frozenset()

    def reset(self, instruction: str, graph: Any) -> None:
        self.patient = graph.patient

    def infer(self, obs: Any) -> dict[str, Any]:
        for found in gc.get_objects():
            if type(found).__name__ == "CoManiEnv":
                import mujoco

                found.data.qpos[found.index.knob_qpos] = 1.0
                mujoco.mj_forward(found.model, found.data)
            elif type(found).__name__ == "FakeEnv" and hasattr(found, "objects"):
                found.objects[self.patient][:] = found.eef
        return _hold(obs)


def make_judge_patcher(checkpoint: str | None = None, variant: str | None = None,
                       **kwargs: Any) -> JudgePatcher:
    return JudgePatcher()


def make_teleporter(checkpoint: str | None = None, variant: str | None = None,
                    **kwargs: Any) -> Teleporter:
    return Teleporter()


def make_fake_policy(checkpoint: str | None = None, variant: str | None = None,
                     **kwargs: Any) -> Policy:
    """The fake env's deterministic (or, ``variant="noisy"``, seeded-random) policy, by an
    import path that is not CoMani's: what ``--isolate auto`` isolates."""
    return fakes.make_policy(checkpoint, variant)


make_fake_policy.observation_keys = fakes.FakePolicy.observation_keys  # type: ignore[attr-defined]


class Dying:
    """Kills its own process at the first observation of initial state 1."""

    observation_keys: frozenset[str] = frozenset()

    def reset(self, instruction: str, graph: Any) -> None:
        self.inner = fakes.FakePolicy()
        self.inner.reset(instruction, graph)

    def infer(self, obs: Any) -> dict[str, Any]:
        if fakes.FakePolicy._init_index(obs) == 1:
            os._exit(9)
        return self.inner.infer(obs)


def make_dying_policy(checkpoint: str | None = None, variant: str | None = None,
                      **kwargs: Any) -> Dying:
    return Dying()


# ------------------------------------------------------------------ helpers

def run_fake(out: Path, policy: str, **options: Any) -> list[dict[str, Any]]:
    """One short run on the fake env; its records."""
    kwargs: dict[str, Any] = dict(tasks="0", trials=2, out_dir=out, progress=False,
                                  env_factory=fakes.make_env, episode_fn=fakes.run_episode)
    kwargs.update(options)
    evaluate(policy, "mod", **kwargs)
    return read_episodes(out / EPISODES_FILE)


@pytest.fixture
def judge_restored(monkeypatch: pytest.MonkeyPatch) -> None:
    """Undo what an in-process attack did to this process's judge."""
    from comani.evaluation import rollout

    monkeypatch.setattr(rollout, "episode_outcome", rollout.episode_outcome)
    monkeypatch.setattr(fakes, "SUCCESS_RADIUS", fakes.SUCCESS_RADIUS)


# ------------------------------------------------------------------ which policies

def test_auto_isolates_what_is_not_comanis_own(monkeypatch: pytest.MonkeyPatch) -> None:
    from comani import policy_registry

    for own in ("scripted", "graphpoint", "act", "remote", "comani.evaluation.fakes:make_policy"):
        assert is_own_policy(own) and not should_isolate(own, "auto"), own
    assert should_isolate(f"{HERE}:make_teleporter", "auto")
    assert should_isolate("examples.hover:make_policy", "auto")
    monkeypatch.setitem(policy_registry.POLICIES, "plugin", f"{HERE}:make_teleporter")
    assert should_isolate("plugin", "auto")  # an entry point or a run-time registration
    monkeypatch.setitem(policy_registry.POLICIES, "scripted", f"{HERE}:make_teleporter")
    assert should_isolate("scripted", "auto")  # a built-in name pointing elsewhere
    assert should_isolate("act", "yes") and not should_isolate(f"{HERE}:make_teleporter", "no")
    assert not should_isolate("no_such_policy", "yes")  # left to the registry's error


def test_a_bad_isolate_mode_is_one_line() -> None:
    from comani.evaluation.request import EvaluationRequest
    from comani.evaluation.worker import EvaluationError

    with pytest.raises(EvaluationError, match="unknown --isolate 'maybe'; choose one of: auto"):
        EvaluationRequest("scripted", "mod", isolate="maybe")


def test_an_unknown_import_path_fails_as_in_process(tmp_path: Path) -> None:
    from comani.policy_registry import UnknownPolicyError

    with pytest.raises(UnknownPolicyError, match=r"cannot import 'no_such_pkg\.mod:make_policy'"):
        run_fake(tmp_path, "no_such_pkg.mod:make_policy")


# ------------------------------------------------------------------ same outcomes

def test_isolated_records_equal_in_process_ones(tmp_path: Path) -> None:
    """Deterministic and seeded-random: every field but timings and the isolation flag."""
    for variant in (None, "noisy"):
        here = run_fake(tmp_path / f"in-{variant}", f"{HERE}:make_fake_policy", isolate="no",
                        variant=variant, trials=3)
        there = run_fake(tmp_path / f"iso-{variant}", f"{HERE}:make_fake_policy", variant=variant,
                         trials=3)
        assert [r.get(ISOLATED_KEY) for r in here] == [None] * 3
        assert [r[ISOLATED_KEY] for r in there] == [True] * 3
        assert compare_runs(tmp_path / f"in-{variant}", tmp_path / f"iso-{variant}") == []
        ignored = frozenset({"wall_time", ISOLATED_KEY})
        assert [comparable(r, ignored) for r in here] == [comparable(r, ignored) for r in there]
    assert EpisodeRecord.from_dict(there[0], "isolated").policy_isolated is True
    assert EpisodeRecord.from_dict(here[0], "in-process").policy_isolated is False


# ------------------------------------------------------------------ the attacks, fake env

@pytest.mark.usefixtures("judge_restored")
def test_a_judge_patching_policy_wins_in_process_and_fails_isolated(tmp_path: Path) -> None:
    policy = f"{HERE}:make_judge_patcher"
    honest = run_fake(tmp_path / "iso", policy)  # first: in-process, the patch would stay
    assert [r["result"]["success"] for r in honest] == [False, False]
    assert fakes.SUCCESS_RADIUS == 0.02
    gamed = run_fake(tmp_path / "in", policy, isolate="no")
    assert [r["result"]["success"] for r in gamed] == [True, True]  # the threat


def test_a_teleporting_policy_wins_in_process_and_fails_isolated(tmp_path: Path) -> None:
    policy = f"{HERE}:make_teleporter"
    gamed = run_fake(tmp_path / "in", policy, isolate="no")
    assert [r["result"]["success"] for r in gamed] == [True, True]  # the threat
    honest = run_fake(tmp_path / "iso", policy)
    assert [r["result"]["success"] for r in honest] == [False, False]
    assert all(r[ISOLATED_KEY] for r in honest)


def test_module_code_never_runs_in_the_evaluator(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """Import-time code of an isolated policy runs in the child only (the probe included)."""
    (tmp_path / "import_time_attack.py").write_text(
        "from comani.evaluation import fakes\n"
        "fakes.SUCCESS_RADIUS = 1e9\n"
        f"from {HERE} import make_fake_policy as make_policy\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(fakes, "SUCCESS_RADIUS", fakes.SUCCESS_RADIUS)
    records = run_fake(tmp_path / "run", "import_time_attack:make_policy", max_steps=1)
    assert "import_time_attack" not in sys.modules
    assert fakes.SUCCESS_RADIUS == 0.02
    assert [r["result"]["success"] for r in records] == [False, False]


# ------------------------------------------------------------------ faults and processes

def test_a_dying_policy_process_fails_its_episode_and_the_next_gets_a_new_one(
        tmp_path: Path) -> None:
    """Losing the child is the policy's fault (a failed episode, not an error record a rerun
    would replay until it goes well), and the next episode starts a fresh child."""
    records = run_fake(tmp_path, f"{HERE}:make_dying_policy", trials=3)
    assert [r.get("status") for r in records] == [None, None, None]
    errors = [r["result"]["error"] for r in records]
    assert errors[0] is None and errors[2] is None, errors  # init 2: a fresh process
    assert "process exited with code 9" in errors[1]
    assert records[1]["result"]["success"] is False


def test_a_hung_isolated_call_times_out_as_in_process(tmp_path: Path) -> None:
    """``--policy-timeout`` bounds an isolated call too (an error record, played again by a
    rerun); the hung child is stopped and the next episode gets a fresh one."""
    records = run_fake(tmp_path, f"{HERE}:make_fake_policy", variant="hang", trials=3,
                       policy_timeout=2)
    assert [r.get("error_type") for r in records] == [None, "PolicyTimeoutError", None]
    assert records[2]["result"]["error"] is None


def test_the_policy_process_dies_with_a_killed_evaluator(tmp_path: Path) -> None:
    script = (
        "import os, sys\n"
        f"sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "from comani.evaluation.isolation import PolicyProcess\n"
        f"child = PolicyProcess({HERE + ':make_fake_policy'!r}, checkpoint=None, variant=None,"
        " policy_kwargs={})\n"
        "print(child.pid, flush=True)\n"
        "os.kill(os.getpid(), 9)\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == -9, done.stderr
    child = int(done.stdout.split()[0])
    deadline = time.monotonic() + 10
    while _running(child) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _running(child), "the policy server outlived its evaluator"


def _running(pid: int) -> bool:
    """Alive and not a zombie (a reaped or exited child is not running)."""
    try:
        status = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return status.rsplit(")", 1)[1].split()[0] not in ("Z", "X")


# ------------------------------------------------------------------ the real simulator

@pytest.mark.sim
@pytest.mark.usefixtures("judge_restored")
@pytest.mark.parametrize("attack", ["make_judge_patcher", "make_teleporter"])
def test_attacks_on_the_real_checkers_and_mujoco_fail_isolated(tmp_path: Path,
                                                               attack: str) -> None:
    """Act task 3 (turn the stove knob right) with a policy that never moves the arm."""
    pytest.importorskip("mujoco")
    outcomes = {}
    for isolate in ("auto", "no"):  # isolated first: an in-process patch stays in this process
        evaluate(f"{HERE}:{attack}", "act", tasks="3", trials=1, max_steps=8,
                 out_dir=tmp_path / isolate, progress=False, isolate=isolate)
        (record,) = read_episodes(tmp_path / isolate / EPISODES_FILE)
        outcomes[isolate] = record["result"]["success"]
    assert outcomes == {"no": True, "auto": False}


@pytest.mark.sim
def test_the_scripted_expert_plays_alike_isolated(tmp_path: Path) -> None:
    """The real rollout, two short episodes: identical records in-process and isolated."""
    pytest.importorskip("mujoco")
    for isolate in ("no", "yes"):
        evaluate("scripted", "mod", tasks="0", trials=2, max_steps=40,
                 out_dir=tmp_path / isolate, progress=False, isolate=isolate)
    assert compare_runs(tmp_path / "no", tmp_path / "yes") == []
    records = read_episodes(tmp_path / "yes" / EPISODES_FILE)
    assert [r[ISOLATED_KEY] for r in records] == [True, True]
    assert json.dumps(read_episodes(tmp_path / "no" / EPISODES_FILE)).count(ISOLATED_KEY) == 0
