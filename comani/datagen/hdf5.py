"""CoMani datasets: robomimic's HDF5 layout plus CoMani metadata (see ``docs/datagen.md``).

Everyone (the generator, ``comani dataset``, every trainer) reads and writes through this module,
so the layout is defined once::

    /data                 attrs env_args (JSON), total (samples), comani (JSON: version, suite,
                          scene_set_version, ...)
    /data/demo_<i>        attrs num_samples, model_file (MJCF), comani (JSON: task, subtask,
                          init_index, source_demo, subtask_boundaries, seed, ...)
        actions (T,7) float32, states (T,S) float64, rewards (T,), dones (T,), obs/<key> (T,...)
    /mask/train, /mask/valid   demo names as bytes

An optional (large) observation may be stored at every N-th step only (``comani dataset add-obs
--every N``): ``obs/<key>`` then holds the steps 0, N, 2N, ... (``ceil(T / N)`` rows) and its
``frame_every`` attribute says N (:func:`frame_every`); readers that need a frame of every step
(the LeRobot export) leave such a key out, and the trainers cut windows at those steps only.

A demo's ``comani`` attribute is defined by :class:`DemoMeta` (``to_attrs``/``from_attrs``),
which the generator, the trainers' loader and the test fixtures share; :class:`Demo` carries it
as the stored dict.

A writer fills a temporary file and renames it into place only when complete, so a file that
exists under its final name was closed properly; a crash leaves at most a ``*.tmp`` file.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from comani.errors import CoManiError
from comani.protocol import RGB_KEYS
from comani.tasks import SCENE_OBJECTS, PaperIndex, Suite, Task, get_task

#: Bumped whenever the layout changes incompatibly.
FORMAT_VERSION = "1.0"

#: Observation keys every demo carries, with the per-step shape (``None`` = any size).
REQUIRED_OBS: dict[str, tuple[int, ...]] = {
    "eef_pos": (3,),
    "eef_quat": (4,),
    "gripper_opening": (1,),
    "joint_pos": (7,),
    "object_poses": (6, 7),
    "knob_angle": (1,),
    "actor_points": (6, 3),
    "patient_points": (32, 3),
    "target_points": (32, 3),
    "cam_extrinsics": (4, 4),
    "progress": (),
}
#: Row order of ``obs/object_poses`` (also written to the file's ``comani`` attribute).
OBJECT_NAMES = tuple(e.value for e in SCENE_OBJECTS)
#: Observation keys written only when asked for (they are large).
OPTIONAL_OBS = ("rgb", "front_rgb", "wrist_rgb", "depth", "scene_points")
#: Attribute of an ``obs/<key>`` array stored at every N-th step only (N > 1; absent: every step).
FRAME_EVERY_ATTR = "frame_every"
#: Keys of each demo's ``comani`` attribute.
DEMO_META_KEYS = ("suite", "paper_index", "code_id", "instruction", "subtask", "init_index",
                  "source_demo", "subtask_boundaries", "seed")
_COMPRESSED = set(OPTIONAL_OBS)


class DatasetError(CoManiError, ValueError):
    """A dataset file that cannot be read, or that breaks the layout; says which file and why."""


@dataclass
class Demo:
    """One demonstration in memory, exactly as stored."""

    actions: np.ndarray  # (T, 7)
    states: np.ndarray  # (T, S)
    obs: dict[str, np.ndarray]
    meta: dict[str, Any]  # the demo's ``comani`` attribute
    model_file: str = ""
    rewards: np.ndarray | None = None
    dones: np.ndarray | None = None
    name: str = ""
    #: Optional observations stored at every N-th step only: key -> N (see the module doc).
    obs_every: dict[str, int] = field(default_factory=dict)

    @property
    def num_samples(self) -> int:
        return len(self.actions)

    def obs_rows(self, key: str) -> int:
        """How many rows ``obs/<key>`` has: one per step, or per N-th step (0, N, 2N, ...)."""
        return stored_rows(self.num_samples, self.obs_every.get(key, 1))

    def __post_init__(self) -> None:
        n = len(self.actions)
        if self.rewards is None:
            self.rewards = np.zeros(n)
            if n:
                self.rewards[-1] = 1.0
        if self.dones is None:
            self.dones = np.zeros(n, dtype=np.int64)
            if n:
                self.dones[-1] = 1


@dataclass(frozen=True)
class DemoMeta:
    """A demo's ``comani`` attribute, typed: the one definition the writers and readers share.

    ``to_attrs`` gives the JSON dict exactly as stored (key order included, so a rewritten file
    hashes the same) and ``from_attrs`` reads it back; keys beyond :data:`DEMO_META_KEYS`
    (``slot``, ``generation``, ``mimicgen``, ...) travel unchanged in ``extra``.
    """

    suite: str
    paper_index: int
    code_id: int
    instruction: str
    action: str
    modifier: str
    patient: str
    target: str | None  # None when the subtask has none (rotate)
    init_index: int
    source_demo: str | None
    subtask_boundaries: tuple[int, ...]
    seed: int
    extra: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def for_task(cls, task: Task, *, init_index: int, source_demo: str | None,
                 subtask_boundaries: Sequence[int], seed: int, **extra: Any) -> DemoMeta:
        """The metadata of a demo of an atomic task (both the paper index and code ID)."""
        (subtask,) = task.subtasks
        graph = subtask.to_dict()
        return cls(suite=task.suite.value, paper_index=task.paper_index.value,
                   code_id=task.code_id.value, instruction=task.instruction,
                   action=str(graph["action"]), modifier=str(graph["modifier"]),
                   patient=str(graph["patient"]),
                   target=None if graph["target"] is None else str(graph["target"]),
                   init_index=int(init_index), source_demo=source_demo,
                   subtask_boundaries=tuple(int(b) for b in subtask_boundaries),
                   seed=int(seed), extra=dict(extra))

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any]) -> DemoMeta:
        """Read a stored attribute; :class:`DatasetError` says which keys are missing or bad."""
        missing = [k for k in DEMO_META_KEYS if k not in attrs]
        if missing:
            raise DatasetError(f"comani attrs lack {missing}")
        try:
            subtask = attrs["subtask"]
            source_demo = attrs["source_demo"]
            return cls(
                suite=str(attrs["suite"]), paper_index=int(attrs["paper_index"]),
                code_id=int(attrs["code_id"]), instruction=str(attrs["instruction"]),
                action=str(subtask["action"]), modifier=str(subtask["modifier"]),
                patient=str(subtask["patient"]),
                target=None if subtask.get("target") is None else str(subtask["target"]),
                init_index=int(attrs["init_index"]),
                source_demo=None if source_demo is None else str(source_demo),
                subtask_boundaries=tuple(int(b) for b in attrs["subtask_boundaries"] or ()),
                seed=int(attrs["seed"]),
                extra={k: v for k, v in attrs.items() if k not in DEMO_META_KEYS})
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise DatasetError(f"comani attrs are malformed ({type(exc).__name__}: {exc})") \
                from exc

    @classmethod
    def from_json(cls, text: str | bytes) -> DemoMeta:
        """Read the JSON string of a demo group's ``comani`` attribute."""
        try:
            attrs = json.loads(text)
        except json.JSONDecodeError as exc:
            raise DatasetError(f"comani attrs are not valid JSON ({exc})") from exc
        if not isinstance(attrs, Mapping):
            raise DatasetError(f"comani attrs are a JSON {type(attrs).__name__}, not an object")
        return cls.from_attrs(attrs)

    def to_attrs(self) -> dict[str, Any]:
        """The JSON dict as stored, in the stored key order."""
        attrs: dict[str, Any] = {
            "suite": self.suite,
            "paper_index": self.paper_index,
            "code_id": self.code_id,
            "instruction": self.instruction,
            "subtask": {"action": self.action, "modifier": self.modifier,
                        "patient": self.patient, "target": self.target},
            "init_index": self.init_index,
            "source_demo": self.source_demo,
            "subtask_boundaries": list(self.subtask_boundaries),
            "seed": self.seed,
        }
        attrs.update(self.extra)
        return attrs

    def to_json(self) -> str:
        return json.dumps(self.to_attrs())

    def task(self) -> Task:
        """The registry task the demo shows (``ValueError``/``KeyError`` if it has none)."""
        suite = Suite.parse(self.suite)
        return get_task(suite, PaperIndex(suite, self.paper_index))


