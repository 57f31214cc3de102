"""The CoMani simulation: build, matched resets, determinism, control, state and contacts."""

from __future__ import annotations

import numpy as np
import pytest

from comani.protocol import STATE_KEYS
from comani.sim.rotations import matrix_to_rotvec
from comani.sim.state import TABLE, WorldState
from comani.tasks import SCENE_OBJECTS, Entity, suite_tasks

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def env():
    from comani.sim.testing import shared_env

    return shared_env("mod")


def hold_action(env, offset=(0.0, 0.0, 0.0), grip=-1.0) -> np.ndarray:
    pos, rot = env.tcp_pose()
    return np.concatenate([pos + np.asarray(offset), matrix_to_rotvec(rot), [grip]])


def test_scene_builds_headless_with_all_six_objects(env):
    assert set(SCENE_OBJECTS) <= set(env.geometry)
    image = env.render(64, 48)
    assert image.shape == (48, 64, 3) and image.dtype == np.uint8
    assert image.std() > 5  # not a blank frame


def test_state_k_is_the_same_scene_for_every_task_of_the_suite(env):
    first, other = suite_tasks("mod")[0], suite_tasks("mod")[-1]
    for k in (0, 7):
        env.reset(first, k)
        state_a = env.get_state()
        env.reset(other, k)
        np.testing.assert_array_equal(state_a, env.get_state())
    env.reset(first, 0)
    zero = env.get_state()
    env.reset(first, 1)
    assert not np.allclose(zero, env.get_state())  # different k, different scene


def test_reset_loads_the_stored_poses(env):
    task = suite_tasks("mod")[0]
    env.reset(task, 3)
    stored = env.scene_set.state(3)
    world = env.world_state()
    for entity in SCENE_OBJECTS:
        np.testing.assert_allclose(world.poses[entity].pos, stored.poses[entity].pos, atol=1e-9)


def test_reset_and_steps_are_deterministic(env):
    task = suite_tasks("mod")[2]

    def run() -> np.ndarray:
        env.reset(task, 5)
        action = hold_action(env, (0.05, -0.03, -0.1), grip=1.0)
        for _ in range(5):
            env.step(action)
        return env.get_state()

    np.testing.assert_array_equal(run(), run())


def test_absolute_action_moves_the_tcp_to_the_target(env):
    env.reset(suite_tasks("mod")[0], 0)
    start, _ = env.tcp_pose()
    action = hold_action(env, (0.08, -0.06, -0.10))
    target = action[:3]
    env.step(action)
    after_one, _ = env.tcp_pose()
    assert np.linalg.norm(after_one - target) < np.linalg.norm(start - target)
    for _ in range(30):
        env.step(action)
    reached, _ = env.tcp_pose()
    assert np.linalg.norm(reached - target) < 0.01


def test_absolute_orientation_is_in_the_public_tcp_frame(env):
    """Sending the observed eef pose back as the action must hold the arm still."""
    obs = env.reset(suite_tasks("mod")[0], 0)
    from comani.sim.rotations import quat_to_rotvec

    action = np.concatenate([obs["eef_pos"], quat_to_rotvec(obs["eef_quat"]), [-1.0]])
    for _ in range(10):
        obs, _ = env.step(action)
    np.testing.assert_allclose(obs["eef_pos"], action[:3], atol=2e-3)
    assert abs(abs(float(np.dot(obs["eef_quat"], env.reset(suite_tasks("mod")[0], 0)["eef_quat"])))
               - 1.0) < 1e-4


def test_delta_control_moves_along_the_commanded_direction(env):
    env.reset(suite_tasks("mod")[0], 0)
    start, _ = env.tcp_pose()
    env.control = env.controller.control = "delta"
    try:
        for _ in range(5):
            env.step(np.array([0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0]))  # right = -y
    finally:
        env.control = env.controller.control = "absolute"
    moved = env.tcp_pose()[0] - start
    # "achieved" goal updates (robosuite's): each step aims 5 cm beyond where the TCP is
    assert moved[1] < -0.03 and abs(moved[0]) < 0.3 * abs(moved[1])


def test_gripper_closes_with_plus_one(env):
    env.reset(suite_tasks("mod")[0], 0)
    assert env.gripper_opening() > 0.075
    action = hold_action(env, grip=1.0)
    for _ in range(12):
        _, info = env.step(action)
    assert info["world"].gripper_opening < 0.005


