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


class _EmptyCameras:
    """A frame source whose every camera sees only background (no simulator needed)."""

    camera = CameraModel(np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]]), np.eye(4), 64, 64)

    def __init__(self):
        self.renders = []

    def render(self, images, width=None, height=None, camera="comani_shoulder", *,
               mesh_tolerance=0.0):
        from comani.sim.camera import RenderedFrame

        self.renders.append((camera, frozenset(images)))
        frame = RenderedFrame(self.camera)
        if images & {"depth", "segmentation"}:
            frame.depth = np.full((64, 64), np.inf)
            frame.segmentation = np.zeros((64, 64), dtype=np.int32)
        return frame


def test_perception_is_a_function_of_frames_world_state_geometry_and_subtask():
    """No env: unseen entities get points on their boxes at the state's poses, the actor is the
    keypoints of the state's TCP, and the same inputs give the same points."""
    from comani.sim.gripper_keypoints import gripper_keypoints
    from comani.sim.state import EntityGeometry, Pose, WorldState
    from comani.tasks import SCENE_OBJECTS

    subtask = suite_tasks("mod")[4].subtasks[0]  # cream cheese on the plate
    poses = {e: Pose(np.array([0.1 * i, -0.05 * i, 0.85]), np.array([1.0, 0.0, 0.0, 0.0]))
             for i, e in enumerate(SCENE_OBJECTS)}
    geometry = {e: EntityGeometry(np.zeros(3), np.full(3, 0.02)) for e in SCENE_OBJECTS}
    eef = Pose(np.array([0.0, 0.1, 1.0]), np.array([0.0, 1.0, 0.0, 0.0]))
    world = WorldState(step=7, poses=poses, knob_angle=0.0, eef=eef, gripper_opening=0.05)
    keys = frozenset({"actor_points", "patient_points", "target_points"})

    def perceive():
        perception = Perception(rng=np.random.default_rng(4))
        return perception, perception.observe(_EmptyCameras(), world, geometry, subtask, keys)

    perception, obs = perceive()
    np.testing.assert_allclose(obs["actor_points"], gripper_keypoints(
        eef.pos, quat_to_matrix(eef.quat), 0.05))  # identity extrinsics: camera = world
    for key, entity in (("patient_points", subtask.patient), ("target_points", subtask.target)):
        offsets = obs[key] - poses[entity].pos
        assert obs[key].shape == (32, 3) and np.all(np.abs(offsets) <= 0.02 + 1e-12)
        assert perception.status[entity.value] == "box (0 px)"
    again = perceive()[1]
    for key in keys:
        np.testing.assert_array_equal(again[key], obs[key])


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
    assert env.perception.status[task.subtasks[0].patient.value].startswith("seen")


@pytest.mark.sim
def test_actor_points_are_the_gripper_keypoints_in_the_camera_frame(env):
    from comani.sim.gripper_keypoints import gripper_keypoints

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


class Blindfold(NoisyOracleLocator):
    """The oracle, except that it sees at most ``visible`` pixels of each entity."""

    visible: int | None = None

    def locate(self, entity, frame):
        mask = super().locate(entity, frame)
        if self.visible is not None:
            keep = np.flatnonzero(mask.reshape(-1))[: self.visible]
            mask = np.zeros_like(mask)
            mask.reshape(-1)[keep] = True
        return mask


def _move_entity(env, entity, shift, yaw=0.0):
    """Translate ``entity`` by ``shift`` (m) and turn it by ``yaw`` (rad) about world z."""
    import mujoco

    from comani.sim.rotations import matrix_to_quat

    address = env.index.free_qpos[entity]
    qpos = env.data.qpos[address: address + 7]
    c, s = np.cos(yaw), np.sin(yaw)
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    qpos[:3] += shift
    qpos[3:] = matrix_to_quat(turn @ quat_to_matrix(qpos[3:]))
    mujoco.mj_forward(env.model, env.data)


def _world(obs, key):
    to_world = obs["cam_extrinsics"]
    return obs[key] @ to_world[:3, :3].T + to_world[:3, 3]


def _rigidly_moved(env, entity, before_world, pose_before):
    pose = env.entity_pose(entity)
    r0, r1 = quat_to_matrix(pose_before.quat), quat_to_matrix(pose.quat)
    return (before_world - pose_before.pos) @ r0 @ r1.T + pose.pos


