"""``comani dataset export-lerobot``: a CoMani HDF5 dataset in the LeRobot v2.0 layout.

LeRobot users load datasets as one parquet file per episode plus JSON metadata; writing that
layout lets them train their policies on CoMani demos without a converter of their own::

    meta/info.json      codebase_version v2.0, fps 20, features (dtype, shape), path templates
    meta/episodes.jsonl {episode_index, tasks [instruction], length}
    meta/tasks.jsonl    {task_index, task}
    meta/stats.json     per-feature mean/std/min/max over all frames
    data/chunk-000/episode_000000.parquet   one row per step

Low-dimensional observations, entity points (flattened, camera frame) and actions are
exported; images are left out (LeRobot stores them as mp4 video, which needs an encoder this
stack does not ship). ``observation.state`` is TCP position, TCP quaternion (wxyz) and gripper
opening; the other features keep CoMani's names under ``observation.``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from comani.datagen.hdf5 import REQUIRED_OBS, open_dataset
from comani.sim.scene import CONTROL_HZ

CODEBASE_VERSION = "v2.0"
CHUNK_SIZE = 1000
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
STATE_KEYS = ("eef_pos", "eef_quat", "gripper_opening")
#: CoMani obs exported beside the state, flattened to one float vector per step.
EXTRA_KEYS = tuple(k for k in REQUIRED_OBS if k not in (*STATE_KEYS, "progress"))


def _features(state_dim: int, shapes: dict[str, tuple[int, ...]]) -> dict[str, Any]:
    def vector(dim: int, dtype: str = "float32") -> dict[str, Any]:
        return {"dtype": dtype, "shape": [dim], "names": None}

    features = {"observation.state": vector(state_dim), "action": vector(7)}
    for key, shape in shapes.items():
        features[f"observation.{key}"] = {**vector(int(np.prod(shape))),
                                          "comani_shape": list(shape)}
    features["observation.progress"] = vector(1)
    features["timestamp"] = vector(1)
    for key in ("frame_index", "episode_index", "index", "task_index"):
        features[key] = vector(1, "int64")
    return features


def export_lerobot(src: str | Path, out: str | Path,
                   on_episode: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Write ``src`` as a LeRobot v2.0 dataset under ``out``; returns ``meta/info.json``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out)
    if (out / "meta" / "info.json").exists():
        raise FileExistsError(f"{out} already holds a LeRobot dataset; pick another --out")
    (out / "meta").mkdir(parents=True, exist_ok=True)
    tasks: dict[str, int] = {}
    episodes, columns_seen = [], {}
    sums: dict[str, list[np.ndarray]] = {}
    index = 0
    with open_dataset(src) as dataset:
        for episode, name in enumerate(dataset.names):
            demo = dataset.demo(name)
            n = demo.num_samples
            instruction = str(demo.meta.get("instruction", ""))
            task_index = tasks.setdefault(instruction, len(tasks))
            state = np.concatenate([demo.obs[k].reshape(n, -1) for k in STATE_KEYS], axis=1)
            table = {"observation.state": state.astype(np.float32),
                     "action": np.asarray(demo.actions, np.float32)}
            for key in EXTRA_KEYS:
                columns_seen[key] = tuple(demo.obs[key].shape[1:])
                table[f"observation.{key}"] = demo.obs[key].reshape(n, -1).astype(np.float32)
            table["observation.progress"] = demo.obs["progress"].reshape(n, 1).astype(np.float32)
            for key, value in table.items():
                sums.setdefault(key, []).append(value)
            frames = np.arange(n)
            arrays = {key: pa.array(list(value)) for key, value in table.items()}
            arrays["timestamp"] = pa.array((frames / CONTROL_HZ).astype(np.float32))
            arrays["frame_index"] = pa.array(frames.astype(np.int64))
            arrays["episode_index"] = pa.array(np.full(n, episode, np.int64))
            arrays["index"] = pa.array(np.arange(index, index + n, dtype=np.int64))
            arrays["task_index"] = pa.array(np.full(n, task_index, np.int64))
            path = out / DATA_PATH.format(episode_chunk=episode // CHUNK_SIZE,
                                          episode_index=episode)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.table(arrays), path)
            episodes.append({"episode_index": episode, "tasks": [instruction], "length": n,
                             "comani": {k: demo.meta.get(k) for k in
                                        ("suite", "paper_index", "code_id", "source_demo")}})
            index += n
            if on_episode is not None:
                on_episode(episode)
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": "panda",
            "total_episodes": len(episodes), "total_frames": index, "total_tasks": len(tasks),
            "total_videos": 0, "total_chunks": (len(episodes) - 1) // CHUNK_SIZE + 1,
            "chunks_size": CHUNK_SIZE, "fps": CONTROL_HZ,
            "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH,
            "video_path": None,
            "features": _features(sum(REQUIRED_OBS[k][0] for k in STATE_KEYS), columns_seen),
            "comani": {"source": str(src), "state": list(STATE_KEYS),
                       "action": "absolute TCP target: pos (3), axis-angle (3), gripper [-1, 1]"}}
    stats = {}
    for key, parts in sums.items():
        values = np.concatenate(parts).astype(np.float64)
        stats[key] = {"mean": values.mean(0).tolist(), "std": values.std(0).tolist(),
                      "min": values.min(0).tolist(), "max": values.max(0).tolist()}
    _write_json(out / "meta" / "info.json", info)
    _write_json(out / "meta" / "stats.json", stats)
    _write_jsonl(out / "meta" / "episodes.jsonl", episodes)
    _write_jsonl(out / "meta" / "tasks.jsonl",
                 [{"task_index": i, "task": t} for t, i in tasks.items()])
    return info


def _write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2) + "\n")


def _write_jsonl(path: Path, rows: list[dict[str, Any]]) -> None:
    path.write_text("".join(json.dumps(row) + "\n" for row in rows))
