"""Large observations stored at every N-th step only (``comani dataset add-obs --every N``): the
stored rows are the every-step copy's, training windows are cut at those steps and equal the
every-step copy's windows there, and each reader that needs every step refuses or omits them."""

from __future__ import annotations

import numpy as np
import pytest

from comani.datagen.hdf5 import Dataset, DatasetError, Demo, check_demo
from policies.common.dataset import DatasetFormatError, WindowDataset
from tests.test_hdf5 import make_demo, write

EVERY = 2


def _pair(tmp_path, lengths=(9, 6)):
    """The same demos written twice: ``scene_points`` at every step, and at every 2nd."""
    full, thin = [], []
    for seed, length in enumerate(lengths):
        demo = make_demo(task_index=seed % 2, length=length, seed=seed)
        points = np.random.default_rng(seed).normal(size=(length, 64, 3)).astype(np.float32)
        full.append(Demo(actions=demo.actions, states=demo.states,
                         obs={**demo.obs, "scene_points": points}, meta=demo.meta,
                         model_file=demo.model_file))
        thin.append(Demo(actions=demo.actions, states=demo.states,
                         obs={**demo.obs, "scene_points": points[::EVERY]}, meta=demo.meta,
                         model_file=demo.model_file, obs_every={"scene_points": EVERY}))
    return write(tmp_path / "full.hdf5", full), write(tmp_path / "thin.hdf5", thin)


def _windows(path, lazy: bool, **kwargs) -> WindowDataset:
    options = {"n_obs": 2, "obs_stride": 4, "horizon": 3, **kwargs}
    return WindowDataset(path, obs_keys=("scene_points", "eef_pos"), split=None,
                         lazy_keys={"scene_points"} if lazy else (), **options)


def test_a_thinned_array_round_trips_with_its_spacing(tmp_path):
    full, thin = _pair(tmp_path)
    with Dataset(thin) as ds, Dataset(full) as every_step:
        assert ds.check() == []
        demo = ds.demo("demo_0")
        assert demo.obs_every == {"scene_points": EVERY} and len(demo.obs["scene_points"]) == 5
        np.testing.assert_array_equal(demo.obs["scene_points"],
                                      every_step.demo("demo_0").obs["scene_points"][::EVERY])
        assert every_step.demo("demo_0").obs_every == {}


@pytest.mark.parametrize("lazy", [False, True])
def test_windows_are_cut_at_the_stored_steps_and_equal_the_every_step_copys(tmp_path, lazy):
    full, thin = _pair(tmp_path)
    reference, windows = _windows(full, lazy), _windows(thin, lazy)
    assert len(reference) == 9 + 6 and len(windows) == 5 + 3
    assert windows.window_every == [EVERY, EVERY]
    for item in range(len(windows)):
        sample = windows[item]
        demo, t = (int(v) for v in sample["index"])
        assert t % EVERY == 0 and windows.item_of(demo, t) == item
        expected = reference[reference.item_of(demo, t)]
        for key in ("scene_points", "eef_pos"):
            np.testing.assert_array_equal(sample["obs"][key], expected["obs"][key])
        np.testing.assert_array_equal(sample["future"]["actions"], expected["future"]["actions"])
        np.testing.assert_array_equal(sample["obs_is_pad"], expected["obs_is_pad"])
    np.testing.assert_array_equal(windows.all_frames("scene_points"),
                                  np.concatenate([reference.demo_array(d, "scene_points")[::EVERY]
                                                  for d in range(2)]))
    with pytest.raises(IndexError, match="no window at step 3"):
        windows.item_of(0, 3)
    # other windows, so another fingerprint (a resume on the other copy is refused)
    assert windows.fingerprint() != reference.fingerprint()


@pytest.mark.parametrize("bad", [0, -2, 1.5, "2"])
def test_a_damaged_spacing_is_one_clear_error(tmp_path, bad):
    import h5py

    _, thin = _pair(tmp_path)
    with h5py.File(thin, "r+") as handle:
        handle["data/demo_0/obs/scene_points"].attrs["frame_every"] = bad
    with pytest.raises(DatasetError, match="not a step count >= 1; re-render it"):
        _windows(thin, lazy=True)
    with Dataset(thin) as ds, pytest.raises(DatasetError, match="frame_every"):
        ds.demo("demo_0")


