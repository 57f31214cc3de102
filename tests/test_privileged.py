"""The simulator's truth (object poses, the knob's angle) is handed only to a policy that
declares it, and a run whose policy does is marked privileged in its identity, its records and
its tables: a learned policy cannot read where the objects are and be reported as perceiving
them. Records of the scripted expert (which reads it) and of every learned policy (which does
not) stay byte-identical to those written before runs recorded it. And what a policy is handed
is its own: writing into it in place cannot reach the states the checkers judge."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from comani.episode_records import RecordError
from comani.evaluation import fakes
from comani.evaluation.records import (
    EPISODES_FILE,
    RUN_FILE,
    RunConfig,
    RunConflictError,
    identity_of,
)
from comani.evaluation.runner import evaluate
from comani.evaluation.worker import EvaluationError, WorkerConfig, build_policy
from comani.metrics import load_run
from comani.protocol import PRIVILEGED_KEYS, PROPRIO_KEYS, declarations, policy_view
from comani.tables import build_table, privileged, to_latex
from comani.tasks import Suite

FAKE_POLICY = "comani.evaluation.fakes:make_policy"


def run_fake(out: Path, policy: str = FAKE_POLICY, **options: Any):
    return evaluate(policy, "mod", tasks="0-1", trials=1, out_dir=out, progress=False,
                    env_factory=fakes.make_env, episode_fn=fakes.run_episode, **options)


class _Peeker:
    """Declares no privileged key, and tries to read the object poses anyway."""

    observation_keys: frozenset[str] = frozenset()

    def __init__(self) -> None:
        self.seen: list[set[str]] = []
        self.refusals: list[str] = []

    def reset(self, instruction: str, graph: Any) -> None:
        pass

    def infer(self, obs: Any) -> dict[str, Any]:
        self.seen.append(set(obs))
        try:
            obs["object_poses"]
        except KeyError as exc:
            self.refusals.append(str(exc))
        return {"actions": np.concatenate([obs["eef_pos"], np.zeros(3), [-1.0]])[None]}


def test_the_view_keeps_only_declared_privileged_keys() -> None:
    obs = {key: np.zeros(1) for key in PROPRIO_KEYS | PRIVILEGED_KEYS | {"rgb"}}
    view = policy_view(obs, frozenset({"rgb", "object_poses"}))
    assert set(view) == PROPRIO_KEYS | {"rgb", "object_poses"}
    with pytest.raises(KeyError, match="list it in the policy's observation_keys"):
        view["knob_angle"]
    with pytest.raises(KeyError) as plain:  # an unknown key stays a plain KeyError
        view["no_such_key"]
    assert "privileged" not in str(plain.value)


class _Scribbler(_Peeker):
    """Writes into every array it is handed, in place (the TCP pose shares memory with the
    state the checkers judge)."""

    def infer(self, obs: Any) -> dict[str, Any]:
        out = super().infer(obs)
        for value in obs.values():
            if isinstance(value, np.ndarray) and value.dtype.kind == "f":
                value[...] = 1e3
        return out


def test_what_a_policy_writes_into_its_observation_stays_its_own() -> None:
    obs = {"eef_pos": np.zeros(3), "rgb": np.zeros((2, 2, 3))}
    view = policy_view(obs, frozenset({"rgb"}))
    view["eef_pos"][:] = 1.0
    view["rgb"][:] = 1.0
    assert not obs["eef_pos"].any() and not obs["rgb"].any()


@pytest.mark.sim
def test_a_policy_cannot_rewrite_the_judged_states_through_its_observation() -> None:
    """With a recorder (whose observations are the steps' own, sharing the judged TCP pose):
    the trajectory the checkers judged is the simulator's, whatever the policy writes."""
    from comani.evaluation.rollout import run_episode
    from comani.sim.testing import shared_env
    from comani.tasks import suite_tasks

    class Frames:  # keeps the states it is shown: the trajectory's own objects
        def __init__(self) -> None:
            self.worlds: list[Any] = []

        def log_step(self, step: int, obs: Any, world: Any, policy_out: Any) -> None:
            self.worlds.append(world)

        def close(self) -> None:
            pass

    env, frames = shared_env("mod"), Frames()
    result = run_episode(env, _Scribbler(), suite_tasks("mod")[0], 0, max_steps=20,
                         recorder=frames)
    assert result.error is None, result.error
    assert len(frames.worlds) == 21
    assert all(np.all(np.abs(world.eef.pos) < 2.0) for world in frames.worlds)


@pytest.mark.sim
def test_an_undeclared_policy_is_not_handed_the_simulators_truth() -> None:
    """Through the evaluator's own rollout on the simulator: every call lacks the privileged
    keys, and reading one names the fix."""
    from comani.evaluation.rollout import run_episode
    from comani.sim.testing import shared_env
    from comani.tasks import suite_tasks

    policy = _Peeker()
    run_episode(shared_env("mod"), policy, suite_tasks("mod")[0], 0, max_steps=30)
    assert policy.seen and all(not seen & PRIVILEGED_KEYS for seen in policy.seen)
    assert all(seen >= PROPRIO_KEYS for seen in policy.seen)
    assert len(policy.refusals) == len(policy.seen)
    assert "observation_keys" in policy.refusals[0]


def test_a_declared_policy_is_handed_it_and_its_run_is_marked(tmp_path: Path) -> None:
    run_fake(tmp_path / "run")
    stored = json.loads((tmp_path / "run" / RUN_FILE).read_text())
    assert stored["privileged"] == ["object_names", "object_poses"]
    episodes = load_run(tmp_path / "run")
    (note,) = privileged(episodes)
    assert "read privileged simulator state (object_names, object_poses)" in note
    latex = to_latex(build_table(episodes, Suite.MOD))  # printed under the table, not a comment
    assert any(line.startswith(r"\par ") and "privileged" in line for line in latex.splitlines())


def test_the_run_of_a_policy_that_reads_nothing_privileged_is_unmarked(tmp_path: Path) -> None:
    """A learned policy's config leaves the field out (as before it existed) and its table
    carries no note."""
    config = RunConfig(policy="graphpoint", suite="mod")
    assert "privileged" not in config.to_dict()
    assert identity_of(config.to_dict())["privileged"] == []
    assert declarations(_Peeker).privileged == ()


def test_the_scripted_experts_records_are_unchanged_and_read_as_privileged() -> None:
    """The expert declares what it always read; its configs leave the field out, and a record
    without it (every committed scripted run) reads as privileged, so a table marks it."""
    from comani.experts import make_policy

    keys = declarations(make_policy).privileged
    assert keys == ("object_names", "object_poses")
    config = RunConfig(policy="scripted", suite="mod", privileged=keys)
    assert "privileged" not in config.to_dict()
    committed = Path(__file__).resolve().parents[1] / "results" / "runs" / "scripted-mod"
    stored = json.loads((committed / RUN_FILE).read_text())
    assert identity_of(stored)["privileged"] == list(keys) == config.identity()["privileged"]
    assert privileged(load_run(committed))


def test_a_resume_with_another_privileged_declaration_is_refused(tmp_path: Path) -> None:
    """A run whose policy was handed the poses cannot grow with episodes of one that was not."""
    run_fake(tmp_path / "run")
    path = tmp_path / "run" / RUN_FILE
    stored = json.loads(path.read_text())
    del stored["privileged"]  # as a policy declaring none would have written it
    path.write_text(json.dumps(stored))
    with pytest.raises(RunConflictError, match="privileged"):
        run_fake(tmp_path / "run")


def test_a_factory_that_hides_a_privileged_key_is_refused(tmp_path: Path) -> None:
    """The run's mark comes from the factory's declaration: a policy listing more than its
    factory says is refused before it plays, naming the fix."""
    spec = "comani.evaluation.fakes:make_undeclared_privileged_policy"
    config = WorkerConfig(policy=spec, suite="mod", out_dir=str(tmp_path),
                          privileged=("object_names", "object_poses"))
    with pytest.raises(EvaluationError, match="same observation_keys attribute"):
        build_policy(config)


@pytest.mark.parametrize("edited", ["object_poses", ["object_poses", 3], ["gripper_state"]])
def test_an_edited_privileged_field_is_one_line_naming_the_record(tmp_path: Path,
                                                                  edited: Any) -> None:
    """Not a table of its characters: a record whose field is no list of privileged keys."""
    run_fake(tmp_path / "run")
    path = tmp_path / "run" / EPISODES_FILE
    lines = path.read_text().splitlines()
    first = json.loads(lines[0])
    first["config"]["privileged"] = edited
    path.write_text("\n".join([json.dumps(first), *lines[1:]]) + "\n")
    with pytest.raises(RecordError, match=r"episodes.jsonl:1: config.privileged must list"):
        load_run(tmp_path / "run")
