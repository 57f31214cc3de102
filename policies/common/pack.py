"""Training packs: the arrays GraphPoint training reads, compact enough to carry to a GPU machine.

``comani dataset pack datasets/mod.hdf5 --out datasets/mod.pack.hdf5`` selects the demos
training would (the ``train`` mask, in-distribution tasks) and writes a small HDF5 file of the
same layout that :class:`policies.common.dataset.WindowDataset` reads directly, with identical
sample order, metadata, task identity and dataset hash (``fingerprint``):

* only the arrays GraphPoint reads: entity points (actor, patient, target), ``eef_pos``,
  ``eef_quat``, ``cam_extrinsics``, ``actions`` and the ``progress`` labels;
* float16 for points, TCP pose and progress (``--precision float32`` keeps them exact); actions
  stay as generated (they define the dataset hash, and they are 6% of the bytes);
* in a float16 pack the actor's six keypoints are not stored: they are a function of the TCP
  pose, the finger opening and the camera (:func:`comani.sim.gripper_keypoints.gripper_keypoints`,
  as perception makes them), so the pack keeps ``gripper_opening`` and rebuilds them when it is
  read (:func:`rebuild_actor_points`) from the float16 pose training sees; a demo whose pose
  does not reproduce its keypoints within :data:`REBUILD_TOLERANCE_M` keeps them;
* an array that is the same in every frame of a demo (the fixed camera, a rotate task's empty
  target) is stored once with a ``repeat`` count;
* one gzip chunk per array, in the HDF5 1.10 file format (:data:`LIBVER`): the 1.8-compatible
  default spends ~3 KiB of B-tree and header per array, a quarter of a 600-demo pack;
* each demo's ``comani`` metadata verbatim (the trained tasks' subtask graphs), the source files'
  SHA-256 and perception version (the dataset entries of the checkpoint's provenance), and the
  language embeddings of the vocabulary precomputed with the text encoder, so the GPU machine
  needs no encoder, simulator or assets.

Reading back: float16 arrays return in the source dtype, constants are repeated, the actor is
rebuilt; see :func:`policies.common.dataset.read_array`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from comani import __version__
from comani.errors import CoManiValueError
from policies.common.dataset import (
    PACK_ATTR,
    PACK_FORMATS,
    REBUILT_ATTR,
    DatasetFormatError,
    WindowDataset,
    array_path,
    decode_array,
    source_entry,
)

#: 2: actor keypoints rebuilt from the TCP pose, HDF5 1.10 format, one chunk per array.
PACK_FORMAT = PACK_FORMATS[-1]
#: File format bounds: readable by HDF5 >= 1.10 (2016; any h5py 3), whose chunk indexes need no
#: B-tree for a one-chunk array.
LIBVER = ("v110", "v110")
#: What GraphPoint training reads (policies.graphpoint.training: OBS/FUTURE/START keys).
GRAPHPOINT_KEYS = ("actions", "actor_points", "patient_points", "target_points", "eef_pos",
                   "eef_quat", "cam_extrinsics", "progress")
#: Arrays stored in float16 by default: positions in metres (resolution <= 0.5 mm below 1 m,
#: <= 1 mm below 2 m), unit quaternions and progress labels in [0, 1] (<= 0.0005).
HALF_KEYS = frozenset({"actor_points", "patient_points", "target_points", "eef_pos", "eef_quat",
                       "gripper_opening", "progress"})
#: What the actor keypoints are rebuilt from (as comani.sim.perception makes actor_points).
ACTOR_POSE_KEYS = ("eef_pos", "eef_quat", "gripper_opening", "cam_extrinsics")
#: Largest difference (m) between the source's keypoints and those rebuilt from the pack's pose
#: for which the pack leaves the keypoints out: float16 rounds a position below 2 m by <= 0.5 mm
#: per axis, and the stored float16 keypoints were within 0.5 mm too.
REBUILD_TOLERANCE_M = 1e-3
PRECISIONS = ("float16", "float32")


@dataclass
class PackReport:
    path: Path
    demos: int
    frames: int
    bytes: int
    #: Demos whose actor keypoints the pack rebuilds from the TCP pose instead of storing them.
    actor_rebuilt: int
    sources: list[dict[str, str]]
    fingerprint: str


def write_pack(sources: Sequence[str | Path], out: str | Path, *, split: str | None = "train",
               include_ood: bool = False, exclude_ood_anywhere: bool = False,
               precision: str = "float16",
               text_encoder: str = "minilm", keys: Sequence[str] = GRAPHPOINT_KEYS,
               compress: bool = True) -> PackReport:
    """Pack the demos training would select from ``sources`` into ``out`` (see module doc).

    The demos are loaded (and so checked: readable, shapes, finite values) with the same
    :class:`WindowDataset` selection training uses; the pack's fingerprint equals the sources'.
    """
    if precision not in PRECISIONS:
        raise CoManiValueError(f"--precision {precision!r}; choose {' or '.join(PRECISIONS)}")
    out = Path(out)
    paths = [Path(p) for p in sources]
    if any(p.resolve() == out.resolve() for p in paths):
        raise CoManiValueError(f"--out {out} is one of the inputs; write the pack to a new file")
    obs_keys = [k for k in keys if k != "progress"]
    dataset = WindowDataset(paths, obs_keys=obs_keys, future_keys=(), split=split, n_obs=1,
                            include_ood=include_ood, exclude_ood_anywhere=exclude_ood_anywhere)
    if dataset.packs:
        raise CoManiValueError("the inputs include a pack; pack the original .hdf5 datasets")
    if max(dataset.window_every) > 1:
        raise CoManiValueError("the inputs store some of these keys at every N-th step only "
                               "(add-obs --every); a pack holds every step: pack a dataset "
                               "rendered without --every")
    source_list = [source_entry(p) for p in paths]
    source_index = {str(p): i for i, p in enumerate(paths)}
    language = _language_table(dataset, text_encoder)
    header = {"format": PACK_FORMAT, "comani": __version__, "split": split,
              "include_ood": include_ood, "exclude_ood_anywhere": exclude_ood_anywhere,
              "precision": precision, "keys": list(keys),
              "sources": source_list, "text_encoder": text_encoder,
              "fingerprint": dataset.fingerprint()}
    options = {"compression": "gzip", "compression_opts": 4, "shuffle": True} if compress else {}
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".tmp")
    frames = rebuilt = 0
    try:
        with h5py.File(partial, "w", libver=LIBVER) as handle:
            handle.attrs[PACK_ATTR] = json.dumps(header)
            data = handle.create_group("data")
            order = []
            open_sources = {i: h5py.File(p, "r") for i, p in enumerate(paths)}
            try:
                for index, info in enumerate(dataset.demos):
                    name = f"demo_{index}"
                    source_group = open_sources[info.file_index][f"data/{info.group}"]
                    group = data.create_group(name)
                    group.attrs["comani"] = source_group.attrs["comani"]
                    group.attrs["num_samples"] = info.length
                    group.attrs["source_name"] = info.name
                    group.attrs["source_index"] = source_index[info.source]
                    arrays = dict(dataset._arrays[index])
                    for key in keys:
                        if key not in arrays:
                            raise DatasetFormatError(f"{info.source}:{info.name} has no "
                                                     f"'{array_path(key)}' to pack")
                    encoded = {key: _encode_array(key, arrays[key], precision) for key in keys}
                    if precision == "float16" and _actor_from_pose(encoded, arrays,
                                                                   source_group):
                        rebuilt += 1
                    for key, (stored, attrs) in encoded.items():
                        _write_array(group, key, stored, attrs, options)
                    order.append(name)
                    frames += info.length
            finally:
                for handle_ in open_sources.values():
                    handle_.close()
            handle.create_dataset("order", data=np.array(order, dtype="S"))
            words = sorted(language)
            lang = handle.create_group("language")
            lang.attrs["encoder"] = text_encoder
            lang.create_dataset("texts", data=np.array([w.encode() for w in words], dtype="S"))
            lang.create_dataset("vectors", data=np.stack([language[w] for w in words])
                                .astype(np.float32))
            data.attrs["total"] = frames
        partial.replace(out)
    finally:
        partial.unlink(missing_ok=True)
    return PackReport(out, len(dataset.demos), frames, out.stat().st_size, rebuilt, source_list,
                      header["fingerprint"])


def _encode_array(key: str, array: np.ndarray, precision: str) -> tuple[np.ndarray, dict[str, Any]]:
    """What the pack stores for ``array`` and the attributes that decode it (read_array)."""
    stored, attrs = array, {}
    if len(array) > 1 and (array == array[:1]).all():  # constant over the demo: once
        stored, attrs["repeat"] = array[:1], len(array)
    if precision == "float16" and key in HALF_KEYS and array.dtype.kind == "f":
        half = stored.astype(np.float16)
        if np.isfinite(half).all():  # values beyond float16's range stay as they are
            stored, attrs["dtype"] = half, str(array.dtype)
    return stored, attrs


def _write_array(group: h5py.Group, key: str, stored: np.ndarray, attrs: dict[str, Any],
                 options: dict[str, Any]) -> None:
    chunked = {"chunks": stored.shape, **options} if options and stored.size > 1 else {}
    dataset = group.create_dataset(array_path(key), data=stored, **chunked)
    dataset.attrs.update(attrs)


def _actor_from_pose(encoded: dict[str, tuple[np.ndarray, dict[str, Any]]],
                     arrays: Mapping[str, np.ndarray], source_group: h5py.Group) -> bool:
    """Replace the encoded actor keypoints by an empty marker (plus ``gripper_opening``) when
    the pose, as the pack stores it, rebuilds them within :data:`REBUILD_TOLERANCE_M`."""
    opening_path = array_path("gripper_opening")
    if "actor_points" not in encoded or opening_path not in source_group or any(
            key not in encoded for key in ACTOR_POSE_KEYS if key != "gripper_opening"):
        return False
    actor = arrays["actor_points"]
    opening = np.asarray(source_group[opening_path][()])
    if opening.shape != (len(actor), 1) or not np.isfinite(opening).all():
        return False
    pose = {key: encoded[key] for key in ACTOR_POSE_KEYS if key != "gripper_opening"}
    pose["gripper_opening"] = _encode_array("gripper_opening", opening, "float16")
    decoded = {key: decode_array(stored, attrs) for key, (stored, attrs) in pose.items()}
    error = np.abs(rebuild_actor_points(decoded) - actor).max()
    if not error <= REBUILD_TOLERANCE_M:
        return False
    encoded["gripper_opening"] = pose["gripper_opening"]
    marker = np.zeros((0, *actor.shape[1:]), actor.dtype)
    encoded["actor_points"] = (marker, {REBUILT_ATTR: "comani.sim.gripper_keypoints"})
    return True


def rebuild_actor_points(pose: Mapping[str, np.ndarray]) -> np.ndarray:
    """(T, 6, 3) camera-frame gripper keypoints from a demo's ``ACTOR_POSE_KEYS`` arrays.

    The geometry is :func:`comani.sim.gripper_keypoints.reference_keypoints`, placed at the TCP
    pose as ``gripper_keypoints`` does and moved into the camera frame as
    ``CameraModel.world_to_camera`` does (perception's ``actor_points``), batched over frames;
    imports no simulator (rotations fall back to numpy without MuJoCo).
    """
    from comani.sim.gripper_keypoints import reference_keypoints
    from comani.sim.rotations import _numpy_quat_to_matrix  # batched: (4, T) -> (3, 3, T)

    position = np.asarray(pose["eef_pos"], dtype=float)
    quat = np.asarray(pose["eef_quat"], dtype=float)
    quat = quat / np.linalg.norm(quat, axis=-1, keepdims=True)  # unit again after float16
    rotation = np.moveaxis(_numpy_quat_to_matrix(quat.T), -1, 0)
    openings, which = np.unique(np.asarray(pose["gripper_opening"], dtype=float).reshape(-1),
                                return_inverse=True)
    local = np.stack([reference_keypoints(o) for o in openings])[which.reshape(-1)]
    world = local @ rotation.transpose(0, 2, 1) + position[:, None]
    camera = np.asarray(pose["cam_extrinsics"], dtype=float)
    return (world - camera[:, None, :3, 3]) @ camera[:, :3, :3]


def _language_table(dataset: WindowDataset, encoder_name: str) -> dict[str, np.ndarray]:
    """Embeddings of every word and instruction GraphPoint conditions on (the registry's
    closed vocabulary, as training builds it, plus the data's own strings)."""
    from policies.common.language import get_text_encoder
    from policies.graphpoint.training import registry_vocabulary

    encoder = get_text_encoder(encoder_name)
    words = sorted(set(registry_vocabulary()) | set(dataset.vocabulary()))
    return dict(zip(words, encoder.encode(words), strict=True))


def describe(report: PackReport) -> str:
    """One line for the CLI."""
    return (f"packed {report.demos} demos ({report.frames} frames; actor keypoints rebuilt "
            f"from the TCP pose in {report.actor_rebuilt}) from "
            f"{len(report.sources)} file(s) into {report.path}: "
            f"{report.bytes / 2**20:.2f} MiB ({report.bytes / max(report.frames, 1):.0f} B per "
            f"frame), dataset hash {report.fingerprint}")