POINTS_AND_FRAME = frozenset({"patient_points", "cam_extrinsics"})


def _perceive(perception, env, keys):
    """A stand-alone perception's observation of the env's current state and subtask."""
    return perception.observe(env.cameras, env.world_state(), env.geometry, env.subtask, keys)


def test_points_are_drawn_without_replacement():
    from comani.sim.perception import draw_without_replacement

    rng = np.random.default_rng(0)
    assert len(set(draw_without_replacement(100, 32, rng))) == 32
    few = draw_without_replacement(20, 32, rng)
    assert len(set(few)) == 20 and np.bincount(few).max() == 2


def test_spread_sampling_covers_the_surface_not_the_densest_view():
    from comani.sim.perception import farthest_point_sample

    rng = np.random.default_rng(0)
    close_up = rng.normal(0.0, 0.002, (2000, 3))  # many pixels of one corner (a wrist view)
    angles = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    far = np.stack([0.05 * np.cos(angles), 0.05 * np.sin(angles), np.zeros(12)], axis=1)
    points = np.concatenate([close_up, far])
    chosen = farthest_point_sample(points, 32, rng)
    assert len(set(chosen)) == 32
    assert set(range(2000, 2012)) <= set(chosen)  # every far point before the cluster fills in
    few = farthest_point_sample(points[:20], 32, rng)
    assert len(set(few)) == 20


def test_area_sampling_weighs_surface_not_pixels():
    from comani.sim.perception import AREA_VOXEL, area_sample

    rng = np.random.default_rng(0)
    close_up = rng.uniform(0.0, 0.8 * AREA_VOXEL, (2000, 3))  # 2000 pixels in one voxel
    spread = (np.arange(1, 32)[:, None] * np.array([[3 * AREA_VOXEL, 0.0, 0.0]])) + 1e-4
    points = np.concatenate([close_up, spread])
    chosen = area_sample(points, 32, rng)
    assert len(set(chosen)) == 32
    assert (chosen < 2000).sum() == 1  # the dense voxel counts once, like any other
    few_cubes = area_sample(close_up[:40], 32, rng)  # one cube: the other pixels fill in
    assert len(set(few_cubes)) == 32


def test_area_sampling_groups_points_by_cube_exactly_as_rows_would():
    """The cubes are grouped by one integer each (for speed); every stored point depends on
    that grouping, so it must pick what grouping the (x, y, z) rows picks, draw for draw."""
    from comani.sim.perception import AREA_VOXEL, area_sample

    def by_rows(points, size, rng):
        order = rng.permutation(len(points))
        cells = np.floor(points[order] / AREA_VOXEL).astype(np.int64)
        _, first = np.unique(cells, axis=0, return_index=True)
        representatives = order[np.sort(first)]
        if len(representatives) >= size:
            return representatives[:size]
        others = np.setdiff1d(order, representatives, assume_unique=True)
        chosen = np.concatenate([representatives, others[: size - len(representatives)]])
        return chosen[np.resize(rng.permutation(len(chosen)), size)]

    source = np.random.default_rng(3)
    for count in (1, 20, 33, 600, 5000):
        points = source.normal((0.2, -0.4, 0.9), 0.04, (count, 3))  # negative cells too
        for seed in range(10):
            np.testing.assert_array_equal(area_sample(points, 32, np.random.default_rng(seed)),
                                          by_rows(points, 32, np.random.default_rng(seed)))


