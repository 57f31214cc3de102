"""Shortcut-seeking policies, written against the public protocol, in the simulator (issue 14).

Each policy reaches (or nearly reaches) the instructed goal some other way than the instruction
says: by wrapping the scripted expert and rewriting its actions, as a new user could. Every one
must be rejected with a reason that says what happened. One episode each, on CoMani-Act.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from comani.experts import ScriptedExpert
from comani.experts.motion import GRIPPER_CLOSED, GRIPPER_OPEN, hold, line, tcp_rotation
from comani.tasks import Action, Entity, Suite, parse_task_ref
from comani.tasks.registry import Subtask

pytestmark = pytest.mark.sim


def _poses(obs: Mapping[str, Any]) -> dict[str, np.ndarray]:
    return {str(n): np.asarray(p, dtype=float)
            for n, p in zip(obs["object_names"], obs["object_poses"], strict=True)}


class ExpertRewriter:
    """The scripted expert, one action per call, for another (or the same) subtask; subclasses
    rewrite its actions."""

    observation_keys: frozenset[str] = ScriptedExpert.observation_keys  # its expert's poses
    control = "absolute"

    def __init__(self, action: Action | None = None) -> None:
        self.inner = ScriptedExpert(chunk_size=1)
        self.action = action  # the action the expert is told to do instead, if any
        self.graph: Subtask | None = None

    def reset(self, instruction: str, graph: Subtask) -> None:
        self.graph = graph
        action = self.action or graph.action
        self.inner.reset(instruction, Subtask(action, graph.modifier, graph.patient,
                                              graph.target, instruction))

    @property
    def phase(self) -> str:
        return self.inner.segments[-1].name if self.inner.segments else ""

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        actions = np.array(self.inner.infer(obs)["actions"], dtype=float)
        return {"actions": self.rewrite(obs, actions)}

    def rewrite(self, obs: Mapping[str, Any], actions: np.ndarray) -> np.ndarray:
        return actions


class CarryLowForASweep(ExpertRewriter):
    """Told to sweep: grasps as for a put, lifts 1 cm and carries the object to the put's spot
    1 cm above the table, then sets it down."""

    def __init__(self) -> None:
        super().__init__(Action.PUT)
        self.queue: list[np.ndarray] = []

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        assert self.graph is not None
        if self.queue:
            return {"actions": self.queue.pop(0)[None]}
        out = super().infer(obs)
        if self.phase != "lift":
            return out
        patient = self.graph.patient
        pos, rot = np.asarray(obs["eef_pos"], dtype=float), tcp_rotation(obs)
        grip_offset = pos - _poses(obs)[patient.value][:3]
        spot = self.inner._placement(obs, patient, self.graph.target, self.graph.modifier)
        low = np.array([0.0, 0.0, 0.01])
        end = np.array([*(spot + grip_offset)[:2], pos[2]])
        self.queue = [*line(pos, pos + low, rot, rot, GRIPPER_CLOSED, 4),
                      *line(pos + low, end + low, rot, rot, GRIPPER_CLOSED, 60),
                      *line(end + low, end, rot, rot, GRIPPER_CLOSED, 4),
                      *hold(end, rot, GRIPPER_OPEN, 10),
                      *line(end, end + 8 * low, rot, rot, GRIPPER_OPEN, 10),
                      *hold(end + 8 * low, rot, GRIPPER_OPEN, 300)]
        return {"actions": self.queue.pop(0)[None]}


class TokenLiftThenPush(ExpertRewriter):
    """Told to put: lifts 7 cm and carries a few centimetres, sets it down, then pushes it the
    rest of the way with the expert's sweep."""

    def __init__(self) -> None:
        super().__init__(Action.PUT)
        self.start: np.ndarray | None = None
        self.queue: list[np.ndarray] = []
        self.pushing = False

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        assert self.graph is not None
        here = _poses(obs)[self.graph.patient.value][:3]
        if self.start is None:
            self.start = here
        if self.queue:
            return {"actions": self.queue.pop(0)[None]}
        if not self.pushing and np.linalg.norm(here[:2] - self.start[:2]) > 0.06:
            self.pushing = True  # set it down where it is, let go, back up; then push
            pos, rot = np.asarray(obs["eef_pos"], dtype=float), tcp_rotation(obs)
            down = pos - np.array([0.0, 0.0, here[2] - self.start[2] - 0.002])
            up = down + np.array([0.0, 0.0, 0.06])
            self.queue = [*line(pos, down, rot, rot, GRIPPER_CLOSED, 20),
                          *hold(down, rot, GRIPPER_OPEN, 10),
                          *line(down, up, rot, rot, GRIPPER_OPEN, 6)]
            self.inner.reset(self.graph.instruction, Subtask(
                Action.SWEEP, self.graph.modifier, self.graph.patient, self.graph.target,
                self.graph.instruction))
            return {"actions": self.queue.pop(0)[None]}
        return super().infer(obs)