def demo_meta(task: Task, *, init_index: int, source_demo: str, subtask_boundaries: Sequence[int],
              seed: int, **extra: Any) -> dict[str, Any]:
    """A demo's ``comani`` attribute for an atomic task, as the dict :class:`Demo` carries."""
    return DemoMeta.for_task(task, init_index=init_index, source_demo=source_demo,
                             subtask_boundaries=subtask_boundaries, seed=seed,
                             **extra).to_attrs()


def progress_labels(length: int) -> np.ndarray:
    """Subtask progress in [0, 1], linear in time (0 at the first step, 1 at the last)."""
    if length <= 1:
        return np.ones(length, dtype=np.float32)
    return np.linspace(0.0, 1.0, length, dtype=np.float32)


def stored_rows(steps: int, every: int) -> int:
    """Rows of an observation stored at steps 0, ``every``, 2 ``every``, ... of ``steps``."""
    return -(-int(steps) // int(every))


def frame_every(array: h5py.Dataset) -> int:
    """N for an ``obs/<key>`` array stored at every N-th step (1: every step)."""
    value = array.attrs.get(FRAME_EVERY_ATTR, 1)
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise DatasetError(f"{array.file.filename}:{array.name} has {FRAME_EVERY_ATTR}="
                           f"{value!r}, not a step count >= 1; re-render it with `comani "
                           "dataset add-obs`")
    return int(value)


def check_demo(demo: Demo, where: str = "demo") -> None:
    """Raise :class:`DatasetError` if ``demo`` does not fit the layout."""
    n = demo.num_samples
    problems = []
    if n == 0:
        problems.append("has no steps")
    if demo.actions.ndim != 2 or demo.actions.shape[1] != 7:
        problems.append(f"actions have shape {demo.actions.shape}, expected (T, 7)")
    if demo.states.ndim != 2 or len(demo.states) != n:
        problems.append(f"states have shape {demo.states.shape}, expected ({n}, S)")
    for key, shape in REQUIRED_OBS.items():
        if key not in demo.obs:
            problems.append(f"obs/{key} is missing")
        elif demo.obs[key].shape != (n, *shape):
            problems.append(f"obs/{key} has shape {demo.obs[key].shape}, expected {(n, *shape)}")
    for key, every in demo.obs_every.items():
        if key not in OPTIONAL_OBS or int(every) < 1:
            problems.append(f"obs/{key} is stored every {every} steps; only the optional "
                            f"observations ({', '.join(OPTIONAL_OBS)}) may skip steps (N >= 1)")
    for key, value in demo.obs.items():
        if key not in REQUIRED_OBS and len(value) != demo.obs_rows(key):
            every = demo.obs_every.get(key, 1)
            expected = (f"{n}" if every == 1 else
                        f"{demo.obs_rows(key)} (steps 0, {every}, ... of {n})")
            problems.append(f"obs/{key} has {len(value)} steps, expected {expected}")
    try:
        DemoMeta.from_attrs(demo.meta)
    except DatasetError as exc:
        problems.append(str(exc))
    if problems:
        raise DatasetError(f"{where}: " + "; ".join(problems))


class DatasetWriter:
    """Writes demos into ``path`` atomically (temporary file, renamed on a clean close)."""

    def __init__(self, path: str | os.PathLike, *, env_args: Mapping[str, Any], suite: str,
                 scene_set_version: str, extra_meta: Mapping[str, Any] | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        self._file = h5py.File(self._tmp, "w")
        self._data = self._file.create_group("data")
        self._data.attrs["env_args"] = json.dumps(dict(env_args))
        meta = {"version": FORMAT_VERSION, "suite": suite, "scene_set_version": scene_set_version,
                "object_names": list(OBJECT_NAMES)}
        meta.update(extra_meta or {})
        self._data.attrs["comani"] = json.dumps(meta)
        self._total = 0
        self._names: list[str] = []
        self._valid: list[str] = []

    def add(self, demo: Demo, *, valid: bool = False) -> str:
        """Append one demo; returns its name (``demo_<i>``, numbered in insertion order)."""
        name = f"demo_{len(self._names)}"
        check_demo(demo, f"{self.path}:{name}")
        group = self._data.create_group(name)
        group.attrs["num_samples"] = demo.num_samples
        group.attrs["model_file"] = demo.model_file
        group.attrs["comani"] = json.dumps(demo.meta)
        group.create_dataset("actions", data=np.asarray(demo.actions, dtype=np.float32))
        group.create_dataset("states", data=np.asarray(demo.states, dtype=np.float64))
        group.create_dataset("rewards", data=np.asarray(demo.rewards, dtype=np.float64))
        group.create_dataset("dones", data=np.asarray(demo.dones, dtype=np.int64))
        obs = group.create_group("obs")
        for key, value in demo.obs.items():
            stored = _stored(key, value)
            array = obs.create_dataset(key, data=stored, **_layout(key, stored))
            if demo.obs_every.get(key, 1) > 1:
                array.attrs[FRAME_EVERY_ATTR] = int(demo.obs_every[key])
        self._total += demo.num_samples
        self._names.append(name)
        if valid:
            self._valid.append(name)
        return name

    def close(self) -> Path:
        """Write the totals and masks, then move the file into place."""
        self._data.attrs["total"] = self._total
        masks = self._file.create_group("mask")
        train = [n for n in self._names if n not in set(self._valid)]
        masks.create_dataset("train", data=np.array(train, dtype="S"))
        masks.create_dataset("valid", data=np.array(self._valid, dtype="S"))
        self._file.flush()
        self._file.close()
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Drop the half-written file (the final path is left as it was)."""
        try:
            self._file.close()
        finally:
            self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type: object, *_: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _layout(key: str, value: np.ndarray) -> dict[str, Any]:
    """How an ``obs`` array is laid out on disk: the large ones (images, clouds) compressed in
    one chunk per frame, since training reads a window's few frames at a time. h5py's automatic
    chunks (26 frames x 32 x 32 x 1 for a 128² image) made reading one image decompress 48
    chunks and 26 frames of each: a third of ACT's training step on the full Mod set."""
    if key not in _COMPRESSED:
        return {}
    return {"compression": "lzf",
            "chunks": (1, *value.shape[1:]) if value.ndim >= 2 and len(value) else True}


def _stored(key: str, value: np.ndarray) -> np.ndarray:
    """Observations are stored as float32 (images as uint8): half the size, ample precision."""
    value = np.asarray(value)
    if key in RGB_KEYS:
        return value.astype(np.uint8)
    return value.astype(np.float32) if value.dtype.kind == "f" else value


def _demo_sort_key(name: str) -> tuple[int, str]:
    tail = name.rpartition("_")[2]
    return (int(tail), name) if tail.isdigit() else (1 << 62, name)


class Dataset:
    """Read access to a CoMani HDF5 file, with errors that name the file and the fix."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise DatasetError(f"{self.path}: no such dataset file; create it with "
                               "`comani generate --suite SUITE --out PATH`")
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as exc:
            raise DatasetError(
                f"{self.path} is not a readable HDF5 file ({exc}); it is probably truncated or "
                "corrupt: delete it and rerun `comani generate` with the same --out (finished "
                "demos are kept in its .parts folder and are merged again)"
            ) from exc
        if "data" not in self._file:
            self.close()
            raise DatasetError(f"{self.path} has no /data group: not a robomimic-layout dataset")
        data = self._file["data"]
        try:
            self.env_args: dict[str, Any] = json.loads(data.attrs.get("env_args", "{}"))
            self.meta: dict[str, Any] = json.loads(data.attrs.get("comani", "{}"))
        except json.JSONDecodeError as exc:
            self.close()
            raise DatasetError(f"{self.path}: /data attrs are not valid JSON ({exc})") from exc
        self.names: list[str] = sorted((k for k in data if k.startswith("demo")),
                                       key=_demo_sort_key)

    @property
    def total(self) -> int:
        return int(self._file["data"].attrs.get("total", 0))

    def mask(self, name: str) -> list[str]:
        """Names in a filter key (``train``/``valid``); empty when the file has none."""
        if "mask" not in self._file or name not in self._file["mask"]:
            return []
        names = self._file["mask"][name][()]
        return [n.decode() if isinstance(n, bytes) else str(n) for n in names]

    def demo_meta(self, name: str) -> dict[str, Any]:
        return json.loads(self._group(name).attrs.get("comani", "{}"))

    def num_samples(self, name: str) -> int:
        return int(self._group(name).attrs["num_samples"])

    def demo(self, name: str, obs_keys: Sequence[str] | None = None) -> Demo:
        """Load one demo (all observation keys, or only ``obs_keys``)."""
        group = self._group(name)
        try:
            obs_group = group["obs"]
            keys = list(obs_group) if obs_keys is None else list(obs_keys)
            obs = {k: obs_group[k][()] for k in keys}
            every = {k: frame_every(obs_group[k]) for k in keys}
            return Demo(actions=group["actions"][()], states=group["states"][()], obs=obs,
                        meta=json.loads(group.attrs.get("comani", "{}")),
                        model_file=str(group.attrs.get("model_file", "")),
                        rewards=group["rewards"][()], dones=group["dones"][()], name=name,
                        obs_every={k: n for k, n in every.items() if n > 1})
        except (KeyError, OSError) as exc:
            raise DatasetError(f"{self.path}:{name} cannot be read ({exc}); the file is damaged "
                               "or was written by another tool; `comani dataset verify` checks "
                               "every demo") from exc

    def demos(self, obs_keys: Sequence[str] | None = None) -> Iterator[Demo]:
        for name in self.names:
            yield self.demo(name, obs_keys)

    def check(self) -> list[str]:
        """Every layout problem in the file (empty when it conforms)."""
        problems = []
        for key in ("env_args", "total", "comani"):
            if key not in self._file["data"].attrs:
                problems.append(f"/data lacks attribute {key}")
        total = 0
        for name in self.names:
            try:
                demo = self.demo(name)
                check_demo(demo, name)
                if self.num_samples(name) != demo.num_samples:
                    problems.append(f"{name}: num_samples {self.num_samples(name)} != "
                                    f"{demo.num_samples} actions")
                total += demo.num_samples
            except DatasetError as exc:
                problems.append(str(exc))
        if "total" in self._file["data"].attrs and total != self.total:
            problems.append(f"/data total {self.total} != sum of num_samples {total}")
        listed = set(self.mask("train")) | set(self.mask("valid"))
        if listed - set(self.names):
            problems.append(f"masks name missing demos {sorted(listed - set(self.names))}")
        return problems

    def _group(self, name: str) -> h5py.Group:
        try:
            return self._file["data"][name]
        except KeyError:
            raise DatasetError(f"{self.path} has no demo {name!r}; it holds "
                               f"{len(self.names)} demos (demo_0..)") from None

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> Dataset:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


def recorded_perception(path: str | os.PathLike) -> dict[str, Any]:
    """How a dataset's entity points were perceived: ``env_args["perception"]`` (version, views,
    point mode, ...), written since perception v2; empty when the file does not say (datasets of
    perception v1, synthetic test data). Reads only the attributes, not the demos."""
    with h5py.File(path, "r") as handle:
        data = handle.get("data")
        raw = data.attrs.get("env_args", "{}") if data is not None else "{}"
    try:
        perception = json.loads(raw).get("perception")
    except (json.JSONDecodeError, AttributeError):
        return {}
    return dict(perception) if isinstance(perception, Mapping) else {}


def open_dataset(path: str | os.PathLike) -> Dataset:
    return Dataset(path)


@dataclass
class TaskSummary:
    """What ``comani dataset info`` prints per task."""

    suite: str
    paper_index: int
    code_id: int
    instruction: str
    demos: int = 0
    lengths: list[int] = field(default_factory=list)
    valid: int = 0

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.lengths)) if self.lengths else 0.0


def summarize(dataset: Dataset) -> list[TaskSummary]:
    """Per-task demo counts and lengths, in (suite, paper index) order."""
    valid = set(dataset.mask("valid"))
    rows: dict[tuple[str, int], TaskSummary] = {}
    for name in dataset.names:
        meta = dataset.demo_meta(name)
        key = (meta.get("suite", "?"), int(meta.get("paper_index", -1)))
        row = rows.setdefault(key, TaskSummary(key[0], key[1], int(meta.get("code_id", -1)),
                                               str(meta.get("instruction", ""))))
        row.demos += 1
        row.lengths.append(dataset.num_samples(name))
        row.valid += name in valid
    return [rows[k] for k in sorted(rows)]
