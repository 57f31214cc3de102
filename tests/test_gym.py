"""CoMani behind gymnasium: registration, spaces, the benchmark's judgement in ``info``."""

from __future__ import annotations

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from comani.gym import ACTION_SPACE, env_id, observation_space, register_envs  # noqa: E402
from comani.sim.rotations import quat_to_rotvec  # noqa: E402
from comani.tasks.registry import suite_tasks  # noqa: E402


def test_every_task_has_one_id():
    ids = register_envs()
    assert len(ids) == len(set(ids)) == 18 + 10 + 6
    assert "comani/Mod-0-v0" in ids and "comani/Act-9-v0" in ids and "comani/Seq-5-v0" in ids
    assert all(name in gymnasium.registry for name in ids)
    assert env_id(suite_tasks("act")[4]) == "comani/Act-4-v0"


def test_observation_space_holds_what_is_asked():
    space = observation_space({"patient_points", "rgb"}, n_objects=7, image_size=64)
    assert space["rgb"].shape == (64, 64, 3) and space["rgb"].dtype == np.uint8
    cameras = observation_space({"front_rgb", "wrist_rgb"}, n_objects=7, image_size=64)
    assert cameras["wrist_rgb"].shape == (64, 64, 3) and "rgb" not in cameras.spaces
    assert space["object_poses"].shape == (7, 7)
    assert "object_names" not in space.spaces and "target_points" not in space.spaces
    with pytest.raises(ValueError, match="scene_points"):
        observation_space({"scene_points"}, 7, 64)
    assert ACTION_SPACE.contains(np.zeros(7))


def _run_scripted(env, init_index: int):
    from comani.experts import make_policy

    policy = make_policy()
    obs, info = env.reset(options={"init_index": init_index})
    policy.reset(info["instruction"], info["subtask"])
    queue: list[np.ndarray] = []
    while True:
        if not queue:
            full = env.unwrapped._env.observe(policy.observation_keys)
            queue = list(policy.infer(full)["actions"])
        obs, reward, terminated, truncated, info = env.step(queue.pop(0))
        assert env.observation_space.contains(obs)
        if info["subtask_switched"]:
            policy.reset(info["instruction"], info["subtask"])
            queue = []
        if terminated or truncated:
            return reward, terminated, info


@pytest.mark.sim
def test_scripted_expert_reaches_acsr_success_through_gymnasium():
    env = gymnasium.make("comani/Act-4-v0")
    try:
        reward, terminated, info = _run_scripted(env, init_index=0)
    finally:
        env.close()
    assert terminated and reward == 1.0
    assert info["success"] and info["acsr"], info["reason"]
    assert info["verdicts"][0]["action"]["ok"]


@pytest.mark.sim
def test_idle_agent_is_truncated_and_judged_a_failure():
    env = gymnasium.make("comani/Mod-0-v0", max_steps=8)
    try:
        obs, info = env.reset(seed=3)
        assert 0 <= info["init_index"] < 50 and info["instruction"]
        hold = np.concatenate([obs["eef_pos"], quat_to_rotvec(obs["eef_quat"]), [-1.0]])
        for _ in range(8):
            obs, reward, terminated, truncated, info = env.step(hold)
        assert truncated and not terminated and reward == 0.0
        assert not info["success"] and not info["acsr"] and info["reason"]
        with pytest.raises(RuntimeError, match="reset"):
            env.step(hold)
        with pytest.raises(ValueError, match=r"outside 0\.\.49"):
            env.reset(options={"init_index": 50})
    finally:
        env.close()


@pytest.mark.sim
@pytest.mark.slow
def test_env_checker_and_vector_api():
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("comani/Mod-12-v0", max_steps=5)
    try:
        check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()
    vec = gymnasium.make_vec("comani/Mod-12-v0", num_envs=2, vectorization_mode="sync",
                             max_steps=3)
    try:
        obs, infos = vec.reset(seed=0, options={"init_index": 1})
        assert obs["eef_pos"].shape == (2, 3)
        assert list(infos["init_index"]) == [1, 1]
    finally:
        vec.close()


@pytest.mark.sim
def test_a_gym_episode_is_the_evaluators_episode():
    """The gym env drives the evaluator's own loop: the scripted expert's actions, fed one by
    one, give the verdicts that `run_episode` gives for the same initial state."""
    from comani.evaluation import run_episode
    from comani.experts import make_policy
    from comani.sim import make_env
    from comani.tasks import parse_task_ref
    from comani.tasks.vocabulary import Suite

    env = gymnasium.make("comani/Mod-4-v0")
    try:
        _, terminated, info = _run_scripted(env, init_index=2)
    finally:
        env.close()
    with make_env(Suite.MOD) as sim:
        result = run_episode(sim, make_policy(), parse_task_ref("4", Suite.MOD), 2)
    assert terminated and info["success"] == result.success
    assert info["verdicts"] == [r.verdict.to_dict() for r in result.subtasks]
