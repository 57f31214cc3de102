"""CoMani tasks as gymnasium environments: ``gymnasium.make("comani/Mod-0-v0")``.

Importing this module registers one id per suite and paper index (``comani/Mod-0-v0`` …
``comani/Mod-17-v0``, ``comani/Act-0-v0`` …, ``comani/Seq-0-v0`` …); without the import,
``gymnasium.make("comani.gym:comani/Mod-0-v0")`` imports it for you.

The episode is the benchmark's: :meth:`CoManiGymEnv.reset` loads matched initial state
``options["init_index"]`` (drawn from the seeded generator when absent), a step is one 20 Hz
control step with the protocol's absolute 7-D action, and the episode *is* the evaluator's
(:func:`comani.evaluation.rollout.play_episode`, each action answering its policy call as a
one-action chunk), so it ends the way :func:`comani.evaluation.rollout.run_episode` ends it:
the goal held ``GOAL_HOLD_STEPS`` steps (``terminated``) or the step budget spent
(``truncated``). A CoMani-Seq episode switches subtasks
the ES way: when a subtask's goal holds, the env releases, lifts and selects the next subtask, and
``info["subtask_switched"]`` tells the agent to reset its policy with ``info["subtask"]``.

On the last step ``info`` carries the judgement (``success`` = SR, ``acsr``, ``reason`` and each
executed subtask's verdicts); the reward is 1.0 on that step for an SR success, 0 otherwise.
Observations hold the protocol keys (``comani.protocol``) except ``object_names``, a string array
that gymnasium spaces cannot describe: it is in ``info["object_names"]``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces

from comani.errors import CoManiValueError
from comani.protocol import ACTION_DIM, RGB_KEYS, STATE_KEYS
from comani.tasks.ids import PaperIndex
from comani.tasks.registry import Subtask, Task, get_task, suite_tasks
from comani.tasks.vocabulary import Suite

#: The gymnasium namespace of every CoMani id.
NAMESPACE = "comani"
VERSION = 0

_N_ACTOR_POINTS = 6
_N_ENTITY_POINTS = 32


def env_id(task: Task) -> str:
    """``comani/Mod-0-v0`` for CoMani-Mod's paper task 0."""
    return f"{NAMESPACE}/{task.suite.value.capitalize()}-{task.paper_index.value}-v{VERSION}"


def _box(shape: tuple[int, ...], low: float = -np.inf, high: float = np.inf,
         dtype: type = np.float64) -> spaces.Box:
    return spaces.Box(low=low, high=high, shape=shape, dtype=dtype)


def observation_space(keys: Iterable[str], n_objects: int, image_size: int) -> spaces.Dict:
    """The Dict space of the protocol keys ``keys`` (proprioception always included)."""
    size = (image_size, image_size)
    shapes: dict[str, spaces.Space] = {
        "eef_pos": _box((3,)),
        "eef_quat": _box((4,), -1.0, 1.0),
        "gripper_opening": _box((1,), 0.0, 1.0),
        "joint_pos": _box((7,)),
        "object_poses": _box((n_objects, 7)),
        "knob_angle": _box((1,)),
        "actor_points": _box((_N_ACTOR_POINTS, 3)),
        "patient_points": _box((_N_ENTITY_POINTS, 3)),
        "target_points": _box((_N_ENTITY_POINTS, 3)),
        **{key: spaces.Box(0, 255, (*size, 3), dtype=np.uint8) for key in RGB_KEYS},
        "depth": _box(size, 0.0, np.inf, np.float32),
        "cam_extrinsics": _box((4, 4)),
        "cam_intrinsics": _box((3, 3)),
    }
    wanted = (STATE_KEYS - {"object_names"}) | frozenset(keys)
    unknown = wanted - shapes.keys()
    if unknown:
        raise CoManiValueError(f"observation keys {sorted(unknown)} have no fixed-shape gymnasium "
                               f"space; choose from {sorted(shapes)}")
    return spaces.Dict({key: shapes[key] for key in sorted(wanted)})


#: Absolute TCP position (m, world), axis-angle orientation (rad), gripper command (+1 closes).
ACTION_SPACE = spaces.Box(
    low=np.array([-2.0] * 3 + [-np.pi] * 3 + [-1.0]),
    high=np.array([2.0] * 3 + [np.pi] * 3 + [1.0]),
    dtype=np.float64,
)
assert ACTION_SPACE.shape == (ACTION_DIM,)


class _AgentDeclarations:
    """What the episode loop reads of its policy: the agent's observation keys, and no
    ``set_seed`` (the agent is not a CoMani policy object)."""

    def __init__(self, keys: frozenset[str]) -> None:
        self.observation_keys = keys


