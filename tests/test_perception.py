"""Oracle perception: shapes, camera frame, points on the objects, occlusion, noise."""

from __future__ import annotations

import numpy as np
import pytest

from comani.sim.camera import CameraModel
from comani.sim.perception import NoisyOracleLocator, Perception, PointNoise
from comani.sim.rotations import matrix_to_rotvec, quat_to_matrix
from comani.tasks import Entity, suite_tasks

POINT_KEYS = frozenset({"actor_points", "patient_points", "target_points", "cam_extrinsics",
                        "cam_intrinsics"})


def test_back_projection_inverts_projection():
    camera = CameraModel(np.array([[100.0, 0, 64], [0, 100.0, 64], [0, 0, 1]]), np.eye(4), 128, 128)
    depth = np.full((128, 128), 2.0)
    pixels = np.array([[10, 20], [64, 64], [127, 0]])
    points = camera.back_project(depth, pixels)
    uv = camera.project(points)
    np.testing.assert_allclose(uv, pixels[:, ::-1] + 0.5)  # (col, row) pixel centres
    np.testing.assert_allclose(points[:, 2], 2.0)


def test_point_noise_keeps_shapes_and_changes_points():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(32, 3))
    same = PointNoise().apply(points, rng)
    np.testing.assert_array_equal(same, points)
    dropped = PointNoise(dropout=0.5).apply(points, rng)
    assert dropped.shape == (32, 3)
    assert len(np.unique(dropped, axis=0)) < 32  # dropped points are copies of kept ones
    jittered = PointNoise(jitter_std=0.01).apply(points, rng)
    assert 0.005 < np.abs(jittered - points).mean() < 0.02


@pytest.fixture(scope="module")
def env():
    from comani.sim.testing import shared_env

    return shared_env("mod")


def _inside_box(env, entity, world_points, margin):
    pose = env.entity_pose(entity)
    box = env.geometry[entity]
    local = (world_points - pose.pos) @ quat_to_matrix(pose.quat) - box.center
    return np.all(np.abs(local) <= box.half_extents + margin, axis=1)


@pytest.mark.sim
def test_points_have_protocol_shapes_and_lie_on_their_objects(env):
    task = suite_tasks("mod")[4]  # cream cheese on the plate
    obs = env.reset(task, 0)
    obs = env.observe(POINT_KEYS)
    assert obs["actor_points"].shape == (6, 3)
    assert obs["patient_points"].shape == (32, 3) and obs["target_points"].shape == (32, 3)
    to_world = obs["cam_extrinsics"]
    np.testing.assert_allclose(to_world[:3, :3] @ to_world[:3, :3].T, np.eye(3), atol=1e-9)
    for key, entity in (("patient_points", task.subtasks[0].patient),
                        ("target_points", task.subtasks[0].target)):
        cam = obs[key]
        assert np.all(cam[:, 2] > 0.3)  # in front of the camera (OpenCV: +z forward)
        world = cam @ to_world[:3, :3].T + to_world[:3, 3]
        inside = _inside_box(env, entity, world, margin=0.015)
        assert inside.mean() > 0.9, (entity, inside.mean())
    assert env.perception.status[task.subtasks[0].patient.value] == "seen"


@pytest.mark.sim
def test_actor_points_are_the_gripper_keypoints_in_the_camera_frame(env):
    from comani.sim.keypoints import gripper_keypoints

    env.reset(suite_tasks("mod")[0], 0)
    obs = env.observe(POINT_KEYS)
    to_world = obs["cam_extrinsics"]
    world = obs["actor_points"] @ to_world[:3, :3].T + to_world[:3, 3]
    pos, rot = env.tcp_pose()
    np.testing.assert_allclose(world, gripper_keypoints(pos, rot, env.gripper_opening()),
                               atol=1e-9)
    np.testing.assert_allclose(world[5], pos, atol=1e-9)  # keypoint 5 is the TCP


@pytest.mark.sim
def test_image_right_is_world_minus_y(env):
    env.reset(suite_tasks("mod")[0], 0)
    obs = env.observe({"cam_extrinsics", "cam_intrinsics"})
    camera = CameraModel(obs["cam_intrinsics"], obs["cam_extrinsics"], 128, 128)
    centre = np.array([[0.0, 0.0, 0.8]])
    right = centre + np.array([[0.0, -0.2, 0.0]])
    u_centre, u_right = camera.project(camera.world_to_camera(np.vstack([centre, right])))[:, 0]
    assert u_right > u_centre + 5


@pytest.mark.sim
def test_rotate_has_zero_target_points(env):
    task = next(t for t in suite_tasks("act") if t.subtasks[0].target is None)
    env.set_subtask(task.subtasks[0])
    obs = env.observe(POINT_KEYS)
    assert np.all(obs["target_points"] == 0) and obs["patient_points"].shape == (32, 3)
    env.reset(suite_tasks("mod")[0], 0)


