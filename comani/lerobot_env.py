"""CoMani tasks in the observation format LeRobot's evaluation loop reads.

``lerobot-eval`` steps a gymnasium vector env and reads ``agent_pos`` (→ ``observation.state``),
``environment_state`` (→ ``observation.environment_state``) and ``pixels`` (→
``observation.image``) from each observation, the instruction from the env's
``task_description``, and ``info["is_success"]`` when an episode ends. This wrapper gives a
:class:`comani.gym.CoManiGymEnv` exactly that shape; the ``lerobot_env_comani`` plugin
(``plugins/lerobot_env_comani``) registers it with LeRobot as ``--env.type=comani``.

``agent_pos`` is the state of ``comani dataset export-lerobot`` (TCP position, TCP quaternion
wxyz, gripper opening), so a policy trained on an export runs here unchanged.
``environment_state`` is the privileged object state (every posed entity's pos + wxyz quaternion,
then the knob angle). ``is_success`` is the suite's headline metric: SR on CoMani-Mod and -Seq,
ACSR (goal *and* instructed action) on CoMani-Act.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from comani.errors import CoManiValueError
from comani.gym import CoManiGymEnv
from comani.tasks.registry import suite_tasks
from comani.tasks.vocabulary import Suite

NAMESPACE = "comani_lerobot"
OBS_TYPES = ("state", "pixels_agent_pos")
STATE_DIM = 8


def env_state_dim() -> int:
    """Every posed entity's pose (7 numbers) and the knob angle."""
    from comani.sim.model_index import POSED_ENTITIES

    return 7 * len(POSED_ENTITIES) + 1


def lerobot_env_id(suite: Suite | str, paper_index: int) -> str:
    return f"{NAMESPACE}/{Suite.parse(suite).value.capitalize()}-{paper_index}-v0"


class LeRobotCoManiEnv(gymnasium.Wrapper):
    """One CoMani task with LeRobot's observation keys, ``task_description`` and
    ``info["is_success"]``."""

    def __init__(self, suite: str, paper_index: int, *, obs_type: str = "pixels_agent_pos",
                 image_size: int = 128, max_steps: int | None = None) -> None:
        if obs_type not in OBS_TYPES:
            raise CoManiValueError(
                f"obs_type {obs_type!r} is unknown; choose {' or '.join(OBS_TYPES)}"
            )
        keys = ("rgb",) if obs_type == "pixels_agent_pos" else ()
        super().__init__(CoManiGymEnv(suite, paper_index, observation_keys=keys,
                                      image_size=image_size, max_steps=max_steps))
        self.obs_type = obs_type
        inner = self.env.observation_space
        n_env_state = env_state_dim()
        observation = {
            "agent_pos": spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32),
            "environment_state": spaces.Box(-np.inf, np.inf, (n_env_state,), np.float32),
        }
        if "rgb" in inner.spaces:
            observation["pixels"] = inner["rgb"]
        self.observation_space = spaces.Dict(observation)
        suite_enum = Suite.parse(suite)
        self._success_key = "acsr" if suite_enum is Suite.ACT else "success"
        self._instruction = ""

    @property
    def task_description(self) -> str:
        """The active (sub)task's instruction (LeRobot passes it to language-conditioned
        policies as ``task``)."""
        return self._instruction

    @property
    def task(self) -> str:
        return self._instruction

    def _convert(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = {
            "agent_pos": np.concatenate([obs["eef_pos"], obs["eef_quat"],
                                         obs["gripper_opening"]]).astype(np.float32),
            "environment_state": np.concatenate([obs["object_poses"].reshape(-1),
                                                 obs["knob_angle"]]).astype(np.float32),
        }
        if "pixels" in self.observation_space.spaces:
            out["pixels"] = obs["rgb"]
        return out

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._instruction = info["instruction"]
        return self._convert(obs), info | {"is_success": False}

    def step(self, action: np.ndarray
             ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._instruction = info["instruction"]
        info = dict(info)
        info["is_success"] = bool(info.get(self._success_key, False))
        return self._convert(obs), reward, terminated, truncated, info


def register_lerobot_envs() -> list[str]:
    """Register ``comani_lerobot/<Suite>-<k>-v0`` for every task (idempotent)."""
    ids = []
    for suite in Suite:
        for task in suite_tasks(suite):
            name = lerobot_env_id(suite, task.paper_index.value)
            if name not in gymnasium.registry:
                gymnasium.register(
                    id=name, entry_point="comani.lerobot_env:LeRobotCoManiEnv",
                    kwargs={"suite": suite.value, "paper_index": task.paper_index.value},
                    disable_env_checker=True)
            ids.append(name)
    return ids


register_lerobot_envs()
