"""``comani dataset add-obs``: images and scene points rendered afterwards from stored states."""

from __future__ import annotations

import numpy as np
import pytest

from comani.datagen.hdf5 import Dataset, DatasetWriter, Demo
from comani.tasks import PaperIndex, Suite, get_task
from tests.test_hdf5 import make_demo


def _env_states(count: int) -> tuple[np.ndarray, str]:
    """``count`` copies of a reset state of the Mod scene, and its model XML."""
    from comani.sim.env import make_env

    with make_env("mod", image_size=32) as env:
        env.reset(get_task(Suite.MOD, PaperIndex(Suite.MOD, 0)), 0)
        return np.stack([env.get_state()] * count), env.model_xml()


@pytest.mark.sim
def test_add_obs_renders_keys_keeps_the_rest_and_subsets_per_task(tmp_path):
    pytest.importorskip("mujoco")
    from comani.datagen.observations import add_observations

    states, xml = _env_states(3)
    src = tmp_path / "mod.hdf5"
    env_args = {"env_name": "CoMani-mod", "type": 1,
                "env_kwargs": {"suite": "mod", "control": "absolute", "image_size": 32}}
    demos = []
    for seed, task in ((0, 0), (1, 0), (2, 4)):
        base = make_demo(task_index=task, length=3, seed=seed)
        demos.append(Demo(actions=base.actions, states=states, obs=base.obs, meta=base.meta,
                          model_file=xml))
    with DatasetWriter(src, env_args=env_args, suite="mod", scene_set_version="t") as writer:
        for i, demo in enumerate(demos):
            writer.add(demo, valid=i == 2)

    out = tmp_path / "mod-rgb.hdf5"
    report = add_observations(src, out, ["rgb", "scene_points"], per_task=1)
    assert report.demos == 2 and report.steps == 6
    with Dataset(out) as ds, Dataset(src) as original:
        assert ds.check() == []
        assert ds.mask("valid") == ["demo_1"]  # the third source demo, renumbered
        first = ds.demo("demo_0")
        assert first.obs["rgb"].shape == (3, 32, 32, 3) and first.obs["rgb"].dtype == np.uint8
        assert first.obs["rgb"].std() > 5  # a real rendered scene, not a blank frame
        points = first.obs["scene_points"]
        assert points.ndim == 3 and points.shape[0] == 3 and np.isfinite(points).all()
        kept = original.demo("demo_0")
        np.testing.assert_array_equal(first.obs["patient_points"], kept.obs["patient_points"])
        np.testing.assert_array_equal(first.actions, kept.actions)
        assert ds.meta["obs_added"]["keys"] == ["rgb", "scene_points"]


def test_add_obs_refuses_unknown_keys_and_overwriting_its_input(tmp_path):
    from comani.datagen.observations import add_observations

    with pytest.raises(ValueError, match="rgb, depth, scene_points"):
        add_observations(tmp_path / "a.hdf5", tmp_path / "b.hdf5", ["normals"])
    with pytest.raises(ValueError, match="is the input file"):
        add_observations(tmp_path / "a.hdf5", tmp_path / "a.hdf5", ["rgb"])


@pytest.mark.sim
def test_add_obs_point_mode_track_writes_tracks_at_the_evaluator_cadence(tmp_path):
    """``--point-mode track``: the entity points of an unmoved scene are the same surface points
    at every frame of one cadence phase (frames 0, 10, 20), freshly drawn per phase, and the
    copy says it holds tracks."""
    pytest.importorskip("mujoco")
    from comani.datagen.observations import add_observations, dataset_point_mode

    states, xml = _env_states(21)
    src = tmp_path / "mod.hdf5"
    env_args = {"env_name": "CoMani-mod", "type": 1,
                "env_kwargs": {"suite": "mod", "control": "absolute", "image_size": 32}}
    base = make_demo(task_index=0, length=21, seed=0)
    with DatasetWriter(src, env_args=env_args, suite="mod", scene_set_version="t") as writer:
        writer.add(Demo(actions=base.actions, states=states, obs=base.obs, meta=base.meta,
                        model_file=xml))
    out = tmp_path / "mod-tracks.hdf5"
    report = add_observations(src, out, [], point_mode="track")
    assert set(report.keys) == {"patient_points", "target_points"}
    assert dataset_point_mode(src) == "sample" and dataset_point_mode(out) == "track"
    with Dataset(out) as ds:
        assert ds.check() == []
        points = ds.demo("demo_0").obs["patient_points"]
        np.testing.assert_array_equal(points[10], points[0])
        np.testing.assert_array_equal(points[20], points[0])
        assert not np.array_equal(points[1], points[0])  # another phase, its own draw
        assert len(np.unique(points[0], axis=0)) > 16  # drawn on the surface (32 px images)
        assert ds.meta["obs_added"]["keys"] == ["patient_points", "target_points"]