@pytest.mark.sim
def test_occluded_entity_reuses_its_last_points(env):
    class Blindfold(NoisyOracleLocator):
        hidden = False

        def locate(self, entity, frame):
            mask = super().locate(entity, frame)
            return mask & False if self.hidden else mask

    locator = Blindfold(erode_px=0)
    perception = Perception(locator=locator, rng=np.random.default_rng(0))
    env.reset(suite_tasks("mod")[0], 0)
    perception.set_subtask(env.subtask)
    seen = perception.observe(env, frozenset({"patient_points"}))["patient_points"]
    locator.hidden = True
    reused = perception.observe(env, frozenset({"patient_points"}))["patient_points"]
    np.testing.assert_array_equal(seen, reused)
    assert perception.status[Entity.BOWL.value].startswith("reused")
    perception.reset()  # never seen in this episode: sampled on the collision box
    boxed = perception.observe(env, frozenset({"patient_points"}))["patient_points"]
    assert perception.status[Entity.BOWL.value] == "box" and boxed.shape == (32, 3)


@pytest.mark.sim
def test_scene_points_are_cropped_to_the_workspace(env):
    from comani.sim.perception import WORKSPACE_HIGH, WORKSPACE_LOW

    env.reset(suite_tasks("mod")[0], 0)
    obs = env.observe({"scene_points", "cam_extrinsics", "depth", "segmentation"})
    assert obs["scene_points"].shape == (1024, 3)
    assert obs["depth"].shape == (128, 128) and obs["segmentation"].shape == (128, 128)
    to_world = obs["cam_extrinsics"]
    world = obs["scene_points"] @ to_world[:3, :3].T + to_world[:3, 3]
    assert np.all(world >= WORKSPACE_LOW - 1e-6) and np.all(world <= WORKSPACE_HIGH + 1e-6)


@pytest.mark.sim
def test_points_are_reproducible_per_seed_and_initial_state(env):
    task = suite_tasks("mod")[0]
    env.reset(task, 1)
    first = env.observe({"patient_points"})["patient_points"]
    env.observe({"patient_points"})  # advance the sampler
    env.reset(task, 1)
    np.testing.assert_array_equal(env.observe({"patient_points"})["patient_points"], first)


@pytest.mark.sim
def test_keypoint_constants_match_the_panda_gripper(env):
    """Root = hand flange, finger bases = finger bodies, tips = pads (at any opening)."""
    import mujoco

    from comani.sim.keypoints import gripper_keypoints

    env.reset(suite_tasks("mod")[0], 0)
    pos, rot = env.tcp_pose()
    action = np.concatenate([pos, matrix_to_rotvec(rot), [1.0]])  # hold still, close
    model, data = env.model, env.data

    def body(name):
        return data.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)]

    def geom(name):
        return data.geom_xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)]

    for steps in (0, 3):  # open, then half closed
        for _ in range(steps):
            env.step(action)
        pos, rot = env.tcp_pose()
        keypoints = gripper_keypoints(pos, rot, env.gripper_opening())

        np.testing.assert_allclose(keypoints[0], body("robot0_right_hand"), atol=2e-3)
        left, right = geom("gripper0_right_finger1_pad_collision"), geom(
            "gripper0_right_finger2_pad_collision")
        assert np.linalg.norm(keypoints[3] - left) < 0.008  # the +y tip is finger 1's pad
        assert np.linalg.norm(keypoints[4] - right) < 0.008
        along = rot[:, 2]  # approach axis: finger bases sit 0.0446 m behind the TCP
        for index, name in ((1, "gripper0_right_leftfinger"), (2, "gripper0_right_rightfinger")):
            assert abs(float((keypoints[index] - body(name)) @ along)) < 2e-3


@pytest.mark.sim
def test_one_pass_depth_and_segmentation_match_mujocos_renderer(env):
    """Guards the single-render shortcut against changes in mujoco.Renderer."""
    from comani.sim.camera import depth_and_segmentation, visible_geoms_option
    from comani.sim.scene import DEFAULT_CAMERA

    env.reset(suite_tasks("mod")[0], 0)
    renderer = env.renderer(96, 96)
    renderer.update_scene(env.data, camera=DEFAULT_CAMERA, scene_option=visible_geoms_option())
    depth, geom_ids = depth_and_segmentation(renderer)
    renderer.enable_depth_rendering()
    expected_depth = renderer.render()
    renderer.enable_segmentation_rendering()
    expected_ids = renderer.render()[..., 0]
    renderer.disable_segmentation_rendering()
    np.testing.assert_allclose(depth, expected_depth, rtol=1e-6)
    np.testing.assert_array_equal(geom_ids, expected_ids)
    assert len(np.unique(geom_ids)) > 10  # many geoms visible, background included
