"""Test doubles for the evaluation pipeline: a tiny point-mass "env", a rollout for it, policies.

They let the runner, its workers, resume and replays be tested in milliseconds without MuJoCo,
and they show the smallest thing that satisfies each contract. The physics is one line: the TCP
moves a capped distance towards the commanded position; an episode succeeds when the TCP ends
within ``SUCCESS_RADIUS`` of the patient. Scenes are a pure function of the initial state
index; the ``noisy`` policy draws from NumPy's global RNG, which the runner seeds per episode.
The ``uneven`` policy also says when it is done, so episodes end after different numbers of
steps (what a batched worker must cope with); :class:`FakeBatchPolicy` adds ``infer_batch``.
"""

from __future__ import annotations

import json
import os
import random
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from comani.errors import CoManiValueError
from comani.evaluation.errors import InfrastructureError
from comani.evaluation.stepwise import PolicyCall, Stepwise, drive
from comani.protocol import RGB_KEYS, STATE_KEYS, VIEW_RGB_KEYS, PolicyOutputError, validate_output
from comani.sim.state import Pose, WorldState
from comani.tasks import SCENE_OBJECTS, Entity, Subtask, Task

SUCCESS_RADIUS = 0.02
MAX_MOVE = 0.05  # metres per step
DEFAULT_STEPS = 6  # reach 0.3 m: about half the episodes succeed
IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])
#: The keys the real env can add (comani.sim.env.CAMERA_KEYS; not imported: that loads MuJoCo).
CAMERA_KEYS = frozenset({"rgb", "depth", "segmentation", "actor_points", "patient_points",
                         "target_points", "scene_points", "cam_extrinsics", "cam_intrinsics",
                         *VIEW_RGB_KEYS})


class FakeEnv:
    """The ``CoManiEnv`` interface the runner and the benchmark use, on a point mass.

    Counts what the runner does with it (episodes per env, closing) so tests can check it.
    Initial state k is a pure function of k, like the suite's matched initial states.
    """

    geometry = None  # no collision boxes: replays skip goal predicates

    def __init__(self, suite: str = "mod", camera: bool = False, image_size: int = 16,
                 control: str = "absolute", seed: int = 0) -> None:
        self.suite, self.camera, self.image_size, self.control = suite, camera, image_size, control
        self.episodes = 0
        self.closed = False
        self.step_count = 0

    def set_observation_keys(self, keys: frozenset[str]) -> None:
        unknown = frozenset(keys) - STATE_KEYS - CAMERA_KEYS
        if unknown:  # as the real env does
            raise CoManiValueError(f"unknown observation keys {sorted(unknown)}; available: "
                                   f"{sorted(CAMERA_KEYS)}")
        self.camera = self.camera or bool(RGB_KEYS & frozenset(keys))

    def reset(self, task: Task, init_index: int) -> dict[str, Any]:
        self.episodes += 1
        self.step_count = 0
        rng = np.random.default_rng(init_index)
        self.objects = {e: rng.uniform(-0.3, 0.3, size=3) for e in SCENE_OBJECTS}
        self.eef = np.zeros(3)
        return self.observe()

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], dict[str, Any]]:
        delta = np.asarray(action[:3], float) - self.eef
        distance = float(np.linalg.norm(delta))
        self.eef = self.eef + delta * min(1.0, MAX_MOVE / max(distance, 1e-9))
        self.step_count += 1
        return self.observe(), {"world": self.world_state()}

    def world_state(self) -> WorldState:
        poses = {e: Pose(p.copy(), IDENTITY_QUAT.copy()) for e, p in self.objects.items()}
        return WorldState(step=self.step_count, poses=poses, knob_angle=0.0,
                          eef=Pose(self.eef.copy(), IDENTITY_QUAT.copy()), gripper_opening=0.08)

    def observe(self, keys: frozenset[str] = frozenset()) -> dict[str, Any]:
        names = np.array([e.value for e in SCENE_OBJECTS])
        obs: dict[str, Any] = {
            "eef_pos": self.eef.copy(),
            "eef_quat": IDENTITY_QUAT.copy(),
            "gripper_opening": np.array([0.08]),
            "object_names": names,
            "object_poses": np.array([[*self.objects[e], *IDENTITY_QUAT] for e in SCENE_OBJECTS]),
        }
        if self.camera:
            shade = int(np.clip(128 + 400 * self.eef[0], 0, 255))
            for key in RGB_KEYS:
                obs[key] = np.full((self.image_size, self.image_size, 3), shade, np.uint8)
            obs["patient_points"] = np.repeat(self.objects[Entity.BOWL][None], 4, axis=0)
        return obs

    def close(self) -> None:
        self.closed = True