def test_add_obs_refuses_an_unknown_point_mode(tmp_path):
    from comani.datagen.observations import add_observations

    with pytest.raises(ValueError, match="--point-mode 'tracks': choose one of sample, track"):
        add_observations(tmp_path / "a.hdf5", tmp_path / "b.hdf5", [], point_mode="tracks")


def _varied_states(count: int, image_size: int = 32) -> tuple[np.ndarray, str]:
    """``count`` different Mod states (arm joints and the first object moved from a reset),
    and the model XML: rendering needs no physically reached state."""
    from comani.sim.env import make_env

    rng = np.random.default_rng(7)
    with make_env("mod", image_size=image_size) as env:
        env.reset(get_task(Suite.MOD, PaperIndex(Suite.MOD, 0)), 0)
        base = env.get_state()
        arm = 1 + env.index.arm_qpos
        free = 1 + next(iter(env.index.free_qpos.values()))
        states = []
        for _ in range(count):
            state = base.copy()
            state[arm] += rng.normal(0.0, 0.25, len(arm))
            state[free : free + 2] += rng.uniform(-0.05, 0.05, 2)
            states.append(state)
        return np.stack(states), env.model_xml()


def _source(path, states, xml, demos: int = 1, image_size: int = 32):
    env_args = {"env_name": "CoMani-mod", "type": 1,
                "env_kwargs": {"suite": "mod", "control": "absolute", "image_size": image_size}}
    with DatasetWriter(path, env_args=env_args, suite="mod", scene_set_version="t") as writer:
        for seed in range(demos):
            base = make_demo(task_index=seed % 2, length=len(states), seed=seed)
            writer.add(Demo(actions=base.actions, states=states[::1 if seed % 2 == 0 else -1],
                            obs=base.obs, meta=base.meta, model_file=xml))
    return path


KEYS = ("rgb", "front_rgb", "wrist_rgb", "depth", "scene_points")


@pytest.mark.sim
def test_add_obs_arrays_equal_what_the_evaluators_observe_gives(tmp_path):
    """Each added array is ``env.observe``'s for that state at step t of an episode whose
    perception is seeded with the demo's seed (the reference path, ``fewest_draws=False``,
    is that call itself), although add-obs draws less."""
    pytest.importorskip("mujoco")
    from comani.datagen.observations import add_observations
    from comani.sim.env import make_env

    states, xml = _varied_states(4)
    src = _source(tmp_path / "mod.hdf5", states, xml)
    out = add_observations(src, tmp_path / "fast.hdf5", KEYS).out
    with Dataset(out) as ds:
        demo = ds.demo("demo_0")
        added = {k: demo.obs[k] for k in KEYS}
        task = demo.meta["paper_index"], int(demo.meta["seed"])
    with make_env("mod", image_size=32) as env:
        env.set_subtask(get_task(Suite.MOD, PaperIndex(Suite.MOD, task[0])).subtasks[0])
        env.perception.reset()
        env.perception.rng = np.random.default_rng(task[1])
        for t, state in enumerate(states):
            env.set_state(state)
            env.step_count = t
            expected = env.observe(KEYS)
            for key in KEYS:
                want = np.asarray(expected[key])
                want = want if key.endswith("rgb") else want.astype(np.float32)
                np.testing.assert_array_equal(added[key][t], want, err_msg=f"{key} at {t}")
    assert len({added["scene_points"][t].tobytes() for t in range(4)}) == 4  # per-step draws


