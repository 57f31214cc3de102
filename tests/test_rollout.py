"""The episode loop on a kinematic fake of the simulator API: bad policies fail the episode with
the reason, atomic tasks stop early, sequences switch by goal (ES) or by progress (SS)."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from test_checkers import GEOMETRY, START, UPRIGHT

from comani.evaluation import run_episode
from comani.evaluation.rollout import (
    GOAL_HOLD_STEPS,
    TRANSITION_LIFT_STEPS,
    TRANSITION_RELEASE_STEPS,
)
from comani.sim.state import TABLE, Pose, WorldState
from comani.tasks import Entity, Subtask, Suite, parse_task_ref

GRASP_RADIUS = 0.05


class KinematicEnv:
    """The simulator API (``comani.sim`` env) over toy physics: the TCP teleports to the commanded
    position; a closed gripper within ``GRASP_RADIUS`` of an object carries it; an opened one
    drops it onto whatever box lies below (or the table)."""

    geometry = GEOMETRY

    def __init__(self) -> None:
        self.keys: frozenset[str] = frozenset()
        self.subtasks: list[Subtask] = []

    def set_observation_keys(self, keys: frozenset[str]) -> None:
        self.keys = keys

    def reset(self, task: Any, init_index: int) -> dict[str, Any]:
        self.positions = {e: p.copy() for e, p in START.items()}
        self.eef = np.array([-0.3, 0.0, 0.3])
        self.held: Entity | None = None
        self.step_count = 0
        self.subtasks = [task.subtasks[0]]
        return self.observe(self.keys)

    def set_subtask(self, subtask: Subtask) -> None:
        self.subtasks.append(subtask)

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], dict[str, Any]]:
        self.step_count += 1
        self.eef = np.asarray(action[:3], float)
        closed = action[6] > 0
        if closed and self.held is None:
            near = [e for e, p in self.positions.items() if e is not Entity.STOVE_KNOB
                    and np.linalg.norm(p - self.eef) < GRASP_RADIUS]
            self.held = near[0] if near else None
        if self.held is not None and closed:
            self.positions[self.held] = self.eef.copy()
        elif self.held is not None:
            self._drop(self.held)
            self.held = None
        return self.observe(self.keys), {"world": self.world_state()}

    def _drop(self, entity: Entity) -> None:
        pos, half = self.positions[entity], GEOMETRY[entity].half_extents
        support_top = 0.0
        for other, p in self.positions.items():
            h = GEOMETRY[other].half_extents
            if other is not entity and np.all(np.abs(pos[:2] - p[:2]) <= h[:2]):
                support_top = max(support_top, p[2] + h[2])
        pos[2] = support_top + half[2]

    def _support(self, entity: Entity) -> str:
        pos, half = self.positions[entity], GEOMETRY[entity].half_extents
        for other, p in self.positions.items():
            h = GEOMETRY[other].half_extents
            if other is not entity and abs(p[2] + h[2] - (pos[2] - half[2])) < 1e-6 and np.all(
                    np.abs(pos[:2] - p[:2]) <= h[:2]):
                return other.value
        return TABLE if abs(pos[2] - half[2]) < 1e-6 else ""

    def world_state(self) -> WorldState:
        contacts = {(e.value, s) for e in self.positions if (s := self._support(e))}
        if self.held is not None:
            contacts.add((self.held.value, "gripper"))
        poses = {e: Pose(p.copy(), UPRIGHT.copy()) for e, p in self.positions.items()}
        held = frozenset({self.held.value}) if self.held is not None else frozenset()
        return WorldState(self.step_count, poses, 0.0, Pose(self.eef.copy(), UPRIGHT.copy()),
                          0.04 if self.held else 0.08, frozenset(contacts), held)

    def observe(self, keys: frozenset[str]) -> dict[str, Any]:
        names = list(self.positions)
        return {"eef_pos": self.eef.copy(), "eef_quat": np.array([0.0, 1.0, 0.0, 0.0]),
                "object_names": np.array([e.value for e in names]),
                "object_poses": np.array([[*self.positions[e], *UPRIGHT] for e in names])}


class TeleportExpert:
    """Picks the patient and places it on / right of the target in four teleports, then waits;
    reports progress 1 once it has let go."""

    observation_keys = frozenset({"object_names", "object_poses"})  # privileged: it teleports

    def __init__(self, progress_always: float | None = None) -> None:
        self.resets: list[str] = []
        self.progress_always = progress_always

    def reset(self, instruction: str, graph: Subtask) -> None:
        self.resets.append(instruction)
        self.graph, self.calls = graph, 0

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        poses = dict(zip(obs["object_names"], obs["object_poses"], strict=True))
        patient, target = self.graph.patient, self.graph.target
        self.calls += 1
        progress = 1.0 if self.calls > 1 else 0.0
        if self.progress_always is not None:
            progress = self.progress_always
        if self.calls > 1:  # done: stay open where we are
            return {"actions": [[*obs["eef_pos"], 0, 0, 0, -1.0]], "progress": progress}
        start = poses[patient.value][:3]
        goal = poses[target.value][:3].copy()
        t_half, p_half = GEOMETRY[target].half_extents, GEOMETRY[patient].half_extents
        if self.graph.modifier.value == "on":
            goal[2] += t_half[2] + p_half[2]
        else:
            goal[1] -= t_half[1] + 0.08
            goal[2] = p_half[2]
        lift = np.array([0.0, 0.0, 0.2])
        plan = [(start, 1), (start + lift, 1), (goal + lift, 1), (goal, 1), (goal, -1)]
        return {"actions": [[*p, 0, 0, 0, g] for p, g in plan], "progress": progress}


class BrokenPolicy:
    observation_keys = frozenset()

    def __init__(self, answer: Any) -> None:
        self.answer = answer

    def reset(self, instruction: str, graph: Subtask) -> None:
        pass

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        if isinstance(self.answer, Exception):
            raise self.answer
        return self.answer


class ListRecorder:
    def __init__(self) -> None:
        self.steps: list[int] = []
        self.closed = False

    def log_step(self, step: int, obs: Any, world: WorldState, policy_out: Any) -> None:
        self.steps.append(step)

    def close(self) -> None:
        self.closed = True


BOWL_RIGHT_OF_PLATE = parse_task_ref("0", Suite.ACT)  # Put the bowl to the right of the plate.


@pytest.mark.parametrize(("answer", "message"), [
    ({"actions": np.full((4, 7), np.nan)}, "NaN"),
    ({"actions": np.zeros((4, 6))}, "shape"),
    (RuntimeError("CUDA out of memory"), "policy.infer raised RuntimeError"),
])
def test_bad_policy_fails_the_episode_with_the_reason(answer: Any, message: str) -> None:
    recorder = ListRecorder()
    result = run_episode(KinematicEnv(), BrokenPolicy(answer), BOWL_RIGHT_OF_PLATE, 0,
                         recorder=recorder)
    assert not result.success and not result.acsr
    assert message in result.error and message in result.reason
    record = json.loads(json.dumps(result.to_dict()))
    assert record["error"] == result.error and record["switch_events"][0]["cause"] == "error"
    assert record["paper_index"] == 0 and record["code_id"] == 0
    assert recorder.closed and recorder.steps == [0]


def test_atomic_task_succeeds_and_stops_early() -> None:
    recorder = ListRecorder()
    result = run_episode(KinematicEnv(), TeleportExpert(), BOWL_RIGHT_OF_PLATE, 0,
                         recorder=recorder)
    assert result.success and result.acsr, result.reason
    # The goal first holds at the 5th (release) step and must hold GOAL_HOLD_STEPS steps.
    assert result.steps == 5 + GOAL_HOLD_STEPS - 1
    assert result.switches[0].cause == "goal"
    assert recorder.steps == list(range(result.steps + 1))
    assert result.to_dict()["subtasks"][0]["action"]["ok"]


def test_sweep_task_reached_by_carrying_is_sr_but_not_acsr() -> None:
    sweep = parse_task_ref("9", Suite.ACT)
    result = run_episode(KinematicEnv(), TeleportExpert(), sweep, 0)
    assert result.success and not result.acsr
    assert "not a sweep" in result.subtasks[0].verdict.reason


def test_sequence_es_switches_on_goal_with_scripted_release() -> None:
    task = parse_task_ref("3", Suite.SEQ)
    env, policy = KinematicEnv(), TeleportExpert()
    result = run_episode(env, policy, task, 0, switch="es")
    causes = [e.cause for e in result.switches]
    assert causes == ["goal", "goal", "goal"], result.reason
    assert policy.resets == [s.instruction for s in task.subtasks]
    assert env.subtasks == list(task.subtasks)
    transition = TRANSITION_RELEASE_STEPS + TRANSITION_LIFT_STEPS
    assert result.subtasks[1].start_step == 5 + GOAL_HOLD_STEPS - 1 + transition
    assert result.ordered_prefix == 3 and result.success


def test_sequence_ss_switches_on_progress() -> None:
    task = parse_task_ref("3", Suite.SEQ)
    result = run_episode(KinematicEnv(), TeleportExpert(), task, 0, switch="ss")
    assert [e.cause for e in result.switches] == ["progress"] * 3
    assert result.success and result.ordered_prefix == 3
    # An overconfident policy (progress 0.95 from its first call) executing one action per call
    # switches after its second call, before it has placed anything.
    eager = run_episode(KinematicEnv(), TeleportExpert(progress_always=0.95), task, 0,
                        switch="ss", execute_steps=1)
    assert [e.cause for e in eager.switches] == ["progress"] * 3
    assert eager.subtasks[1].start_step == 1 + TRANSITION_RELEASE_STEPS + TRANSITION_LIFT_STEPS
    assert not eager.success and eager.ordered_prefix == 0