def make_env(suite: str, camera: bool = False, image_size: int = 16, control: str = "absolute",
             seed: int = 0) -> FakeEnv:
    """Same signature as ``comani.sim.make_env``."""
    return FakeEnv(suite, camera, image_size, control, seed)


def run_episode(env: FakeEnv, policy: Any, task: Task, init_index: int, *, switch: str = "es",
                seed: int = 0, max_steps: int | None = None, recorder: Any = None
                ) -> dict[str, Any]:
    """The fake env's rollout: :func:`play_episode` with every call answered by ``policy``."""
    return drive(play_episode(env, policy, task, init_index, switch=switch, seed=seed,
                              max_steps=max_steps, recorder=recorder), policy)


def play_episode(env: FakeEnv, policy: Any, task: Task, init_index: int, *, switch: str = "es",
                 seed: int = 0, max_steps: int | None = None, recorder: Any = None
                 ) -> Stepwise[dict[str, Any]]:
    """The fake env's rollout, stepwise (comani.evaluation.stepwise): like the real one, a bad
    policy answer fails the episode, and it ends early once the policy reports progress 1.

    A policy that *raises* is not caught here on purpose, so tests also exercise the runner's
    own safety net for rollouts that let exceptions escape.
    """
    start = time.perf_counter()
    env.set_observation_keys(frozenset(getattr(policy, "observation_keys", ())))
    obs = env.reset(task, init_index)
    steps, error = 0, None
    subtask = task.subtasks[0]
    patient = env.objects.get(subtask.patient, np.zeros(3))
    if callable(getattr(policy, "set_seed", None)):
        yield PolicyCall("set_seed", (seed,))
    yield PolicyCall("reset", (subtask.instruction, subtask))
    try:
        if recorder is not None:
            recorder.log_step(0, obs, env.world_state(), None)
        for steps in range(1, (max_steps or DEFAULT_STEPS) + 1):
            out = yield PolicyCall("infer", (obs,))
            actions, progress = validate_output(out)
            obs, info = env.step(actions[0])
            if recorder is not None:
                recorder.log_step(steps, obs, info["world"], out)
            if progress is not None and progress >= 1.0:  # the policy says it is done
                break
    except PolicyOutputError as exc:
        error = f"PolicyOutputError: {exc}"
    finally:
        if recorder is not None:
            recorder.close()
    success = error is None and float(np.linalg.norm(env.eef - patient)) < SUCCESS_RADIUS
    return {
        "success": success,
        "acsr": success,
        "subtasks": [{"completed_step": steps if success else None, "goal_at_end": success,
                      "reason": error or ("reached the patient" if success else "too far")}
                     for _ in task.subtasks],
        "steps": steps,
        "final_eef": env.eef.tolist(),  # like the real result's final_world: exposes any drift
        "wall_time": time.perf_counter() - start,
        "error": error,
    }


class FakeServerLost(InfrastructureError):
    """What a lost policy server looks like to the runner (tests raise it on purpose)."""


#: Set to True to make every ``lost`` policy call fail as a lost server would (in-process).
SERVER_DOWN = False
#: Environment variable naming a JSON file of fault odds for the ``chaos`` variant (the soak).
CHAOS_ENV = "COMANI_FAKE_CHAOS"