@pytest.mark.sim
def test_a_hidden_entity_keeps_its_last_well_seen_points_moving_with_it(env):
    locator = Blindfold(erode_px=0)
    perception = Perception(locator=locator, views=("shoulder",), rng=np.random.default_rng(0))
    env.reset(suite_tasks("mod")[0], 0)  # the bowl
    bowl = Entity.BOWL
    seen = _perceive(perception, env, POINTS_AND_FRAME)
    assert perception.status[bowl.value].startswith("seen")
    assert len(np.unique(seen["patient_points"], axis=0)) == 32
    pose_before = env.entity_pose(bowl)
    locator.visible = 15  # fewer than MIN_VISIBLE_PIXELS: never sampled from
    _move_entity(env, bowl, np.array([0.05, -0.03, 0.10]), yaw=0.5)
    hidden = _perceive(perception, env, POINTS_AND_FRAME)
    assert perception.status[bowl.value].startswith("tracked")
    expected = _rigidly_moved(env, bowl, _world(seen, "patient_points"), pose_before)
    np.testing.assert_allclose(_world(hidden, "patient_points"), expected, atol=1e-9)
    locator.visible = None  # visible again: a fresh, well-seen set
    again = _perceive(perception, env, POINTS_AND_FRAME)
    assert perception.status[bowl.value].startswith("seen")
    assert not np.allclose(again["patient_points"], hidden["patient_points"])
    assert _inside_box(env, bowl, _world(again, "patient_points"), margin=0.015).mean() > 0.9
    perception.reset()  # never well seen in this episode: sampled on the collision box
    locator.visible = 15
    boxed = _perceive(perception, env, POINTS_AND_FRAME)["patient_points"]
    assert perception.status[bowl.value].startswith("box") and boxed.shape == (32, 3)
    env.reset(suite_tasks("mod")[0], 0)


@pytest.mark.sim
def test_refresh_share_keeps_the_fuller_set_while_most_of_the_entity_is_hidden(env):
    locator = Blindfold(erode_px=0)
    perception = Perception(locator=locator, views=("shoulder",), refresh_share=0.5,
                            rng=np.random.default_rng(0))
    env.reset(suite_tasks("mod")[0], 0)  # the bowl
    bowl = Entity.BOWL
    full = _perceive(perception, env, POINTS_AND_FRAME)
    best = int(perception.status[bowl.value].split("(")[1].split()[0])
    assert best > 80
    pose_before = env.entity_pose(bowl)
    _move_entity(env, bowl, np.array([0.03, 0.02, 0.05]), yaw=0.3)
    locator.visible = best // 3  # well above 16 px, below half its best: not redrawn
    partial = _perceive(perception, env, POINTS_AND_FRAME)
    assert perception.status[bowl.value].startswith("tracked")
    expected = _rigidly_moved(env, bowl, _world(full, "patient_points"), pose_before)
    np.testing.assert_allclose(_world(partial, "patient_points"), expected, atol=1e-9)
    locator.visible = best * 2 // 3  # over half: a fresh draw from what is seen
    _perceive(perception, env, POINTS_AND_FRAME)
    assert perception.status[bowl.value] == f"seen ({best * 2 // 3} px)"
    plain = Perception(locator=locator, views=("shoulder",), rng=np.random.default_rng(0))
    locator.visible = None
    _perceive(plain, env, POINTS_AND_FRAME)
    locator.visible = best // 3  # the default (share 0): redrawn from any 16+ pixels
    _perceive(plain, env, POINTS_AND_FRAME)
    assert plain.status[bowl.value].startswith("seen")
    with pytest.raises(ValueError, match="refresh_share"):
        Perception(refresh_share=1.5)
    env.reset(suite_tasks("mod")[0], 0)


@pytest.mark.sim
def test_few_visible_pixels_still_give_distinct_points(env):
    locator = Blindfold(erode_px=0)
    locator.visible = 20
    perception = Perception(locator=locator, views=("shoulder",), rng=np.random.default_rng(0))
    env.reset(suite_tasks("mod")[0], 0)
    points = _perceive(perception, env, POINTS_AND_FRAME)["patient_points"]
    assert perception.status[Entity.BOWL.value] == "seen (20 px)"
    assert len(np.unique(points, axis=0)) == 20  # every visible pixel, none thrice


@pytest.mark.sim
def test_track_mode_keeps_the_same_surface_points_and_marks_occlusion(env):
    locator = Blindfold(erode_px=0)
    perception = Perception(locator=locator, mode="track", rng=np.random.default_rng(0))
    env.reset(suite_tasks("mod")[0], 0)
    bowl = Entity.BOWL
    first = _perceive(perception, env, POINTS_AND_FRAME)
    assert perception.visibility[bowl.value].mean() > 0.8  # drawn on what is seen
    assert perception.status[bowl.value].startswith("track")
    env.step_count += 10  # unmoved: identical points (new draws would differ)
    np.testing.assert_array_equal(_perceive(perception, env, POINTS_AND_FRAME)["patient_points"],
                                  first["patient_points"])
    pose_before = env.entity_pose(bowl)
    _move_entity(env, bowl, np.array([-0.04, 0.02, 0.0]), yaw=-0.7)
    locator.visible = 0  # occluded: still tracked, all marked hidden
    moved = _perceive(perception, env, POINTS_AND_FRAME)
    expected = _rigidly_moved(env, bowl, _world(first, "patient_points"), pose_before)
    np.testing.assert_allclose(_world(moved, "patient_points"), expected, atol=1e-9)
    assert not perception.visibility[bowl.value].any()
    assert perception.status[bowl.value] == "track (0/32 visible)"
    env.reset(suite_tasks("mod")[0], 0)