@pytest.mark.sim
def test_fewest_draws_depth_falls_back_when_a_transparent_geom_is_in_front():
    """Depth read from the RGB draw misses a transparent geom in front of the scene (it writes
    no depth there); ``fewest_draws`` must notice and give the evaluator's depth anyway."""
    pytest.importorskip("mujoco")
    import mujoco

    from comani.sim.camera import rgb_and_depth_buffer
    from comani.sim.env import make_env

    images = frozenset({"rgb", "depth"})
    with make_env("mod", image_size=32) as env:
        env.reset(get_task(Suite.MOD, PaperIndex(Suite.MOD, 0)), 0)
        normal = env.cameras.render(images)
        fast = env.cameras.render(images, fewest_draws=True)
        np.testing.assert_array_equal(fast.rgb, normal.rgb)
        np.testing.assert_array_equal(fast.depth, normal.depth)
        # a half-transparent target marker half-way along the camera's optical axis
        camera = normal.camera
        marker = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_GEOM, "left_eef_target_box")
        assert env.model.geom_rgba[marker, 3] < 1
        body = env.model.geom_bodyid[marker]
        centre = camera.camera_to_world(np.array([[0.0, 0.0, 0.5]]))[0]
        env.data.mocap_pos[env.model.body_mocapid[body]] = centre - (
            env.data.geom_xpos[marker] - env.data.xpos[body])
        mujoco.mj_forward(env.model, env.data)
        normal = env.cameras.render(images)
        fast = env.cameras.render(images, fewest_draws=True)
        renderer = env.cameras.renderer()
        _, ordinary_depth = rgb_and_depth_buffer(renderer)
        ordinary_depth[ordinary_depth >= 0.999 * env.model.stat.extent
                       * env.model.vis.map.zfar] = np.inf
        assert not np.array_equal(ordinary_depth, normal.depth)  # the shortcut is wrong here
        np.testing.assert_array_equal(fast.rgb, normal.rgb)
        np.testing.assert_array_equal(fast.depth, normal.depth)


@pytest.mark.sim
def test_add_obs_workers_write_the_single_process_copy(tmp_path):
    pytest.importorskip("mujoco")
    from comani.datagen.observations import add_observations

    states, xml = _varied_states(3)
    src = _source(tmp_path / "mod.hdf5", states, xml, demos=3)
    one = add_observations(src, tmp_path / "one.hdf5", ["rgb", "scene_points"]).out
    two = add_observations(src, tmp_path / "two.hdf5", ["rgb", "scene_points"], workers=2).out
    with Dataset(one) as a, Dataset(two) as b:
        assert a.names == b.names == ["demo_0", "demo_1", "demo_2"]
        for name in a.names:
            first, second = a.demo(name), b.demo(name)
            assert first.meta == second.meta
            np.testing.assert_array_equal(first.states, second.states)
            for key in first.obs:
                np.testing.assert_array_equal(first.obs[key], second.obs[key], err_msg=key)


def test_add_obs_refuses_zero_workers(tmp_path):
    from comani.datagen.observations import add_observations

    with pytest.raises(ValueError, match="--workers 0: use 1 or more processes"):
        add_observations(tmp_path / "a.hdf5", tmp_path / "b.hdf5", ["rgb"], workers=0)


@pytest.mark.sim
def test_add_obs_re_perceives_tracks_as_the_source_was_perceived(tmp_path, monkeypatch):
    """A file generated with ``--perception`` gets its tracks from that same perception."""
    pytest.importorskip("mujoco")
    from comani.datagen import observations
    from comani.datagen.simgen import perception_provenance

    states, xml = _env_states(3)
    src = tmp_path / "mod.hdf5"
    env_args = {"env_name": "CoMani-mod", "type": 1,
                "env_kwargs": {"suite": "mod", "control": "absolute", "image_size": 32},
                "perception": perception_provenance("refresh:share=0.5", points_every=5)}
    base = make_demo(task_index=0, length=3, seed=0)
    with DatasetWriter(src, env_args=env_args, suite="mod", scene_set_version="t") as writer:
        writer.add(Demo(actions=base.actions, states=states, obs=base.obs, meta=base.meta,
                        model_file=xml))
    built = []
    make_env = observations.RenderJob.make_env

    def spy(job, dataset):
        env = make_env(job, dataset)
        built.append(env.perception)
        return env

    monkeypatch.setattr(observations.RenderJob, "make_env", spy)
    out = tmp_path / "mod-tracks.hdf5"
    observations.add_observations(src, out, [], point_mode="track")
    assert [p.refresh_share for p in built] == [0.5] and built[0].mode == "track"
    assert observations.recorded_perception(out)["spec"] == "refresh:share=0.5"
    # the source's points were carried between every 5th step; the tracks are perceived anew
    assert observations.recorded_perception(src)["perceived_every"] == 5
    assert "perceived_every" not in observations.recorded_perception(out)