class FakePolicy:
    """Heads for the patient's position; ``variant`` selects a failure mode for tests:
    ``raise``/``nan``/``shape``/``exit`` (policy faults), ``lost`` (a lost server while
    :data:`SERVER_DOWN`), ``hang`` (init 1 never answers: ``--policy-timeout``), ``chaos``
    (random lost servers, hangs and worker deaths, odds from :data:`CHAOS_ENV`; the soak),
    ``noisy`` (draws from NumPy's global RNG), ``uneven`` (noisy, and reports progress 1 on the
    step that reaches the patient, so episodes differ in length).
    """

    #: It heads for the patient's true position: privileged, as its runs are marked.
    observation_keys: frozenset[str] = frozenset({"object_poses", "object_names"})

    def __init__(self, variant: str | None = None) -> None:
        self.variant = variant
        self.patient: Entity | None = None
        if variant == "typo_keys":  # "rgbd" is no observation key
            self.observation_keys = FakePolicy.observation_keys | {"rgbd"}

    def reset(self, instruction: str, graph: Subtask) -> None:
        self.patient = graph.patient

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        if self.variant == "raise":
            raise RuntimeError("fake policy failure")
        if self.variant == "exit":
            sys.exit(3)
        if self.variant == "lost" and SERVER_DOWN:
            raise FakeServerLost("lost the policy server at ws://fake: connection closed")
        if self.variant == "hang" and self._init_index(obs) == 1:
            time.sleep(30)
        if self.variant == "chaos":
            _chaos(obs)
            if self._init_index(obs) % 7 == 3:  # a genuine policy fault, the same every run
                raise RuntimeError("fake policy fault on this scene")
        if self.variant == "slow":  # gives a test time to kill the run mid-way
            time.sleep(0.01)
        if self.variant == "nan":
            return {"actions": np.full((1, 7), np.nan)}
        if self.variant == "shape":
            return {"actions": np.zeros(5)}
        noise = np.random.normal if self.variant in ("noisy", "uneven") else None
        return self._head_for(obs, self.patient, noise, done=self.variant == "uneven")

    @staticmethod
    def _head_for(obs: Mapping[str, Any], patient: Entity | None,
                  noise: Callable[..., np.ndarray] | None, done: bool = False) -> dict[str, Any]:
        """One action towards ``patient`` (plus ``noise(0, 0.004, size=3)``); with ``done``,
        progress 1 once this step reaches it."""
        assert patient is not None, "call reset(instruction, graph) before infer()"
        names = list(np.asarray(obs["object_names"]))
        goal = np.asarray(obs["object_poses"])[names.index(patient.value), :3]
        action = np.concatenate([goal, np.zeros(3), [1.0]])
        if noise is not None:
            action[:3] += noise(0.0, 0.004, size=3)
        reached = float(np.linalg.norm(action[:3] - np.asarray(obs["eef_pos"]))) <= MAX_MOVE
        return {"actions": action[None], "progress": 1.0 if done and reached else 0.5}


    @staticmethod
    def _init_index(obs: Mapping[str, Any]) -> int:
        """The fake scene's initial state, read back from the bowl's position (test hooks)."""
        for index in range(64):
            rng = np.random.default_rng(index)
            if np.allclose(rng.uniform(-0.3, 0.3, size=3), np.asarray(obs["object_poses"])[0, :3]):
                return index
        return -1


#: The size of every ``FakeBatchPolicy.infer_batch`` call in this process (tests read it).
BATCH_SIZES: list[int] = []