def test_a_spacing_that_does_not_divide_obs_stride_is_refused_with_the_fix(tmp_path):
    _, thin = _pair(tmp_path)
    with pytest.raises(DatasetFormatError, match="stored every 2 steps, which does not divide "
                       "this policy's obs_stride 3; re-render with `comani dataset add-obs "
                       "--every` a divisor of 3"):
        _windows(thin, lazy=True, obs_stride=3)


def test_a_thinned_key_read_as_a_future_frame_is_refused(tmp_path):
    _, thin = _pair(tmp_path)
    with pytest.raises(DatasetFormatError, match="reads it as a future or subtask-start frame"):
        WindowDataset(thin, obs_keys=("eef_pos",), future_keys=("actions", "scene_points"),
                      split=None, n_obs=2, obs_stride=4)


def test_the_layout_check_counts_a_thinned_arrays_rows():
    demo = make_demo(length=5)
    demo.obs["scene_points"] = np.zeros((5, 8, 3), np.float32)
    demo.obs_every = {"scene_points": EVERY}
    with pytest.raises(DatasetError, match="obs/scene_points has 5 steps, expected 3"):
        check_demo(demo)
    demo.obs["scene_points"] = demo.obs["scene_points"][::EVERY]
    check_demo(demo)
    demo.obs_every = {"eef_pos": EVERY}  # the small arrays every reader needs stay every-step
    with pytest.raises(DatasetError, match="only the optional observations"):
        check_demo(demo)


def test_the_lerobot_export_leaves_a_thinned_key_out(tmp_path):
    pytest.importorskip("pyarrow.parquet")
    import json

    from comani.datagen.lerobot import export_lerobot

    full, thin = _pair(tmp_path)
    features = {}
    for name, path in (("full", full), ("thin", thin)):
        export_lerobot(path, tmp_path / f"{name}-lerobot")
        info = json.loads((tmp_path / f"{name}-lerobot" / "meta" / "info.json").read_text())
        features[name] = set(info["features"])
    assert "observation.scene_points" in features["full"]
    assert features["thin"] == features["full"] - {"observation.scene_points"}


def test_a_pack_refuses_thinned_inputs(tmp_path):
    from policies.common.pack import write_pack

    _, thin = _pair(tmp_path)
    with pytest.raises(ValueError, match="a pack holds every step"):
        write_pack([thin], tmp_path / "thin.pack.hdf5", split=None,
                   keys=("scene_points", "eef_pos"), text_encoder="fake")


def test_add_obs_refuses_a_bad_spacing(tmp_path):
    from comani.datagen.observations import add_observations

    with pytest.raises(ValueError, match="--every 0: give N >= 1"):
        add_observations(tmp_path / "a.hdf5", tmp_path / "b.hdf5", ["rgb"], every=0)
    with pytest.raises(ValueError, match="with --obs"):
        add_observations(tmp_path / "a.hdf5", tmp_path / "b.hdf5", [], point_mode="track",
                         every=2)


@pytest.mark.sim
def test_add_obs_every_n_renders_exactly_the_every_step_copys_rows(tmp_path):
    """The per-step draws (scene points) are keyed by the step, so skipping steps changes no
    stored frame; the copy records the spacing, and windows train on it."""
    pytest.importorskip("mujoco")
    from comani.datagen.observations import add_observations
    from tests.test_add_obs import _source, _varied_states

    states, xml = _varied_states(5)
    src = _source(tmp_path / "mod.hdf5", states, xml, demos=2)
    keys = ["front_rgb", "scene_points"]
    full = add_observations(src, tmp_path / "full.hdf5", keys).out
    thin = add_observations(src, tmp_path / "thin.hdf5", keys, every=EVERY).out
    with Dataset(full) as a, Dataset(thin) as b:
        assert b.check() == [] and b.meta["obs_added"]["every"] == EVERY
        for name in a.names:
            every_step, thinned = a.demo(name), b.demo(name)
            assert thinned.obs_every == dict.fromkeys(keys, EVERY)
            for key in keys:
                assert len(thinned.obs[key]) == 3
                np.testing.assert_array_equal(thinned.obs[key], every_step.obs[key][::EVERY],
                                              err_msg=key)
            np.testing.assert_array_equal(thinned.obs["eef_pos"], every_step.obs["eef_pos"])
    windows = WindowDataset(thin, obs_keys=keys, split=None, n_obs=2, obs_stride=2,
                            lazy_keys=set(keys))
    assert len(windows) == 6 and windows[1]["obs"]["front_rgb"].shape == (2, 32, 32, 3)