def test_get_and_set_state_replay_exactly(env):
    env.reset(suite_tasks("mod")[0], 2)
    action = hold_action(env, (0.02, 0.0, -0.05))
    env.step(action)
    saved = env.get_state()
    for _ in range(3):
        env.step(action)
    expected = env.get_state()
    env.set_state(saved)
    np.testing.assert_array_equal(env.get_state(), saved)
    for _ in range(3):
        env.step(action)
    np.testing.assert_allclose(env.get_state(), expected, atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        env.set_state(saved[:-1])


def test_observation_has_proprio_and_only_what_is_asked(env):
    env.set_observation_keys(())
    obs = env.reset(suite_tasks("mod")[0], 0)
    assert set(obs) >= STATE_KEYS and "rgb" not in obs
    assert obs["joint_pos"].shape == (7,) and obs["eef_quat"].shape == (4,)
    assert obs["object_poses"].shape == (len(obs["object_names"]), 7)
    env.set_observation_keys({"rgb", *STATE_KEYS})
    try:
        obs, info = env.step(hold_action(env))
        assert obs["rgb"].shape == (128, 128, 3)
        assert isinstance(info["world"], WorldState)
    finally:
        env.set_observation_keys(())
    with pytest.raises(ValueError, match="unknown observation keys"):
        env.set_observation_keys({"rgbd"})


def test_the_image_policies_cameras_are_observations_of_their_own(env):
    """``front_rgb`` / ``wrist_rgb``: the front and wrist cameras' images (what ACT and
    Diffusion Policy see), beside the reference camera's ``rgb``."""
    from comani.protocol import VIEW_RGB_KEYS

    env.reset(suite_tasks("mod")[0], 0)
    obs = env.observe({"rgb", *VIEW_RGB_KEYS})
    for key, view in VIEW_RGB_KEYS.items():
        assert obs[key].shape == (128, 128, 3) and obs[key].dtype == np.uint8
        np.testing.assert_array_equal(obs[key], env.cameras.render(frozenset({"rgb"}),
                                                                   camera=view).rgb)
        assert not np.array_equal(obs[key], obs["rgb"])
    assert not np.array_equal(obs["front_rgb"], obs["wrist_rgb"])
    # drawn in one pass with the views' depth for the points: the same images
    together = env.observe({*VIEW_RGB_KEYS, "scene_points", "patient_points"})
    for key in VIEW_RGB_KEYS:
        np.testing.assert_array_equal(together[key], obs[key])


def test_contacts_and_world_state_round_trip(env):
    env.reset(suite_tasks("mod")[0], 0)
    world = env.world_state()
    for entity in SCENE_OBJECTS:
        assert world.touching(entity, TABLE), entity
    assert not any("gripper" in pair for pair in world.contacts)
    again = WorldState.from_dict(world.to_dict())
    assert again.contacts == world.contacts
    np.testing.assert_allclose(again.poses[Entity.BOWL].pos, world.poses[Entity.BOWL].pos)


def test_geometry_boxes_are_plausible(env):
    cabinet = env.geometry[Entity.WOODEN_CABINET]
    assert 0.18 < 2 * cabinet.half_extents[2] < 0.26  # the cabinet is ~0.22 m tall
    for entity, box in env.geometry.items():
        assert np.all(box.half_extents > 0.003), entity


def test_the_packaged_geometry_is_the_simulators(env):
    """comani/data/geometry.json judges recorded states without the simulator: it must be the
    boxes the evaluator judged with (``python -m comani.sim.geometry_data`` rewrites it)."""
    from comani.sim.geometry_data import load_geometry

    packaged = load_geometry()
    assert set(packaged) == set(env.geometry)
    for entity, box in env.geometry.items():
        np.testing.assert_allclose(packaged[entity].center, box.center, atol=1e-12)
        np.testing.assert_allclose(packaged[entity].half_extents, box.half_extents, atol=1e-12)


def test_reset_refuses_a_task_of_another_suite(env):
    with pytest.raises(ValueError, match="make_env"):
        env.reset(suite_tasks("act")[0], 0)
    with pytest.raises(IndexError, match="initial states"):
        env.reset(suite_tasks("mod")[0], 10_000)


def test_model_xml_recompiles_to_the_same_model(env):
    import mujoco

    model = mujoco.MjModel.from_xml_string(env.model_xml())
    assert (model.nq, model.nv, model.ngeom) == (env.model.nq, env.model.nv, env.model.ngeom)


def _sim_cli():
    import typer

    from cli.sim import register

    app = typer.Typer()
    register(app)
    return app


@pytest.mark.sim
def test_render_command_writes_a_png_with_points(tmp_path):
    from typer.testing import CliRunner

    out = tmp_path / "frame.png"
    result = CliRunner().invoke(
        _sim_cli(), ["render", "--suite", "mod", "--task", "code:1", "--init", "2",
                     "--out", str(out), "--size", "64", "--points"])
    assert result.exit_code == 0, result.output
    assert "paper 0, code:1" in result.output  # code:1 is paper task 0
    import cv2

    image = cv2.imread(str(out))
    assert image.shape == (64, 64, 3)