@pytest.mark.sim
def test_track_mode_marks_the_points_another_object_hides(env):
    """The real oracle, a real occluder: the cream cheese set between the camera and the bowl
    hides some of the bowl's tracked points; they stay where they were and are marked hidden,
    exactly those whose pixel now shows the cheese."""
    from comani.sim.model_index import OWNER_ID
    from comani.sim.robosuite_model import DEFAULT_CAMERA

    perception = Perception(mode="track", views=("shoulder",), rng=np.random.default_rng(0))
    env.reset(suite_tasks("mod")[0], 0)
    bowl, cheese = Entity.BOWL, Entity.CREAM_CHEESE
    first = _perceive(perception, env, POINTS_AND_FRAME)
    assert perception.visibility[bowl.value].all()
    camera_pos = first["cam_extrinsics"][:3, 3]
    bowl_pos = env.entity_pose(bowl).pos
    _move_entity(env, cheese, bowl_pos + 0.3 * (camera_pos - bowl_pos)
                 - env.entity_pose(cheese).pos)
    env.step_count += 10
    hidden_by_cheese = _perceive(perception, env, POINTS_AND_FRAME)
    np.testing.assert_array_equal(hidden_by_cheese["patient_points"], first["patient_points"])
    seen = perception.visibility[bowl.value]
    assert 0 < seen.sum() < len(seen), perception.status
    frame = env.cameras.render(frozenset({"segmentation"}), camera=DEFAULT_CAMERA)
    uv = frame.camera.project(first["patient_points"])
    owners = frame.segmentation[np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)]
    assert np.all(owners[~seen] == OWNER_ID[cheese.value])
    assert np.all(owners[seen] == OWNER_ID[bowl.value])
    env.reset(suite_tasks("mod")[0], 0)


@pytest.mark.sim
@pytest.mark.parametrize("views", [("front",), ("wrist",), ("shoulder", "front", "wrist")])
def test_other_views_give_points_on_the_object_in_the_reference_frame(env, views):
    task = suite_tasks("mod")[4]  # cream cheese on the plate
    env.reset(task, 0)
    perception = Perception(views=views, rng=np.random.default_rng(0))
    obs = _perceive(perception, env, frozenset({"patient_points", "target_points",
                                                "cam_extrinsics"}))
    np.testing.assert_allclose(obs["cam_extrinsics"], env.cameras.camera_model().extrinsics)
    for key, entity in (("patient_points", task.subtasks[0].patient),
                        ("target_points", task.subtasks[0].target)):
        status = perception.status[entity.value]
        if status.startswith("seen"):
            inside = _inside_box(env, entity, _world(obs, key), margin=0.015)
            assert inside.mean() > 0.9, (views, entity, inside.mean())


