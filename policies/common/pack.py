"""Training packs: the arrays GraphPoint training reads, compact enough to carry to a GPU machine.

``comani dataset pack datasets/mod.hdf5 --out datasets/mod.pack.hdf5`` selects the demos
training would (the ``train`` mask, in-distribution tasks) and writes a small HDF5 file of the
same layout that :class:`policies.common.dataset.WindowDataset` reads directly, with identical
sample order, metadata, task identity and dataset hash (``fingerprint``):

* only the arrays GraphPoint reads: entity points (actor, patient, target), ``eef_pos``,
  ``eef_quat``, ``cam_extrinsics``, ``actions`` and the ``progress`` labels;
* float16 for points, TCP pose and progress (``--precision float32`` keeps them exact); actions
  stay as generated (they define the dataset hash, and they are 6% of the bytes);
* an array that is the same in every frame of a demo (the fixed camera, a rotate task's empty
  target) is stored once with a ``repeat`` count;
* each demo's ``comani`` metadata verbatim (the trained tasks' subtask graphs), the source files'
  SHA-256 (the leakage guard's dataset hashes), and the language embeddings of the vocabulary
  precomputed with the text encoder, so the GPU machine needs no encoder, simulator or assets.

Reading back: float16 arrays return in the source dtype, constants are repeated; see
:func:`policies.common.dataset.read_array`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from comani import __version__
from comani.errors import CoManiValueError
from policies.common.dataset import (
    PACK_ATTR,
    DatasetFormatError,
    WindowDataset,
    array_path,
    file_sha256,
)

PACK_FORMAT = 1
#: What GraphPoint training reads (policies.graphpoint.training: OBS/FUTURE/START keys).
GRAPHPOINT_KEYS = ("actions", "actor_points", "patient_points", "target_points", "eef_pos",
                   "eef_quat", "cam_extrinsics", "progress")
#: Arrays stored in float16 by default: positions in metres (resolution <= 0.5 mm below 1 m,
#: <= 1 mm below 2 m), unit quaternions and progress labels in [0, 1] (<= 0.0005).
HALF_KEYS = frozenset({"actor_points", "patient_points", "target_points", "eef_pos", "eef_quat",
                       "progress"})
PRECISIONS = ("float16", "float32")


@dataclass
class PackReport:
    path: Path
    demos: int
    frames: int
    bytes: int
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
    dataset = WindowDataset(paths, obs_keys=obs_keys, future_keys=(), split=split,
                            include_ood=include_ood, exclude_ood_anywhere=exclude_ood_anywhere)
    if dataset.packs:
        raise CoManiValueError("the inputs include a pack; pack the original .hdf5 datasets")
    source_list = [{"path": str(p), "sha256": file_sha256(p)} for p in paths]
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
    frames = 0
    try:
        with h5py.File(partial, "w") as handle:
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
                        _write_array(group, key, arrays[key], precision, options)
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
    return PackReport(out, len(dataset.demos), frames, out.stat().st_size, source_list,
                      header["fingerprint"])


def _write_array(group: h5py.Group, key: str, array: np.ndarray, precision: str,
                 options: dict[str, Any]) -> None:
    stored, attrs = array, {}
    if len(array) > 1 and (array == array[:1]).all():  # constant over the demo: once
        stored, attrs["repeat"] = array[:1], len(array)
    if precision == "float16" and key in HALF_KEYS and array.dtype.kind == "f":
        half = stored.astype(np.float16)
        if np.isfinite(half).all():  # values beyond float16's range stay as they are
            stored, attrs["dtype"] = half, str(array.dtype)
    chunked = options if stored.size > 1 else {}
    dataset = group.create_dataset(array_path(key), data=stored, **chunked)
    dataset.attrs.update(attrs)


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
    return (f"packed {report.demos} demos ({report.frames} frames) from "
            f"{len(report.sources)} file(s) into {report.path}: "
            f"{report.bytes / 2**20:.2f} MiB ({report.bytes / max(report.frames, 1):.0f} B per "
            f"frame), dataset hash {report.fingerprint}")