class CoManiGymEnv(gymnasium.Env):
    """One CoMani task (atomic or a sequence) behind gymnasium's ``Env`` interface.

    The episode is the evaluator's own loop (:func:`comani.evaluation.rollout.play_episode`),
    driven by the agent: each ``step(action)`` answers the loop's policy call with a one-action
    chunk, so goal holding, ES switching, the budget and the judgement are the benchmark's.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, suite: str, paper_index: int, *, observation_keys: Iterable[str] = (),
                 image_size: int = 128, max_steps: int | None = None,
                 render_mode: str | None = None) -> None:
        from comani.evaluation.rollout import step_budget

        self.task = get_task(Suite.parse(suite), PaperIndex(Suite.parse(suite), paper_index))
        if render_mode not in (None, "rgb_array"):
            raise CoManiValueError(f"render_mode {render_mode!r} is not supported; use 'rgb_array'")
        self.render_mode = render_mode
        self.image_size = int(image_size)
        self._keys = frozenset(observation_keys) - STATE_KEYS
        self._budget = int(max_steps or step_budget(self.task))
        self._env: Any = None  # built on first reset: compiling the scene takes seconds
        from comani.sim.model_index import POSED_ENTITIES

        self.observation_space = observation_space(self._keys, len(POSED_ENTITIES),
                                                   self.image_size)
        self.action_space = ACTION_SPACE
        self._episode: Any = None  # the running play_episode generator
        self._index = 0
        self.init_index = 0

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None,
              options: Mapping[str, Any] | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        super().reset(seed=seed)
        from comani.evaluation.rollout import play_episode

        env = self._sim()
        n_scenes = len(env.scene_set)
        options = dict(options or {})
        init_index = options.get("init_index")
        if init_index is None:
            init_index = int(self.np_random.integers(n_scenes))
        if not 0 <= int(init_index) < n_scenes:
            raise CoManiValueError(f"init_index {init_index} is outside 0..{n_scenes - 1} "
                                   f"({self.task.suite.title} has {n_scenes} initial scenes)")
        self.init_index = int(init_index)
        self._close_episode()
        # a gym agent gets the state too (its observation space; LeRobot's environment_state):
        # this env records nothing, so nothing is marked (``comani evaluate`` marks runs)
        self._episode = play_episode(env, _AgentDeclarations(self._keys | STATE_KEYS), self.task,
                                     self.init_index, max_steps=self._budget)
        self._index = -1
        kind, value = self._advance(next(self._episode))
        assert kind == "obs", "an episode asks for an action before it can end"
        return self._obs(value), self._info(subtask_switched=True)

    def step(self, action: np.ndarray
             ) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        if self._episode is None:
            raise RuntimeError("the episode has ended: call reset() before step()")
        act = np.asarray(action, dtype=float)
        if act.shape != (ACTION_DIM,):
            raise CoManiValueError(f"an action is {ACTION_DIM} numbers (TCP position, axis-angle "
                                   f"orientation, gripper), got shape {act.shape}")
        index_before = self._index
        kind, value = self._send({"actions": act[None]})
        switched = self._index != index_before
        if kind == "obs":
            return self._obs(value), 0.0, False, False, self._info(subtask_switched=switched)
        result = value  # the episode ended: the loop's own judgement
        self._episode = None
        terminated = bool(result.switches) and result.switches[-1].cause == "goal"
        info = self._info(subtask_switched=switched) | self._judgement(result)
        obs = self._env.observe(self._keys | STATE_KEYS)
        return self._obs(obs), float(info["success"]), terminated, not terminated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array" or self._env is None:
            return None
        return self._env.render(self.image_size, self.image_size)

    def close(self) -> None:
        self._close_episode()
        if self._env is not None:
            self._env.close()
            self._env = None

    # ------------------------------------------------------------------ internals
    def _sim(self) -> Any:
        if self._env is None:
            from comani.sim.env import make_env

            self._env = make_env(self.task.suite, image_size=self.image_size)
        return self._env

    def _send(self, answer: Any) -> tuple[str, Any]:
        """Answer the pending ``infer`` and run on (see :meth:`_advance`)."""
        try:
            return self._advance(self._episode.send(answer))
        except StopIteration as stop:
            return "result", stop.value

    def _advance(self, call: Any) -> tuple[str, Any]:
        """Run the episode to its next ``infer`` (``("obs", observation)``) or its end
        (``("result", EpisodeResult)``); a ``reset`` call on the way is the next subtask."""
        while call.method != "infer":
            if call.method == "reset":
                self._index += 1
            try:
                call = self._episode.send(None)
            except StopIteration as stop:
                return "result", stop.value
        return "obs", call.args[0]

    def _close_episode(self) -> None:
        if self._episode is not None:
            self._episode.close()
            self._episode = None

    def _judgement(self, result: Any) -> dict[str, Any]:
        """SR and ACSR exactly as the evaluator computes them (it is the evaluator's result)."""
        return {"success": bool(result.success), "acsr": bool(result.acsr),
                "reason": result.reason, "ordered_prefix": result.ordered_prefix,
                "verdicts": [r.verdict.to_dict() for r in result.subtasks]}

    def _obs(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        return {key: np.asarray(obs[key], dtype=space.dtype)
                for key, space in self.observation_space.spaces.items()}

    def _info(self, *, subtask_switched: bool) -> dict[str, Any]:
        subtask: Subtask = self.task.subtasks[self._index]
        from comani.sim.model_index import POSED_ENTITIES

        return {"instruction": subtask.instruction, "subtask": subtask,
                "subtask_index": self._index, "subtask_switched": subtask_switched,
                "task": self.task.label, "init_index": self.init_index,
                "object_names": [e.value for e in POSED_ENTITIES]}


def register_envs() -> list[str]:
    """Register every CoMani task with gymnasium (idempotent); return the ids."""
    ids = []
    for suite in Suite:
        for task in suite_tasks(suite):
            name = env_id(task)
            if name not in gymnasium.registry:
                gymnasium.register(
                    id=name, entry_point="comani.gym:CoManiGymEnv",
                    kwargs={"suite": suite.value, "paper_index": task.paper_index.value},
                    disable_env_checker=True,  # the time limit and checks are the benchmark's
                )
            ids.append(name)
    return ids


register_envs()