@pytest.mark.sim
def test_points_at_a_state_do_not_depend_on_earlier_observations(env):
    """Per-step draws: the same state and step give the same points at any cadence."""
    task = suite_tasks("mod")[0]
    env.reset(task, 2)
    env.step_count = 30
    direct = env.observe({"patient_points"})["patient_points"]
    env.reset(task, 2)
    for step in (0, 10, 20, 30):
        env.step_count = step
        later = env.observe({"patient_points"})["patient_points"]
    np.testing.assert_array_equal(direct, later)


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
def test_scene_points_are_fused_from_the_perception_views(env):
    """DP3's cloud comes from the views the entity points come from (front + wrist), in the
    reference frame: it holds surfaces the reference camera cannot see, which a cloud of the
    reference view alone never does."""
    from comani.sim.perception import perception_from_spec
    from comani.sim.perception_spec import parse_perception

    def hidden_from_the_reference(spec: str) -> float:
        env.set_perception(perception_from_spec(parse_perception(spec)))
        try:
            env.reset(suite_tasks("mod")[0], 0)
            obs = env.observe({"scene_points", "depth", "cam_intrinsics"})
        finally:
            env.set_perception(perception_from_spec(parse_perception(None)))
        points, depth, k = obs["scene_points"], obs["depth"], obs["cam_intrinsics"]
        u = np.round(k[0, 0] * points[:, 0] / points[:, 2] + k[0, 2]).astype(int)
        v = np.round(k[1, 1] * points[:, 1] / points[:, 2] + k[1, 2]).astype(int)
        h, w = depth.shape
        seen = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        behind = np.zeros(len(points), bool)
        behind[seen] = points[seen, 2] > depth[v[seen], u[seen]] + 0.02
        return float(np.mean(behind | ~seen))

    assert hidden_from_the_reference("shoulder") < 0.03  # pixel rounding at edges
    assert hidden_from_the_reference("oracle") > 0.1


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

    from comani.sim.gripper_keypoints import gripper_keypoints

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
    from comani.sim.robosuite_model import DEFAULT_CAMERA

    env.reset(suite_tasks("mod")[0], 0)
    renderer = env.cameras.renderer(96, 96)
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


class _RecordingPolicy:
    """The scripted expert, asking for entity points and keeping what each call was given."""

    perceived = frozenset({"actor_points", "patient_points", "target_points", "cam_extrinsics"})
    observation_keys = perceived | {"object_poses", "object_names"}  # its expert's

    def __init__(self, env):
        from comani.experts import make_policy

        self.env, self.expert, self.calls, self.statuses = env, make_policy(), {}, []
        self.queue = []

    def reset(self, instruction, graph):
        self.expert.reset(instruction, graph)
        self.queue = []

    def infer(self, obs):
        self.calls[self.env.step_count] = {k: np.array(obs[k]) for k in self.perceived}
        self.statuses.append(dict(self.env.perception.status))
        while len(self.queue) < 10:  # GraphPoint's cadence: always a 10-action chunk
            self.queue.extend(self.expert.infer(obs)["actions"])
        chunk, self.queue = self.queue[:10], self.queue[10:]
        return {"actions": np.stack(chunk)}


class _StateRecorder:
    """A rollout recorder that keeps the MuJoCo state of every step."""

    def __init__(self, env):
        self.env, self.states = env, {}

    def log_step(self, step, obs, world, policy_out):
        self.states.setdefault(step, self.env.get_state())

    def close(self):
        pass


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize("point_mode", ["sample", "track"])
def test_datasets_are_perceived_exactly_as_the_evaluator_perceives(env, point_mode):
    """The same states through the dataset path give the evaluator's observations at its calls
    (here through the descent onto the cream cheese, where the arm hides it), in either point
    mode: ``track`` is how a policy declaring ``point_mode = "track"`` is evaluated and how
    ``add-obs --point-mode track`` perceives its training data."""
    from comani.datagen.observations import perceive_states
    from comani.evaluation.rollout import run_episode

    task, init = suite_tasks("mod")[4], 3
    policy, recorder = _RecordingPolicy(env), _StateRecorder(env)
    # the shoulder view alone: the arm hides the cheese in the descent, so tracks are used
    run_episode(env, policy, task, init, max_steps=120, recorder=recorder, perception="shoulder",
                point_mode=point_mode)
    assert env.perception.mode == point_mode
    plain = _RecordingPolicy(env)  # without a recorder: the same calls, the same points
    run_episode(env, plain, task, init, max_steps=120, perception="shoulder",
                point_mode=point_mode)
    assert plain.calls.keys() == policy.calls.keys() and len(policy.calls) >= 10
    states = [recorder.states[t] for t in range(max(recorder.states) + 1)]
    env.set_subtask(task.subtasks[0])
    dataset = perceive_states(env, states, sorted(policy.perceived),
                              perception_seed=[env.seed, init])
    cheese = [status["cream_cheese"] for status in policy.statuses]
    if point_mode == "sample":
        kinds = [status.split()[0] for status in cheese]
        assert "seen" in kinds and "tracked" in kinds, cheese
    else:  # one set of surface points, some of them hidden by the arm in the descent
        assert all(status.startswith("track (") for status in cheese), cheese
        visible = [int(status.split("(")[1].split("/")[0]) for status in cheese]
        assert max(visible) >= 24 and min(visible) < max(visible), cheese
    for step, seen in policy.calls.items():
        for key, value in seen.items():
            np.testing.assert_array_equal(plain.calls[step][key], value, err_msg=key)
            np.testing.assert_array_equal(dataset[key][step], value, err_msg=f"{key} @ {step}")
    env.set_perception(Perception())
    env.reset(task, 0)


