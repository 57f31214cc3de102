"""``comani dataset export-lerobot``: a CoMani HDF5 dataset in the LeRobot v3.0 layout.

LeRobot (0.4 and later) reads datasets as a few large parquet files plus metadata; writing that
layout lets LeRobot users train their policies on CoMani demos with ``LeRobotDataset(repo_id,
root=DIR)`` and no converter of their own::

    meta/info.json                          codebase_version v3.0, fps 20, features, path templates
    meta/tasks.parquet                      one row per instruction (index: the task string)
    meta/stats.json                         per-feature mean/std/min/max/count over all frames
    meta/episodes/chunk-000/file-000.parquet  per episode: tasks, length, where its rows are
    data/chunk-000/file-000.parquet          every frame of many episodes, one row per step

Data files roll over at ``DATA_FILE_SIZE_MB`` (LeRobot's default, 100 MB), at most
``CHUNK_SIZE`` files per chunk folder. Low-dimensional observations, entity points (flattened,
camera frame) and actions are exported; images are left out (LeRobot stores them as video,
which needs an encoder this stack does not ship). ``observation.state`` is TCP position, TCP
quaternion (wxyz) and gripper opening; the other features keep CoMani's names under
``observation.``, with their original shape in ``comani_shape``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from comani.datagen.hdf5 import DatasetError, open_dataset
from comani.protocol import RGB_KEYS
from comani.sim.robosuite_model import CONTROL_HZ

CODEBASE_VERSION = "v3.0"
CHUNK_SIZE = 1000
DATA_FILE_SIZE_MB = 100
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
STATE_KEYS = ("eef_pos", "eef_quat", "gripper_opening")
#: Per-frame index columns every LeRobot dataset has.
INDEX_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def _vector(dim: int, dtype: str = "float32") -> dict[str, Any]:
    return {"dtype": dtype, "shape": [dim], "names": None}


def _exported_keys(obs: dict[str, np.ndarray], every: Mapping[str, int]) -> list[str]:
    """Fixed-size numeric observations other than the state (images are left out, and so is
    an observation stored at every N-th step only: a LeRobot frame has every feature)."""
    return sorted(k for k, v in obs.items()
                  if k not in (*STATE_KEYS, *RGB_KEYS, "progress", "depth") and v.ndim >= 2
                  and np.issubdtype(v.dtype, np.number) and every.get(k, 1) == 1)


class _DataWriter:
    """Appends episodes to ``data/chunk-*/file-*.parquet``, rolling over by size."""

    def __init__(self, root: Path, schema: Any, max_mb: float | None = None) -> None:
        self.root, self.schema = root, schema
        self.max_bytes = (DATA_FILE_SIZE_MB if max_mb is None else max_mb) * 2**20
        self.chunk = self.file = 0
        self._writer: Any = None
        self._bytes = 0

    def where(self) -> tuple[int, int]:
        return self.chunk, self.file

    def write(self, table: Any) -> tuple[int, int]:
        import pyarrow.parquet as pq

        if self._writer is not None and self._bytes + table.nbytes > self.max_bytes:
            self._writer.close()
            self._writer, self._bytes = None, 0
            self.file += 1
            if self.file == CHUNK_SIZE:
                self.chunk, self.file = self.chunk + 1, 0
        if self._writer is None:
            path = self.root / DATA_PATH.format(chunk_index=self.chunk, file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = pq.ParquetWriter(path, self.schema)
        self._writer.write_table(table)
        self._bytes += table.nbytes
        return self.where()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()


def _frame_table(demo: Any, keys: list[str], episode: int, start: int, task_index: int
                 ) -> dict[str, np.ndarray]:
    n = demo.num_samples
    columns = {
        "observation.state": np.concatenate([demo.obs[k].reshape(n, -1) for k in STATE_KEYS],
                                            axis=1).astype(np.float32),
        "action": np.asarray(demo.actions, np.float32),
        **{f"observation.{k}": demo.obs[k].reshape(n, -1).astype(np.float32) for k in keys},
        "observation.progress": np.asarray(demo.obs["progress"], np.float32).reshape(n, 1),
    }
    frames = np.arange(n)
    columns["timestamp"] = (frames / CONTROL_HZ).astype(np.float32)
    columns["frame_index"] = frames.astype(np.int64)
    columns["episode_index"] = np.full(n, episode, np.int64)
    columns["index"] = np.arange(start, start + n, dtype=np.int64)
    columns["task_index"] = np.full(n, task_index, np.int64)
    return columns


def _arrow(columns: dict[str, np.ndarray]) -> Any:
    import pyarrow as pa

    arrays = {}
    for key, value in columns.items():
        if value.ndim == 2 and value.shape[1] == 1:  # LeRobot reads shape (1,) as a scalar
            arrays[key] = pa.array(value[:, 0])
        elif value.ndim == 2:  # fixed-length lists, as LeRobot's features declare them
            arrays[key] = pa.FixedSizeListArray.from_arrays(pa.array(value.reshape(-1)),
                                                            value.shape[1])
        else:
            arrays[key] = pa.array(value)
    return pa.table(arrays)


class _Stats:
    """Running sums for meta/stats.json (exact mean and std over all frames)."""

    def __init__(self) -> None:
        self.parts: dict[str, list[np.ndarray]] = {}

    def add(self, columns: dict[str, np.ndarray]) -> None:
        for key, value in columns.items():
            self.parts.setdefault(key, []).append(value.reshape(len(value), -1))

    def to_dict(self) -> dict[str, dict[str, list[float]]]:
        out = {}
        for key, parts in self.parts.items():
            values = np.concatenate(parts).astype(np.float64)
            out[key] = {"mean": values.mean(0).tolist(), "std": values.std(0).tolist(),
                        "min": values.min(0).tolist(), "max": values.max(0).tolist(),
                        "count": [len(values)]}
        return out


def export_lerobot(src: str | Path, out: str | Path,
                   on_episode: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Write ``src`` as a LeRobot v3.0 dataset under ``out``; returns ``meta/info.json``."""
    import pandas as pd

    out = Path(out)
    if (out / "meta" / "info.json").exists():
        raise FileExistsError(f"{out} already holds a LeRobot dataset; pick another --out")
    tasks: dict[str, int] = {}
    episodes: list[dict[str, Any]] = []
    stats = _Stats()
    writer: _DataWriter | None = None
    features: dict[str, Any] = {}
    total = 0
    try:
        with open_dataset(src) as dataset:
            for episode, name in enumerate(dataset.names):
                demo = dataset.demo(name)
                instruction = str(demo.meta.get("instruction", ""))
                task_index = tasks.setdefault(instruction, len(tasks))
                keys = _exported_keys(demo.obs, demo.obs_every)
                columns = _frame_table(demo, keys, episode, total, task_index)
                table = _arrow(columns)
                if writer is None:
                    (out / "meta").mkdir(parents=True, exist_ok=True)
                    writer = _DataWriter(out, table.schema)
                    features = _features(columns, {k: demo.obs[k].shape[1:] for k in keys})
                chunk, file = writer.write(table)
                stats.add(columns)
                n = demo.num_samples
                episodes.append({
                    "episode_index": episode, "tasks": [instruction], "length": n,
                    "data/chunk_index": chunk, "data/file_index": file,
                    "dataset_from_index": total, "dataset_to_index": total + n,
                    "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                    "comani/source_demo": name,
                    **{f"comani/{k}": str(demo.meta.get(k)) for k in
                       ("suite", "paper_index", "code_id")},
                })
                total += n
                if on_episode is not None:
                    on_episode(episode)
    finally:
        if writer is not None:
            writer.close()
    if not episodes:
        raise DatasetError(f"{src} holds no demos: nothing to export")
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": "panda",
            "total_episodes": len(episodes), "total_frames": total, "total_tasks": len(tasks),
            "chunks_size": CHUNK_SIZE, "data_files_size_in_mb": DATA_FILE_SIZE_MB,
            "video_files_size_in_mb": 200, "fps": CONTROL_HZ,
            "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH,
            "video_path": None, "features": features,
            "comani": {"source": Path(src).name, "state": list(STATE_KEYS),
                       "action": "absolute TCP target: pos (3), axis-angle (3), gripper [-1, 1]"}}
    episodes_path = out / EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_path.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(episodes).to_parquet(episodes_path, index=False)
    pd.DataFrame({"task_index": list(tasks.values())},
                 index=pd.Index(list(tasks), name="task")).to_parquet(out / "meta/tasks.parquet")
    _write_json(out / "meta" / "stats.json", stats.to_dict())
    _write_json(out / "meta" / "info.json", info)  # last: its presence marks a finished export
    return info


def _features(columns: dict[str, np.ndarray], shapes: dict[str, tuple[int, ...]]
              ) -> dict[str, Any]:
    features: dict[str, Any] = {}
    for key, value in columns.items():
        dtype = "int64" if value.dtype == np.int64 else "float32"
        features[key] = _vector(value.shape[1] if value.ndim == 2 else 1, dtype)
        name = key.removeprefix("observation.")
        if name in shapes:
            features[key]["comani_shape"] = list(shapes[name])
    features["observation.state"]["names"] = ["x", "y", "z", "qw", "qx", "qy", "qz", "opening"]
    features["action"]["names"] = ["x", "y", "z", "rx", "ry", "rz", "gripper"]
    return features


def _write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2) + "\n")