class FakeBatchPolicy(FakePolicy):
    """The ``uneven`` policy with the batched protocol (comani.protocol.BatchPolicy): per-env
    patient and noise generator, seeded per episode, one ``infer_batch`` for many envs.

    Its noise comes from its own per-env generators, never the global RNG, as a batched
    policy's must; ``reset``/``infer``/``set_seed`` are env 0's, so an unbatched run plays the
    same episodes.
    """

    def __init__(self, hang: bool = False) -> None:
        super().__init__("uneven")
        self.hang = hang  # a batch holding init 1 never answers (--policy-timeout)
        self._patients: dict[int, Entity] = {}
        self._noise: dict[int, np.random.Generator] = {}

    def set_seed(self, seed: int) -> None:
        self.set_seed_env(0, seed)

    def reset(self, instruction: str, graph: Subtask) -> None:
        self.reset_env(0, instruction, graph)

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        return self.infer_batch([obs], [0])[0]

    def set_seed_env(self, env: int, seed: int) -> None:
        self._noise[env] = np.random.default_rng(seed)

    def reset_env(self, env: int, instruction: str, graph: Subtask) -> None:
        self._patients[env] = graph.patient
        self._noise.setdefault(env, np.random.default_rng(0))  # until set_seed_env seeds it

    def infer_batch(self, observations: Sequence[Mapping[str, Any]], envs: Sequence[int]
                    ) -> list[dict[str, Any]]:
        BATCH_SIZES.append(len(envs))
        if self.hang and any(self._init_index(obs) == 1 for obs in observations):
            time.sleep(30)
        return [self._head_for(obs, self._patients[env], self._noise[env].normal, done=True)
                for obs, env in zip(observations, envs, strict=True)]


def make_batch_policy(checkpoint: str | None = None, variant: str | None = None,
                      **kwargs: Any) -> FakeBatchPolicy:
    """Factory of :class:`FakeBatchPolicy` (by import path, like a user's batched policy);
    ``variant="hang"`` makes a batch holding init 1 hang."""
    return FakeBatchPolicy(hang=variant == "hang")


make_batch_policy.observation_keys = FakeBatchPolicy.observation_keys  # type: ignore[attr-defined]


def _chaos(obs: Mapping[str, Any]) -> None:
    """Random infrastructure faults (never policy faults: a clean run must give the same
    records). Odds per call, from the JSON file named by :data:`CHAOS_ENV`:
    ``{"lost": p, "hang": p, "die": p}``; each draw uses the OS's entropy, not the seeded RNGs."""
    path = os.environ.get(CHAOS_ENV)
    if not path:
        return
    odds = json.loads(Path(path).read_text())
    draw = random.SystemRandom().random()
    if draw < odds.get("die", 0.0):
        os._exit(17)  # a worker (or, in-process, the driver) killed mid-episode
    draw -= odds.get("die", 0.0)
    if draw < odds.get("lost", 0.0):
        raise FakeServerLost("chaos: lost the policy server")
    draw -= odds.get("lost", 0.0)
    if draw < odds.get("hang", 0.0):
        time.sleep(60)


def make_policy(checkpoint: str | None = None, variant: str | None = None,
                **kwargs: Any) -> FakePolicy:
    """Registered-style factory, so tests resolve it by import path like a user policy."""
    return FakePolicy(variant)


make_policy.observation_keys = FakePolicy.observation_keys  # type: ignore[attr-defined]


def make_not_a_policy(checkpoint: str | None = None, variant: str | None = None,
                      **kwargs: Any) -> object:
    """A factory that returns something without ``reset``/``infer`` (a user's mistake)."""
    return {"checkpoint": checkpoint}


class _PrivilegedPeeker(FakePolicy):
    observation_keys = FakePolicy.observation_keys | {"knob_angle"}


def make_undeclared_privileged_policy(checkpoint: str | None = None,
                                      variant: str | None = None, **kwargs: Any) -> FakePolicy:
    """A factory whose policy lists a privileged key the factory does not declare (a user's
    mistake: the run would be marked with less than its policy was handed)."""
    return _PrivilegedPeeker(variant)


make_undeclared_privileged_policy.observation_keys = FakePolicy.observation_keys  # type: ignore[attr-defined]