# ------------------------------------------------------------------------------------------
# --perception SPEC and comani sweep (no simulator: the runner's fakes)
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("text, name", [
    ("oracle", "oracle"), (None, "oracle"), ("noisy:erode=2", "noisy:erode=2"),
    ("noisy:erode=1,dropout=0.2,jitter=0.005", "noisy:erode=1,dropout=0.2,jitter=0.005"),
    ("noisy:jitter=0.005,erode=1,dropout=0.2", "noisy:erode=1,dropout=0.2,jitter=0.005"),
    ("delay:steps=5", "delay:steps=5"), ("front", "front"), ("front+wrist", "front+wrist"),
    ("refresh:share=0.50", "refresh:share=0.5"), ("decimate:mm=1.0", "decimate:mm=1"),
    ("noisy:erode=2  front", "front noisy:erode=2"),
    ("decimate:mm=1 refresh:share=0.5", "refresh:share=0.5 decimate:mm=1"),
])
def test_perception_specs_parse_to_one_canonical_name(text, name):
    from comani.sim.perception_spec import parse_perception

    assert parse_perception(text).name == name


@pytest.mark.parametrize("text", ["noisy", "noisy:erode=x", "noisy:blur=2", "blurry:erode=1",
                                  "delay:steps=0", "delay:steps=30", "fisheye", "front+",
                                  "noisy:dropout=1.5", "refresh:share=0", "refresh:share=1.5",
                                  "refresh:steps=2", "decimate:mm=0", "decimate:mm=20",
                                  "decimate:share=1", "front wrist", "oracle front",
                                  "noisy:erode=1 noisy:dropout=0.1", "front noisy:erode=x"])
def test_bad_perception_specs_name_the_valid_forms(text):
    from comani.sim.perception_spec import PerceptionSpecError, parse_perception

    with pytest.raises(PerceptionSpecError, match="valid forms: oracle, noisy:erode=2"):
        parse_perception(text)


def test_a_bad_clause_of_a_composed_spec_is_named_with_the_whole_spec():
    from comani.sim.perception_spec import PerceptionSpecError, parse_perception

    with pytest.raises(PerceptionSpecError, match=r"'front noisy:erode=x': erode='x'"):
        parse_perception("front noisy:erode=x")
    with pytest.raises(PerceptionSpecError, match=r"fused with '\+' \(front\+wrist\)"):
        parse_perception("front wrist")


def test_a_spec_builds_the_perception_it_names():
    from comani.sim.perception import perception_from_spec
    from comani.sim.perception_spec import parse_perception

    def build(text):
        return perception_from_spec(parse_perception(text))

    perception = build("noisy:erode=1,dropout=0.2,jitter=0.005")
    assert perception.locator.erode_px == 1
    assert perception.noise == PointNoise(dropout=0.2, jitter_std=0.005)
    assert build("delay:steps=5").delay_steps == 5
    assert build("front+wrist").views == ("front", "wrist")
    assert build("refresh:share=0.5").refresh_share == 0.5
    assert build("oracle").refresh_share == 0.0
    assert build("decimate:mm=1").mesh_tolerance == pytest.approx(0.001)
    both = build("front noisy:erode=2 refresh:share=0.5 decimate:mm=1")
    assert both.views == ("front",) and both.locator.erode_px == 2
    assert both.refresh_share == 0.5 and both.mesh_tolerance == pytest.approx(0.001)
    assert build("oracle").mesh_tolerance == 0.0


