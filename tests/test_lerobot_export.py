"""The LeRobot v2.0 export: parquet per episode, metadata that agrees with the HDF5 source."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.test_hdf5 import make_demo, write


def test_export_matches_the_source_and_refuses_to_overwrite(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    from comani.datagen.lerobot import export_lerobot

    demos = [make_demo(task_index=0, length=5, seed=0), make_demo(task_index=4, length=3, seed=1),
             make_demo(task_index=0, length=4, seed=2)]
    src = write(tmp_path / "mod.hdf5", demos)
    out = tmp_path / "lerobot"
    info = export_lerobot(src, out)

    assert info["total_episodes"] == 3 and info["total_frames"] == 12
    assert info["total_tasks"] == 2 and info["fps"] == 20
    assert json.loads((out / "meta" / "info.json").read_text()) == info
    tasks = [json.loads(line) for line in (out / "meta" / "tasks.jsonl").read_text().splitlines()]
    assert [t["task"] for t in tasks] == [d.meta["instruction"] for d in demos[:2]]
    episodes = [json.loads(line)
                for line in (out / "meta" / "episodes.jsonl").read_text().splitlines()]
    assert [e["length"] for e in episodes] == [5, 3, 4]

    table = pq.read_table(out / "data" / "chunk-000" / "episode_000002.parquet").to_pydict()
    np.testing.assert_allclose(np.array(table["action"]), demos[2].actions, rtol=1e-6)
    state = np.array(table["observation.state"])
    np.testing.assert_allclose(state[:, :3], demos[2].obs["eef_pos"], rtol=1e-6)
    patient = np.array(table["observation.patient_points"]).reshape(4, 32, 3)
    np.testing.assert_allclose(patient, demos[2].obs["patient_points"], rtol=1e-6)
    assert table["index"] == [8, 9, 10, 11] and table["task_index"] == [0] * 4
    assert info["features"]["observation.patient_points"]["shape"] == [96]
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert len(stats["action"]["mean"]) == 7

    with pytest.raises(FileExistsError, match="another --out"):
        export_lerobot(src, out)
