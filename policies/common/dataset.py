"""Windowed training samples over CoMani's HDF5 datasets (robomimic layout + CoMani metadata).

Every learned policy trains on the same windows, so they are cut here once: at step ``t`` of a
demo, observation frames ``t-(n_obs-1)*stride .. t`` (clamped at 0), future frames
``t+1 .. t+horizon`` (clamped at ``T-1``) except for ``actions``, whose window is
``t .. t+horizon-1`` (the commands issued from observation ``t`` on: ``actions[t]`` is what the
robot was told to do on seeing frame ``t``, and frame ``t+1`` is its result), the frame where
the active subtask started (GraphPoint's rotate reference), the progress label and the task's
identity and language. A model picks the arrays it needs by name; names are dataset paths
inside a demo (``actions``) or observation keys (``actor_points`` for ``obs/actor_points``).

Small arrays are loaded into memory; large ones (``rgb``, ``depth``, ``scene_points``) can be
read per sample with ``lazy_keys``, so image baselines do not need the whole file in RAM.
A large observation stored at every N-th step only (``comani dataset add-obs --every N``) gives
windows at steps 0, N, 2N, ... of each demo: their frames ``t - k * obs_stride`` are all stored
when N divides ``obs_stride`` (checked, with the fix named).

A *training pack* (:mod:`policies.common.pack`, ``comani dataset pack``) is read the same way and
yields the same samples: it is an HDF5 file of this layout holding only the arrays a policy
reads (float16 where that loses nothing, per-demo constants once), the demos' metadata, their
sources' hashes and the precomputed language embeddings. Every file is checked as it loads
(readable, shapes, finite values), so bad data fails with one line naming the file and demo.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from comani.datagen.hdf5 import DemoMeta, frame_every, recorded_perception, stored_rows
from comani.errors import CoManiError, CoManiFileNotFoundError
from comani.paths import portable_path
from comani.protocol import ACTION_DIM
from comani.tasks import PaperIndex, Split, Suite, get_task
from comani.tasks.leakage import Graph, ood_anywhere

#: Arrays whose future window starts at the current step (they are issued, not observed).
COMMAND_KEYS = frozenset({"actions"})
#: Top-level arrays of a demo group; any other name is looked up under ``obs/``.
TOP_LEVEL_KEYS = frozenset({"actions", "states", "rewards", "dones"})
#: Root attribute that marks a training pack (JSON header, see policies.common.pack).
PACK_ATTR = "comani_pack"
#: Pack format versions this reader understands (``policies.common.pack`` writes the newest):
#: 2 stores no actor keypoints in float16 packs and rebuilds them from the TCP pose.
PACK_FORMATS = (1, 2)
#: Attribute of a pack's empty array whose frames are rebuilt on reading (the actor keypoints,
#: from the TCP pose: policies.common.pack.rebuild_actor_points).
REBUILT_ATTR = "rebuilt_from"
#: Per-frame shapes of the contract's observations (docs/datagen.md), checked on load.
FRAME_SHAPES: dict[str, tuple[int, ...]] = {
    "actions": (ACTION_DIM,), "eef_pos": (3,), "eef_quat": (4,), "gripper_opening": (1,),
    "joint_pos": (7,), "object_poses": (6, 7), "knob_angle": (1,), "actor_points": (6, 3),
    "patient_points": (32, 3), "target_points": (32, 3), "cam_extrinsics": (4, 4),
    "progress": (),
}


class DatasetFormatError(CoManiError, ValueError):
    """The HDF5 file does not follow the CoMani dataset contract."""


@dataclass(frozen=True)
class DemoInfo:
    """One demo's identity, read from its ``comani`` attribute
    (:class:`comani.datagen.hdf5.DemoMeta`) and its place in the file."""

    file_index: int
    name: str
    length: int
    suite: str
    paper_index: int
    code_id: int
    instruction: str
    action: str
    modifier: str
    patient: str
    target: str  # "" when the subtask has none (rotate)
    subtask_starts: tuple[int, ...]
    split: str
    #: Where the demo's group lives in its file (its name, except in a pack).
    group: str = ""
    #: The dataset file the demo was generated into (the pack's source, for a pack).
    source: str = ""

    def subtask_start(self, t: int) -> int:
        """First frame of the subtask active at frame ``t``."""
        return max((s for s in self.subtask_starts if s <= t), default=0)

    def task_dict(self) -> dict[str, Any]:
        """What a sample carries about its task (both task numbers, as records must)."""
        return {"suite": self.suite, "paper_index": self.paper_index, "code_id": self.code_id,
                "instruction": self.instruction, "action": self.action,
                "modifier": self.modifier, "patient": self.patient, "target": self.target,
                "has_target": bool(self.target)}


def array_path(key: str) -> str:
    return key if key in TOP_LEVEL_KEYS else f"obs/{key}"


def open_hdf5(path: Path) -> h5py.File:
    """Open a dataset or pack read-only; an unreadable file is one error naming it."""
    if not path.exists():
        raise CoManiFileNotFoundError(f"dataset {path} does not exist; generate it with "
                                      "`comani generate` first")
    if path.is_dir():
        raise DatasetFormatError(f"{path} is a directory; pass a dataset .hdf5 file")
    if path.stat().st_size == 0:
        raise DatasetFormatError(f"{path} is an empty file, not a dataset; regenerate it with "
                                 "`comani generate` (or pass another --data)")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise DatasetFormatError(
            f"{path} is not a readable HDF5 file ({str(exc).split(';')[0][:80]}): it is "
            "truncated, corrupt or not a dataset; regenerate it with `comani generate`"
        ) from None


def check_readable(path: str | os.PathLike[str]) -> None:
    """Raise one clear error unless ``path`` opens as a dataset (or pack) with a /data group."""
    path = Path(path)
    with open_hdf5(path) as handle:
        if "data" not in handle:
            raise DatasetFormatError(f"{path} has no /data group: not a CoMani dataset "
                                     "(generate one with `comani generate`)")


def _read_demo_info(file_index: int, name: str, group: h5py.Group, path: Path,
                    pack: dict[str, Any] | None = None) -> DemoInfo:
    try:
        meta = DemoMeta.from_json(group.attrs["comani"])
        length = int(group.attrs.get("num_samples", group["actions"].shape[0]))
        suite = Suite.parse(meta.suite)
    except (KeyError, ValueError) as exc:  # DatasetError is a ValueError
        raise DatasetFormatError(
            f"{path}:{name} lacks valid 'comani' metadata ({exc}); regenerate it with "
            "`comani generate` or see docs for the dataset contract"
        ) from exc
    split = get_task(suite, PaperIndex(suite, meta.paper_index)).split.value
    starts = tuple(sorted(meta.subtask_boundaries or (0,)))
    source, demo_name = str(path), name
    if pack is not None:  # a pack keeps each demo's original name and file
        demo_name = str(group.attrs["source_name"])
        source = pack["sources"][int(group.attrs["source_index"])]["path"]
    return DemoInfo(
        file_index=file_index, name=demo_name, length=length, suite=suite.value,
        paper_index=meta.paper_index, code_id=meta.code_id, instruction=meta.instruction,
        action=meta.action, modifier=meta.modifier, patient=meta.patient,
        target=meta.target or "", subtask_starts=starts, split=split, group=name, source=source,
    )


def read_pack_header(handle: h5py.File) -> dict[str, Any] | None:
    """The JSON header of a training pack; None for an ordinary dataset file."""
    raw = handle.attrs.get(PACK_ATTR)
    if raw is None:
        return None
    header = json.loads(raw)
    if header.get("format", 1) not in PACK_FORMATS:
        raise DatasetFormatError(
            f"{handle.filename} is a training pack of format {header.get('format')!r}, which "
            f"this CoMani reads only in formats {', '.join(map(str, PACK_FORMATS))}; update "
            "CoMani, or re-pack the source dataset with this version (`comani dataset pack`)")
    return header


def read_array(group: h5py.Group, key: str) -> np.ndarray:
    """A demo array as the source dataset stored it: a pack's float16 copies come back in the
    source dtype, per-demo constants (stored once) are repeated over the frames, and actor
    keypoints left out of a pack are rebuilt from the TCP pose."""
    data = group[array_path(key)]
    if REBUILT_ATTR in data.attrs:
        from policies.common.pack import ACTOR_POSE_KEYS, rebuild_actor_points  # imports this

        pose = {name: read_array(group, name) for name in ACTOR_POSE_KEYS}
        return rebuild_actor_points(pose).astype(data.dtype)
    return decode_array(np.asarray(data[()]), data.attrs)


def decode_array(stored: np.ndarray, attrs: Any) -> np.ndarray:
    """A pack array back in its source form (``repeat`` count, source ``dtype``)."""
    array = stored
    if "repeat" in attrs:
        array = np.repeat(array, int(attrs["repeat"]), axis=0)
    if "dtype" in attrs:
        array = array.astype(str(attrs["dtype"]))
    return array


def check_array(key: str, array: np.ndarray, length: int, where: str) -> None:
    """Shape and finiteness of one loaded demo array (the contract's, docs/datagen.md)."""
    expected = FRAME_SHAPES.get(key)
    if len(array) != length or (expected is not None and array.shape[1:] != expected):
        want = f"({length}, {', '.join(map(str, expected))})" if expected is not None \
            else f"{length} frames"
        raise DatasetFormatError(f"{where}: '{array_path(key)}' has shape {array.shape}, "
                                 f"expected {want.replace(', )', ')')}; regenerate the demo")
    if array.dtype.kind == "f" and not np.isfinite(array).all():
        bad = np.argwhere(~np.isfinite(array.reshape(len(array), -1)))[0][0]
        raise DatasetFormatError(f"{where}: '{array_path(key)}' holds NaN or inf (first at "
                                 f"frame {bad}); regenerate the demo or drop it from the "
                                 "train mask")


def _mask_names(handle: h5py.File, split: str | None, path: Path,
                pack: dict[str, Any] | None = None) -> list[str]:
    if "data" not in handle:
        raise DatasetFormatError(f"{path} has no /data group: not a CoMani dataset (generate "
                                 "one with `comani generate`)")
    if pack is not None:
        if split is not None and split != pack["split"] and pack["split"] is not None:
            raise DatasetFormatError(f"{path} is a pack of the {pack['split']!r} demos only; "
                                     f"pack split {split!r} separately (comani dataset pack "
                                     f"--split {split})")
        return [n.decode() if isinstance(n, bytes) else str(n) for n in handle["order"][()]]
    demos = sorted(handle["data"].keys(), key=lambda n: (len(n), n))
    if split is None:
        return demos
    key = f"mask/{split}"
    if key not in handle:
        raise DatasetFormatError(f"{path} has no /{key} filter key; pass split=None to use all "
                                 f"demos or add the mask")
    return [n.decode() if isinstance(n, bytes) else str(n) for n in handle[key][()]]


class WindowDataset(Dataset):
    """(demo, t) windows over one or more CoMani HDF5 files.

    ``tasks`` keeps only demos of those paper indices (per suite, e.g. ``{"mod": {0, 1}}`` or a
    list of :class:`comani.tasks.Task`); OOD tasks are dropped unless ``include_ood`` (the paper
    never trains on them). ``exclude_ood_anywhere`` also drops ID demos whose subtask graph is
    OOD in *another* suite (Mod ID 7 is Act OOD 7, Act ID 1 is Mod OOD 13), so one model can be
    reported on every suite; :attr:`excluded` lists the demos left out that way.
    """

    def __init__(
        self,
        paths: str | Path | Sequence[str | Path],
        obs_keys: Iterable[str],
        future_keys: Iterable[str] = ("actions",),
        start_keys: Iterable[str] = (),
        n_obs: int = 10,
        horizon: int = 10,
        obs_stride: int = 1,
        split: str | None = "train",
        tasks: Iterable[Any] | None = None,
        include_ood: bool = False,
        lazy_keys: Iterable[str] = (),
        exclude_ood_anywhere: bool = False,
    ) -> None:
        self.paths = [Path(p) for p in ([paths] if isinstance(paths, str | Path) else paths)]
        self.obs_keys = tuple(obs_keys)
        self.future_keys = tuple(future_keys)
        self.start_keys = tuple(start_keys)
        self.n_obs, self.horizon, self.obs_stride = int(n_obs), int(horizon), int(obs_stride)
        self.lazy_keys = frozenset(lazy_keys)
        wanted = _task_filter(tasks)
        held_out = ood_anywhere() if exclude_ood_anywhere else {}
        self.excluded: list[DemoInfo] = []
        self.demos: list[DemoInfo] = []
        self._arrays: list[dict[str, np.ndarray]] = []
        self._every: list[dict[str, int]] = []  # per demo: keys stored at every N-th step
        self._handles: dict[int, h5py.File] = {}
        self.packs: dict[int, dict[str, Any]] = {}  # file index -> pack header
        self.language_tables: dict[str, dict[str, np.ndarray]] = {}  # encoder -> text -> vector
        all_keys = set(self.obs_keys) | set(self.future_keys) | set(self.start_keys)
        for file_index, path in enumerate(self.paths):
            with open_hdf5(path) as handle:
                pack = read_pack_header(handle)
                if pack is not None:
                    self.packs[file_index] = pack
                    self._read_language(handle)
                for name in _mask_names(handle, split, path, pack):
                    if name not in handle["data"]:
                        raise DatasetFormatError(f"{path}: the mask lists {name!r} but there is "
                                                 "no such demo; regenerate the masks")
                    group = handle[f"data/{name}"]
                    info = _read_demo_info(file_index, name, group, path, pack)
                    if info.split == Split.OOD.value and not include_ood:
                        continue
                    if wanted is not None and info.paper_index not in wanted.get(info.suite, ()):
                        continue
                    if Graph(info.action, info.modifier, info.patient,
                             info.target or None) in held_out:
                        self.excluded.append(info)
                        continue
                    where = f"{path}:{name}"
                    every = self._stored_every(group, where)
                    arrays = {}
                    for key in sorted(all_keys - self.lazy_keys):
                        if array_path(key) not in group:
                            fix = ("pack it from a dataset that has it" if pack is not None else
                                   "regenerate the data with that observation enabled")
                            raise DatasetFormatError(
                                f"{where} has no '{array_path(key)}'; this policy needs it "
                                f"({fix})")
                        arrays[key] = read_array(group, key)
                        check_array(key, arrays[key], stored_rows(info.length,
                                                                  every.get(key, 1)), where)
                    if "obs/progress" in group:
                        arrays["progress"] = read_array(group, "progress").astype(np.float32)
                        check_array("progress", arrays["progress"], info.length, where)
                    self.demos.append(info)
                    self._arrays.append(arrays)
                    self._every.append(every)
        if not self.demos:
            raise DatasetFormatError(
                f"no training demos selected from {', '.join(map(str, self.paths))} "
                f"(split={split!r}, tasks filter={wanted}, include_ood={include_ood}, "
                f"exclude_ood_anywhere={exclude_ood_anywhere})")
        #: Per demo, the step spacing of its windows (1, or the N its thinned keys are stored at).
        self.window_every = [max(every.values(), default=1) for every in self._every]
        self._index = np.array([(d, t) for d, info in enumerate(self.demos)
                                for t in range(0, info.length, self.window_every[d])],
                               dtype=np.int64).reshape(-1, 2)
        self._offsets = np.searchsorted(self._index[:, 0], np.arange(len(self.demos)))

    def __len__(self) -> int:
        return len(self._index)

    def _stored_every(self, group: h5py.Group, where: str) -> dict[str, int]:
        """The keys this dataset reads that ``group`` stores at every N-th step only (key ->
        N), refused where windows could not be cut: a thinned key read as a future or start
        frame, two spacings, or one that does not divide ``obs_stride``."""
        every = {key: frame_every(group[array_path(key)]) for key in self.obs_keys
                 if array_path(key) in group}
        every = {key: n for key, n in every.items() if n > 1}
        for key in (*self.future_keys, *self.start_keys):
            spacing = frame_every(group[array_path(key)]) if array_path(key) in group else 1
            if spacing > 1:
                raise DatasetFormatError(f"{where}: '{array_path(key)}' is stored every "
                                         f"{spacing} steps, but this policy reads it as a "
                                         "future or subtask-start frame; render it at every "
                                         "step (comani dataset add-obs without --every)")
        if len(set(every.values())) > 1:
            raise DatasetFormatError(f"{where}: observations stored at different spacings "
                                     f"({every}); render them with one --every")
        for key, n in every.items():
            if self.n_obs > 1 and self.obs_stride % n:
                raise DatasetFormatError(
                    f"{where}: '{array_path(key)}' is stored every {n} steps, which does not "
                    f"divide this policy's obs_stride {self.obs_stride}; re-render with "
                    f"`comani dataset add-obs --every` a divisor of {self.obs_stride}")
        return every

    # -- reading ---------------------------------------------------------------------------

    def _frames(self, demo: int, key: str, frames: np.ndarray) -> np.ndarray:
        every = self._every[demo].get(key, 1)
        rows = frames // every  # windows start at multiples of every, and so do their frames
        if key not in self.lazy_keys:
            return self._arrays[demo][key][rows]
        info = self.demos[demo]
        if info.file_index not in self._handles:  # opened per worker process, after fork
            self._handles[info.file_index] = h5py.File(self.paths[info.file_index], "r")
        data = self._handles[info.file_index][f"data/{info.group}/{array_path(key)}"]
        low, high = int(rows.min()), int(rows.max())
        return np.asarray(data[low:high + 1])[rows - low]

    def stored_steps(self, demo: int, key: str) -> np.ndarray:
        """The steps of demo number ``demo`` at which ``key`` is stored (all, or every N-th)."""
        return np.arange(0, self.demos[demo].length, self._every[demo].get(key, 1))

    def demo_array(self, demo: int, key: str) -> np.ndarray:
        """Every stored frame of ``key`` (a key this dataset reads) in demo number ``demo``
        (at :meth:`stored_steps`)."""
        return self._frames(demo, key, self.stored_steps(demo, key))

    def item_of(self, demo: int, t: int) -> int:
        """The sample index of step ``t`` of demo number ``demo`` (inverse of ``["index"]``)."""
        every = self.window_every[demo]
        if t % every or not 0 <= t < self.demos[demo].length:
            raise IndexError(f"demo {demo} has no window at step {t} (its windows are every "
                             f"{every} steps of {self.demos[demo].length})")
        return int(self._offsets[demo]) + int(t) // every

    def window_frames(self, demo: int, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Observation and future frame indices of sample (demo, t), clamped to the demo."""
        obs = t - self.obs_stride * np.arange(self.n_obs - 1, -1, -1)
        return np.clip(obs, 0, self.demos[demo].length - 1), self.future_frames(demo, t)

    def future_frames(self, demo: int, t: int, key: str | None = None) -> np.ndarray:
        """Future frame indices of ``key``: commands start at ``t``, observations (and
        ``key=None``) at ``t+1``; clamped to the demo."""
        first = t if key in COMMAND_KEYS else t + 1
        return np.clip(first + np.arange(self.horizon), 0, self.demos[demo].length - 1)

    def __getitem__(self, item: int) -> dict[str, Any]:
        demo, t = (int(v) for v in self._index[item])
        info = self.demos[demo]
        obs_frames = self.window_frames(demo, t)[0]
        start = np.array([info.subtask_start(t)])
        sample: dict[str, Any] = {
            "obs": {k: self._frames(demo, k, obs_frames) for k in self.obs_keys},
            "future": {k: self._frames(demo, k, self.future_frames(demo, t, k))
                       for k in self.future_keys},
            "start": {k: self._frames(demo, k, start)[0] for k in self.start_keys},
            "obs_is_pad": t - self.obs_stride * np.arange(self.n_obs - 1, -1, -1) < 0,
            "future_is_pad": t + np.arange(1, self.horizon + 1) > info.length - 1,
            "task": info.task_dict(),
            "index": np.array([demo, t]),
        }
        if "progress" in self._arrays[demo]:
            sample["progress"] = np.float32(self._arrays[demo]["progress"][t])
        return sample

    # -- summaries -------------------------------------------------------------------------

    def all_frames(self, key: str) -> np.ndarray:
        """Every stored frame of ``key`` over the selected demos (normalisation statistics)."""
        return np.concatenate([self.demo_array(d, key) for d in range(len(self.demos))])

    def vocabulary(self) -> list[str]:
        """Every language string the samples can carry (for the embedding cache)."""
        words = set()
        for info in self.demos:
            words.update((info.action, info.modifier, info.instruction))
        return sorted(words)

    def fingerprint(self) -> str:
        """A content hash of the selected demos (names, metadata, actions, lengths).

        Checkpoints store it, so resuming on different data is caught; hashing the actions
        rather than every array keeps it fast on multi-GB files while still changing whenever
        a demo is regenerated.
        """
        digest = hashlib.sha256()
        # a pack keeps names, metadata and actions verbatim: the same hash
        for index, info in enumerate(self.demos):
            with h5py.File(self.paths[info.file_index], "r") as handle:
                group = handle[f"data/{info.group}"]
                digest.update(info.name.encode())
                digest.update(str(group.attrs["comani"]).encode())
                digest.update(np.ascontiguousarray(group["actions"][()]).tobytes())
                if self.window_every[index] > 1:  # other windows; unchanged hash otherwise
                    digest.update(f"windows every {self.window_every[index]}".encode())
        return digest.hexdigest()[:16]

    def source_datasets(self) -> list[dict[str, Any]]:
        """The dataset files the selected demos come from, as :func:`source_entry` describes
        them, in order: the files themselves, or for a pack the HDF5 files it was packed from
        (described at packing time), so provenance is the same whichever one training reads."""
        out: dict[str, dict[str, Any]] = {}
        for index, path in enumerate(self.paths):
            if index in self.packs:
                used = {info.source for info in self.demos if info.file_index == index}
                out.update({s["path"]: dict(s) for s in self.packs[index]["sources"]
                            if s["path"] in used})
            elif any(info.file_index == index for info in self.demos):
                out[str(path)] = source_entry(path)
        return list(out.values())

    def _read_language(self, handle: h5py.File) -> None:
        """A pack's precomputed embeddings (so training needs no text encoder)."""
        if "language" not in handle:
            return
        group = handle["language"]
        texts = [t.decode() if isinstance(t, bytes) else str(t) for t in group["texts"][()]]
        table = self.language_tables.setdefault(str(group.attrs["encoder"]), {})
        table.update(zip(texts, np.asarray(group["vectors"][()], np.float32), strict=True))

    def summary(self) -> dict[str, Any]:
        counts: dict[str, int] = {}
        for info in self.demos:
            label = f"{info.suite}:{info.paper_index} (code:{info.code_id})"
            counts[label] = counts.get(label, 0) + 1
        return {"files": [str(p) for p in self.paths], "demos": len(self.demos),
                "samples": len(self), "demos_per_task": counts}


def source_entry(path: str | os.PathLike[str]) -> dict[str, Any]:
    """How provenance and packs name a training file: ``path`` (relative to the checkout when
    inside it), ``sha256`` and, when the file records them, ``perception_version`` (the
    evaluator refuses a model whose points another perception version made) and
    ``perception_spec`` (the ``--perception`` setting it then perceives with by default;
    comani.provenance), and ``perceived_every`` for points perceived only every K-th step
    (``comani generate --points-every K``)."""
    entry: dict[str, Any] = {"path": portable_path(path), "sha256": file_sha256(path)}
    perceived = recorded_perception(path)
    if isinstance(perceived.get("version"), int):
        entry["perception_version"] = perceived["version"]
    if isinstance(perceived.get("spec"), str):
        entry["perception_spec"] = perceived["spec"]
    if isinstance(perceived.get("perceived_every"), int):
        entry["perceived_every"] = perceived["perceived_every"]
    return entry


def file_sha256(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a file's bytes (streamed: datasets are large)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _task_filter(tasks: Iterable[Any] | None) -> dict[str, set[int]] | None:
    if tasks is None:
        return None
    if isinstance(tasks, dict):
        return {Suite.parse(k).value: {int(v) for v in vals} for k, vals in tasks.items()}
    wanted: dict[str, set[int]] = {}
    for task in tasks:
        wanted.setdefault(task.suite.value, set()).add(task.paper_index.value)
    return wanted


def to_device(batch: Any, device: torch.device | str) -> Any:
    """Move every tensor of a (nested) collated batch to ``device``."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, list | tuple):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


# ------------------------------------------------------------------------------------------
# Synthetic data in the contract's layout: for tests and smoke runs (no simulator needed).
# ------------------------------------------------------------------------------------------

#: A fixed camera-to-world transform for synthetic data: camera 1.2 m in front of and above the
#: table centre, looking back at it, so camera and world axes really differ.
SYNTHETIC_CAMERA = np.array([
    [0.0, -0.6, 0.8, 1.0],
    [-1.0, 0.0, 0.0, 0.0],
    [0.0, -0.8, -0.6, 1.6],
    [0.0, 0.0, 0.0, 1.0],
])


def _yaw_down_rotation(yaw: float) -> np.ndarray:
    """A top-down gripper (approach axis = world -z) turned by ``yaw`` about world z."""
    c, s = np.cos(yaw), np.sin(yaw)
    yaw_rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return yaw_rot @ np.diag([1.0, -1.0, -1.0])


def synthetic_demo(task: Any, length: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One scripted demo of an atomic ``task``: reach the patient, close, carry it to the goal
    the modifier names (above the target for ``on``, 0.15 m along -y for ``right``), or turn it
    a quarter turn for ``rotate``. Returns the contract's arrays (camera-frame points)."""
    from comani.sim.gripper_keypoints import gripper_keypoints
    from comani.sim.rotations import matrix_to_quat, matrix_to_rotvec

    (subtask,) = task.subtasks
    world_to_cam = np.linalg.inv(SYNTHETIC_CAMERA)
    patient0 = np.array([rng.uniform(-0.1, 0.1), rng.uniform(0.0, 0.2), 0.85])
    target0 = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.25, -0.05), 0.85])
    rotate = subtask.target is None
    goal = (patient0 if rotate else target0 + ([0, 0, 0.06] if subtask.modifier.value == "on"
                                               else [0, -0.15, 0]))
    start = np.array([-0.15, 0.0, 1.05]) + rng.normal(0, 0.01, 3)
    reach_end, close_end = length // 3, length // 2
    yaw0 = rng.uniform(-0.3, 0.3)
    patient_local = rng.uniform(-0.03, 0.03, (32, 3))
    target_local = rng.uniform(-0.05, 0.05, (32, 3)) * [1, 1, 0.2]
    pos, rot, opening, grip, patient, target = [], [], [], [], [], []
    for t in range(length + 1):  # one extra pose: actions[t] is the pose at t+1
        carry = float(np.clip((t - close_end) / max(length - close_end - 1, 1), 0, 1))
        if t < reach_end:
            tcp = start + (patient0 - start) * t / reach_end
        elif t < close_end:
            tcp = patient0.copy()
        else:
            tcp = patient0 + (goal - patient0) * carry + [0, 0, 0.08 * np.sin(np.pi * carry)]
        yaw = yaw0 + (np.pi / 2 * carry if rotate else 0.0)
        closed = t >= (reach_end + close_end) // 2
        pos.append(tcp)
        rot.append(_yaw_down_rotation(yaw))
        opening.append(0.04 if closed else 0.08)
        grip.append(1.0 if closed else -1.0)
        centre = tcp if t >= close_end else patient0
        turn = _yaw_down_rotation(yaw - yaw0) @ np.diag([1.0, -1.0, -1.0])
        patient.append(centre + patient_local @ turn.T)
        target.append(np.zeros((32, 3)) if rotate else target0 + target_local)
    pos, rot = np.array(pos), np.array(rot)

    def to_cam(points: np.ndarray) -> np.ndarray:
        return points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]

    actor = np.array([gripper_keypoints(p, r, o) for p, r, o in zip(pos, rot, opening,
                                                                     strict=True)])
    quat = np.array([matrix_to_quat(r) for r in rot])
    rotvec = np.array([matrix_to_rotvec(r) for r in rot])
    target_cam = np.zeros((length, 32, 3)) if rotate else to_cam(np.array(target))[:length]
    return {
        "actions": np.concatenate([pos[1:], rotvec[1:], np.array(grip)[1:, None]], 1),
        "states": np.zeros((length, 10)),
        "rewards": (np.arange(length) == length - 1).astype(np.float64),
        "dones": (np.arange(length) == length - 1).astype(np.int64),
        "obs/eef_pos": pos[:length],
        "obs/eef_quat": quat[:length],
        "obs/gripper_opening": np.array(opening)[:length, None],
        "obs/joint_pos": np.zeros((length, 7)),
        "obs/object_poses": np.zeros((length, 6, 7)),
        "obs/knob_angle": np.zeros((length, 1)),
        "obs/actor_points": to_cam(actor)[:length],
        "obs/patient_points": to_cam(np.array(patient))[:length],
        "obs/target_points": target_cam,
        "obs/cam_extrinsics": np.repeat(SYNTHETIC_CAMERA[None], length, 0),
        "obs/progress": np.linspace(0.0, 1.0, length),
    }


