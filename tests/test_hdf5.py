"""The dataset contract: robomimic HDF5 layout + CoMani metadata, written and read back exactly."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from comani.datagen.hdf5 import (
    DEMO_META_KEYS,
    REQUIRED_OBS,
    Dataset,
    DatasetError,
    DatasetWriter,
    Demo,
    DemoMeta,
    check_demo,
    demo_meta,
    progress_labels,
    summarize,
)
from comani.tasks import PaperIndex, Suite, get_task

STATE_DIM = 20


def make_demo(task_index: int = 3, length: int = 6, seed: int = 0, rgb: bool = False) -> Demo:
    """A small demo with every required key, random contents, for a CoMani-Mod task."""
    rng = np.random.default_rng(seed)
    task = get_task(Suite.MOD, PaperIndex(Suite.MOD, task_index))
    obs = {k: rng.normal(size=(length, *shape)).astype(np.float32)
           for k, shape in REQUIRED_OBS.items()}
    obs["progress"] = progress_labels(length)
    if rgb:
        obs["rgb"] = rng.integers(0, 255, (length, 8, 8, 3), dtype=np.uint8)
    meta = demo_meta(task, init_index=seed, source_demo="expert_0", subtask_boundaries=[0],
                     seed=seed)
    return Demo(actions=rng.normal(size=(length, 7)).astype(np.float32),
                states=rng.normal(size=(length, STATE_DIM)), obs=obs, meta=meta,
                model_file="<mujoco/>")


ENV_ARGS = {"env_name": "CoMani-mod", "type": 1, "env_kwargs": {"control": "absolute"}}


def write(path, demos, valid=()):
    with DatasetWriter(path, env_args=ENV_ARGS, suite="mod", scene_set_version="gen-test") as w:
        for i, demo in enumerate(demos):
            w.add(demo, valid=i in valid)
    return path


def test_round_trip_exact_layout(tmp_path):
    demos = [make_demo(3, 6, 0, rgb=True), make_demo(4, 9, 1)]
    path = write(tmp_path / "d.hdf5", demos, valid={1})
    with h5py.File(path, "r") as f:  # the raw layout, as robomimic would see it
        data = f["data"]
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == "CoMani-mod" and env_args["type"] == 1
        assert data.attrs["total"] == 15
        meta = json.loads(data.attrs["comani"])
        assert {"version", "suite", "scene_set_version"} <= set(meta)
        assert sorted(data) == ["demo_0", "demo_1"]
        g = data["demo_1"]
        assert g.attrs["num_samples"] == 9 and g.attrs["model_file"] == "<mujoco/>"
        demo_attrs = json.loads(g.attrs["comani"])
        assert set(DEMO_META_KEYS) <= set(demo_attrs)
        assert demo_attrs["paper_index"] == 4 and demo_attrs["code_id"] == 6
        assert demo_attrs["subtask"] == {"action": "put", "modifier": "on",
                                         "patient": "cream_cheese", "target": "plate"}
        assert g["actions"].dtype == np.float32 and g["actions"].shape == (9, 7)
        assert g["states"].dtype == np.float64 and g["states"].shape == (9, STATE_DIM)
        assert g["rewards"].shape == (9,) and g["dones"][-1] == 1
        for key, shape in REQUIRED_OBS.items():
            assert g["obs"][key].shape == (9, *shape), key
        assert g["obs/progress"].dtype == np.float32
        assert list(f["mask/train"][()]) == [b"demo_0"]
        assert list(f["mask/valid"][()]) == [b"demo_1"]
        assert f["data/demo_0/obs/rgb"].dtype == np.uint8
        # one compressed chunk per frame: training reads a window's few frames at a time
        assert f["data/demo_0/obs/rgb"].chunks == (1, 8, 8, 3)
        assert f["data/demo_0/obs/rgb"].compression == "lzf"
    with Dataset(path) as ds:
        assert ds.check() == []
        back = ds.demo("demo_0")
        np.testing.assert_allclose(back.actions, demos[0].actions)
        np.testing.assert_array_equal(back.states, demos[0].states)
        np.testing.assert_array_equal(back.obs["rgb"], demos[0].obs["rgb"])
        np.testing.assert_allclose(back.obs["patient_points"], demos[0].obs["patient_points"])
        assert back.meta == demos[0].meta
        rows = summarize(ds)
        assert [(r.paper_index, r.code_id, r.demos, r.valid) for r in rows] == [(3, 5, 1, 0),
                                                                               (4, 6, 1, 1)]


def test_progress_is_linear_from_zero_to_one():
    labels = progress_labels(5)
    np.testing.assert_allclose(labels, [0, 0.25, 0.5, 0.75, 1.0])
    assert labels.dtype == np.float32


def test_writer_refuses_a_demo_off_the_layout(tmp_path):
    demo = make_demo()
    demo.obs["patient_points"] = demo.obs["patient_points"][:, :16]
    with pytest.raises(DatasetError, match="patient_points"):
        write(tmp_path / "bad.hdf5", [demo])
    assert not (tmp_path / "bad.hdf5").exists()  # nothing half-written under the final name
    assert not list(tmp_path.iterdir())


def test_truncated_file_names_file_and_fix(tmp_path):
    path = write(tmp_path / "d.hdf5", [make_demo(length=50, rgb=True)])
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 3])
    with pytest.raises(DatasetError) as err:
        Dataset(path)
    message = str(err.value)
    assert str(path) in message and "comani generate" in message


def test_not_hdf5_and_missing_file(tmp_path):
    junk = tmp_path / "junk.hdf5"
    junk.write_text("not hdf5")
    with pytest.raises(DatasetError, match=r"junk\.hdf5"):
        Dataset(junk)
    with pytest.raises(DatasetError, match="no such dataset"):
        Dataset(tmp_path / "missing.hdf5")


def test_check_reports_inconsistent_totals(tmp_path):
    path = write(tmp_path / "d.hdf5", [make_demo()])
    with h5py.File(path, "a") as f:
        f["data"].attrs["total"] = 99
    with Dataset(path) as ds:
        assert any("total 99" in p for p in ds.check())


#: A generated demo's ``comani`` attribute exactly as the writer stored it before DemoMeta
#: existed (comani/datagen/hdf5.py demo_meta + generate.write_part's slot and generation keys).
STORED_META_JSON = (
    '{"suite": "act", "paper_index": 3, "code_id": 5, "instruction": "Rotate the stove knob '
    'right.", "subtask": {"action": "rotate", "modifier": "right", "patient": "stove_knob", '
    '"target": null}, "init_index": -1, "source_demo": "src_0,src_1", "subtask_boundaries": '
    '[0], "seed": 1234, "generation_suite": "act", "scene_stream": "generation", "mimicgen": '
    '{"segments": [{"start": 0, "end": 40}], "sources": ["src_0"], "config": {"blend": 5}}, '
    '"slot": 7, "generation": {"attempts": 2, "seconds": 1.5}}'
)


def test_demo_meta_reads_what_the_writer_stored_and_writes_it_back_byte_equal():
    meta = DemoMeta.from_json(STORED_META_JSON)
    assert (meta.suite, meta.paper_index, meta.code_id) == ("act", 3, 5)
    assert (meta.action, meta.modifier, meta.patient, meta.target) == (
        "rotate", "right", "stove_knob", None)
    assert meta.source_demo == "src_0,src_1" and meta.subtask_boundaries == (0,)
    assert meta.extra["slot"] == 7 and meta.extra["mimicgen"]["sources"] == ["src_0"]
    assert meta.to_json() == STORED_META_JSON  # key order included: pack hashes stay the same
    assert meta.task() is get_task(Suite.ACT, PaperIndex(Suite.ACT, 3))
    # The builder the generator calls gives the same attribute.
    built = demo_meta(meta.task(), init_index=-1, source_demo="src_0,src_1",
                      subtask_boundaries=[0], seed=1234, generation_suite="act",
                      scene_stream="generation", mimicgen=meta.extra["mimicgen"])
    built.update(slot=7, generation=meta.extra["generation"])
    assert json.dumps(built) == STORED_META_JSON


def test_demo_meta_names_missing_and_malformed_keys():
    attrs = json.loads(STORED_META_JSON)
    del attrs["seed"], attrs["init_index"]
    with pytest.raises(DatasetError, match=r"lack \['init_index', 'seed'\]"):
        DemoMeta.from_attrs(attrs)
    attrs = json.loads(STORED_META_JSON)
    attrs["paper_index"] = "three"
    with pytest.raises(DatasetError, match="malformed"):
        DemoMeta.from_attrs(attrs)
    with pytest.raises(DatasetError, match="not valid JSON"):
        DemoMeta.from_json("{suite")
    demo = make_demo()
    del demo.meta["subtask_boundaries"]
    with pytest.raises(DatasetError, match=r"lack \['subtask_boundaries'\]"):
        check_demo(demo)


def test_training_reader_parses_what_the_writer_writes(tmp_path):
    """policies.common.dataset reads a DatasetWriter file through the same DemoMeta."""
    from policies.common.dataset import WindowDataset

    demos = [make_demo(3, 6, 0), make_demo(4, 9, 1), make_demo(2, 5, 2)]
    demos[2].meta["subtask_boundaries"] = [4, 0]
    path = write(tmp_path / "d.hdf5", demos)
    dataset = WindowDataset(path, obs_keys=("actor_points",), n_obs=2, horizon=2, split=None)
    assert [info.name for info in dataset.demos] == ["demo_0", "demo_1", "demo_2"]
    for info, demo in zip(dataset.demos, demos, strict=True):
        meta = DemoMeta.from_attrs(demo.meta)
        assert (info.suite, info.paper_index, info.code_id, info.instruction) == (
            meta.suite, meta.paper_index, meta.code_id, meta.instruction)
        assert (info.action, info.modifier, info.patient, info.target) == (
            meta.action, meta.modifier, meta.patient, meta.target or "")
        assert info.length == demo.num_samples and info.split == meta.task().split.value
    assert dataset.demos[2].subtask_starts == (0, 4)