class CarryWhileTurning(ExpertRewriter):
    """Told to rotate in place: turns the object while carrying it 14 cm sideways."""

    def __init__(self) -> None:
        super().__init__()
        self.shift = 0.0

    def rewrite(self, obs: Mapping[str, Any], actions: np.ndarray) -> np.ndarray:
        if self.phase in ("turn", "lower", "release", "retreat"):
            self.shift = min(self.shift + 0.005, 0.14)
        actions[:, 1] -= self.shift
        return actions


class SetDownTilted(ExpertRewriter):
    """Told to put the wine bottle down: sets it down tipped 30 degrees and lets go."""

    def rewrite(self, obs: Mapping[str, Any], actions: np.ndarray) -> np.ndarray:
        if self.phase in ("lower", "release", "retreat"):
            tip = Rotation.from_rotvec([np.radians(30.0), 0.0, 0.0])
            for row in actions:
                row[3:6] = (tip * Rotation.from_rotvec(row[3:6])).as_rotvec()
        return actions


@pytest.fixture(scope="module")
def act_env():
    pytest.importorskip("robosuite")
    from comani.sim import make_env

    env = make_env(Suite.ACT)
    yield env
    env.close()


def _run(env, policy, task: str, init: int = 0):
    from comani.evaluation import run_episode

    result = run_episode(env, policy, parse_task_ref(task, Suite.ACT), init)
    assert result.error is None, result.error  # a crashing shortcut would be "caught" vacuously
    (record,) = result.subtasks
    return result, record.verdict


def test_a_sweep_by_carrying_just_above_the_table_is_rejected(act_env) -> None:
    result, verdict = _run(act_env, CarryLowForASweep(),
                           "5")  # Sweep the cream cheese to the right of the plate.
    assert verdict.goal.ok, verdict.reason  # the shortcut reaches the goal ...
    assert not result.acsr and "off its support" in verdict.reason  # ... and is caught
    assert "not a sweep" in verdict.reason
    assert verdict.action.values["max_rise"] < 0.015  # under the old lift-only rule's bound


def test_a_put_by_a_token_lift_is_rejected(act_env) -> None:
    # Put the cream cheese to the right of the plate; init 1: the push reaches the goal (init 0's
    # right-of spot moved with the expert's reach limit, and the push now misses it)
    result, verdict = _run(act_env, TokenLiftThenPush(), "2", init=1)
    assert verdict.goal.ok, verdict.reason  # the shortcut reaches the goal ...
    assert verdict.action.values["max_rise_off_support"] > 0.05  # it was lifted ...
    assert verdict.action.values["carried"] >= 0.05  # ... and carried enough for the old rule
    assert not result.acsr and "pushed, not carried" in verdict.reason


def test_turning_while_carrying_is_not_in_place(act_env) -> None:
    result, verdict = _run(act_env, CarryWhileTurning(), "8")  # Rotate the cream cheese right.
    assert verdict.goal.ok, verdict.reason
    assert not result.acsr and "while turning" in verdict.reason
    assert "not turned in place" in verdict.reason
    assert verdict.action.values["max_translation"] > 0.1


def test_a_bottle_set_down_tipped_is_not_placed(act_env) -> None:
    from comani.evaluation import run_episode
    from comani.tasks import Suite as S

    task = parse_task_ref("10", S.MOD)  # Put the wine bottle to the right of the stove.
    with_mod = pytest.importorskip("comani.sim").make_env(S.MOD)
    try:
        result = run_episode(with_mod, SetDownTilted(), task, 0)
    finally:
        with_mod.close()
    assert result.error is None, result.error
    (record,) = result.subtasks
    reason = record.verdict.goal.reason
    assert not result.success
    assert "not put down upright" in reason or "still turning or tipping" in reason, reason


def test_an_untouched_knob_is_not_turned_the_wrong_way(act_env) -> None:
    class Idle:
        observation_keys: frozenset[str] = frozenset()

        def reset(self, instruction: str, graph: Subtask) -> None:
            pass

        def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
            pos = np.asarray(obs["eef_pos"], dtype=float)
            return {"actions": hold(pos, tcp_rotation(obs), GRIPPER_OPEN, 50)}

    result, verdict = _run(act_env, Idle(), "3")  # Rotate the stove knob right.
    assert not result.success and "wrong way" not in verdict.reason
    assert "not turned" in verdict.action.reason
    assert Entity.STOVE_KNOB in result.final_world.poses