def write_synthetic_dataset(
    path: str | Path, tasks: Sequence[Any], demos_per_task: int = 2, length: int = 40,
    seed: int = 0,
) -> Path:
    """Write scripted demos of ``tasks`` (registry :class:`~comani.tasks.Task` objects) in the
    dataset contract's layout; every fifth demo goes to ``/mask/valid``, the rest to ``train``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    float32_keys = {"actions", "obs/actor_points", "obs/patient_points", "obs/target_points",
                    "obs/cam_extrinsics", "obs/progress", "obs/eef_pos", "obs/eef_quat",
                    "obs/gripper_opening", "obs/joint_pos", "obs/object_poses", "obs/knob_angle"}
    names: list[str] = []
    suite = tasks[0].suite.value
    with h5py.File(path, "w") as handle:
        data = handle.create_group("data")
        for task in tasks:
            for _ in range(demos_per_task):
                name = f"demo_{len(names)}"
                arrays = synthetic_demo(task, length, rng)
                group = data.create_group(name)
                for key, value in arrays.items():
                    group.create_dataset(
                        key, data=value.astype(np.float32) if key in float32_keys else value)
                group.attrs["num_samples"] = length
                group.attrs["model_file"] = "<mujoco/>"
                group.attrs["comani"] = DemoMeta.for_task(
                    task, init_index=len(names), source_demo=None, subtask_boundaries=[0],
                    seed=seed).to_json()
                names.append(name)
        data.attrs["total"] = len(names) * length
        data.attrs["env_args"] = json.dumps({"env_name": f"CoMani-{suite}", "type": 1,
                                             "env_kwargs": {}})
        data.attrs["comani"] = json.dumps({"version": "synthetic", "suite": suite,
                                           "scene_set_version": "synthetic"})
        valid = [n for i, n in enumerate(names) if i % 5 == 4]
        train = [n for n in names if n not in valid]
        handle.create_dataset("mask/train", data=np.array(train, dtype="S"))
        handle.create_dataset("mask/valid", data=np.array(valid or names[:1], dtype="S"))
    return path