def test_evaluate_rejects_a_bad_perception_spec_in_one_line(capsys, tmp_path):
    from cli.main import main

    code = main(["evaluate", "--policy", "scripted", "--suite", "mod", "--perception",
                 "noisy:erode=x", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "--perception 'noisy:erode=x'" in err and "valid forms" in err
    assert not (tmp_path / "run").exists()


def test_generate_rejects_a_bad_perception_spec_in_one_line(capsys, tmp_path):
    from cli.main import main

    out = tmp_path / "mod.hdf5"
    for spec in ("decimate:mm=-1", "front delay:steps=5"):
        code = main(["generate", "--suite", "mod", "--perception", spec, "--out", str(out)])
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1 and "--perception" in err
        assert list(tmp_path.iterdir()) == []
    assert "drop the delay clause" in err


def _episode_hurt_by_corruption(env, policy, task, init_index, *, perception=None, **kwargs):
    """The fake rollout, failing every other initial state under a corrupted perception."""
    from comani.evaluation import fakes

    result = fakes.run_episode(env, policy, task, init_index, **kwargs)
    if perception is not None and init_index % 2 == 0:
        result["success"] = result["acsr"] = False
    return result


def test_sweep_runs_every_setting_on_the_same_states_and_compares_with_clean(tmp_path):
    import json

    from comani.evaluation import fakes
    from comani.evaluation.records import EPISODES_FILE, RunConflictError, read_episodes
    from comani.evaluation.runner import evaluate
    from comani.evaluation.sweep import run_slug, sweep

    common = dict(tasks="0", trials=8, env_factory=fakes.make_env,
                  episode_fn=_episode_hurt_by_corruption, progress=False)
    policy = "comani.evaluation.fakes:make_policy"
    rows = sweep(policy, "mod", ["noisy:erode=2", "delay:steps=5"], tmp_path, **common)
    settings = ["oracle", "noisy:erode=2", "delay:steps=5"]  # clean added first
    assert [r.setting for r in rows if r.metric == "sr"] == settings
    states = set()
    for setting in settings:
        records = read_episodes(tmp_path / run_slug(setting) / EPISODES_FILE)
        assert {r["config"]["perception"] for r in records} == {setting}
        states.add(tuple(sorted((r["init_index"], r["seed"]) for r in records)))
    assert len(states) == 1  # the same initial states and seeds under every setting
    clean = next(r for r in rows if r.setting == "oracle" and r.metric == "sr")
    eroded = next(r for r in rows if r.setting == "noisy:erode=2" and r.metric == "sr")
    assert clean.p_value is None and eroded.p_value is not None
    assert eroded.only_this == 0 and eroded.only_clean == clean.successes - eroded.successes
    assert eroded.low <= eroded.rate <= eroded.high
    assert (tmp_path / "sweep.png").stat().st_size > 0
    assert len(json.loads((tmp_path / "sweep.json").read_text())) == 6
    with pytest.raises(RunConflictError, match="perception"):  # part of the run's identity
        evaluate(policy, "mod", out_dir=tmp_path / run_slug("oracle"), perception="front",
                 **common)


@pytest.mark.sim
def test_delayed_points_are_those_of_the_state_steps_before_the_call(env):
    from comani.datagen.observations import perceive_states
    from comani.evaluation.rollout import run_episode

    task, init = suite_tasks("mod")[4], 1
    policy, recorder = _RecordingPolicy(env), _StateRecorder(env)
    run_episode(env, policy, task, init, max_steps=30, recorder=recorder,
                perception="delay:steps=5")
    states = [recorder.states[t] for t in range(max(recorder.states) + 1)]
    env.set_perception(Perception())
    env.set_subtask(task.subtasks[0])
    fresh = perceive_states(env, states, ["patient_points"], perception_seed=[env.seed, init])
    calls = sorted(policy.calls)
    assert calls == [0, 10, 20]
    np.testing.assert_array_equal(policy.calls[0]["patient_points"], fresh["patient_points"][0])
    for step in calls[1:]:
        seen = policy.calls[step]["patient_points"]
        np.testing.assert_array_equal(seen, fresh["patient_points"][step - 5])
        assert not np.array_equal(seen, fresh["patient_points"][step])
    env.reset(task, 0)


def test_datasets_record_the_perception_that_made_their_points():
    from comani.datagen.simgen import env_args
    from comani.sim.perception import DEFAULT_VIEWS, PERCEPTION_VERSION
    from comani.tasks import Suite

    recorded = env_args(Suite.MOD, 128)["perception"]
    assert recorded["version"] == PERCEPTION_VERSION >= 2 and recorded["spec"] == "oracle"
    assert recorded["views"] == list(DEFAULT_VIEWS) and recorded["min_visible_pixels"] == 16
    chosen = env_args(Suite.MOD, 128, "decimate:mm=1 front")["perception"]
    assert chosen["spec"] == "front decimate:mm=1" and chosen["views"] == ["front"]


def test_dataset_info_says_how_the_points_were_perceived():
    from cli.datagen import perception_line
    from comani.datagen.simgen import env_args
    from comani.sim.perception import DEFAULT_VIEWS, PERCEPTION_VERSION
    from comani.tasks import Suite

    recorded = env_args(Suite.MOD, 128, "refresh:share=0.5")["perception"]
    assert perception_line(recorded) == (f"perception: v{PERCEPTION_VERSION} "
                                         f"'refresh:share=0.5' (views {'+'.join(DEFAULT_VIEWS)})")
    assert perception_line({**recorded, "point_mode": "track"}).endswith(", points as track)")
    assert "not recorded" in perception_line({})


@pytest.mark.sim
def test_generation_perceives_with_the_setting_it_records():
    """``comani generate --perception``: the factory's env perceives as its files say."""
    pytest.importorskip("mujoco")
    from comani.datagen.simgen import MimicGenFactory

    factory = MimicGenFactory("mod", "/nonexistent-parts", perception="refresh:share=0.5")
    try:
        assert factory.env.perception.refresh_share == 0.5
        assert factory.env_args()["perception"]["spec"] == "refresh:share=0.5"
    finally:
        factory.close()
    default = MimicGenFactory("mod", "/nonexistent-parts")
    try:
        assert default.env.perception.refresh_share == 0.0
        assert default.env_args()["perception"]["spec"] == "oracle"
    finally:
        default.close()


def test_expert_phases_come_from_the_gripper_commands():
    from comani.sim.perception_report import phases_of

    actions = np.zeros((12, 7))
    actions[:, 6] = -1
    actions[4:9, 6] = 1
    assert phases_of(actions) == (4, 9)
    actions[:, 6] = -1
    assert phases_of(actions) == (None, None)


@pytest.mark.sim
def test_perception_report_covers_phases_targets_and_the_arm_hiding_things(env):
    from comani.sim.perception_report import PHASES, build_report

    task = suite_tasks("mod")[4]  # cream cheese on the plate
    report = build_report(env, [task], scenes=2, settings=["shoulder", "front+wrist"],
                          reset_scenes=2)
    rows = report.rows()
    assert {r["phase"] for r in rows} == set(PHASES)
    assert {r["setting"] for r in rows} == {"shoulder", "front+wrist"}
    shoulder = {(r["role"], r["phase"]): r for r in rows if r["setting"] == "shoulder"}
    assert shoulder[("patient", "carry")]["visible"] < 0.9  # the arm hides the carried cheese
    assert all(r["distinct_min"] >= 16 for r in rows)
    summary = {s["setting"]: s for s in report.summary()}
    assert summary["front+wrist"]["grasp_std_mm"] is not None
    assert summary["front+wrist"]["truth_std_mm"] < 5  # the expert grasps the cheese alike
    assert set(summary["shoulder"]["by_patient_mm"]) == {"cream_cheese"}
    assert report.to_dict()["targets"] == {"grasp_std_mm": 5.0, "min_distinct": 16}
    env.reset(task, 0)


@pytest.mark.sim
def test_perception_report_in_track_mode_measures_the_persistent_points(env):
    from comani.sim.perception_report import build_report

    task = suite_tasks("mod")[4]  # cream cheese on the plate
    report = build_report(env, [task], scenes=1, settings=["front+wrist"], reset_scenes=1,
                          point_mode="track")
    rows = report.rows()
    assert report.to_dict()["point_mode"] == "track"
    assert all(r["track"] == 1.0 and r["seen"] == 0.0 for r in rows)  # never re-drawn
    assert all(r["distinct_min"] >= 16 for r in rows)
    env.reset(task, 0)


@pytest.mark.parametrize("args, message", [
    (["--cameras", "front+fisheye"], "unknown camera 'fisheye'"),
    (["--scenes", "0"], "--scenes must be at least 1"),
    (["--point-mode", "pinned"], "--point-mode 'pinned': choose one of sample, track"),
    (["--refresh-share", "2"], "--refresh-share 2.0: give a share in [0, 1]"),
])
def test_perception_report_rejects_bad_options_in_one_line(capsys, args, message):
    from cli.main import main

    code = main(["perception", "--suite", "mod", *args])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and message in err
