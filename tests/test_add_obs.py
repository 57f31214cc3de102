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
