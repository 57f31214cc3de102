"""Training provenance, as training writes it: which tasks (as subtask graphs) and which
dataset files (by SHA-256) a model saw (:func:`dataset_provenance`), and the warnings
``comani train`` prints about them (:func:`training_leakage_warnings`).

Reading it back, the sidecar format and the evaluation's leakage guard are the benchmark's
(:mod:`comani.provenance`, re-exported here so older imports keep working); the graph logic is
:mod:`comani.tasks.leakage`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from comani.provenance import (  # noqa: F401  (re-exported: older imports)
    SIDECAR_SUFFIX,
    UNTRAINED_POLICIES,
    checkpoint_provenance,
    guard,
    portable_path,
    provenance_summary,
    record_fields,
    sha256_of,
    sidecar_path,
    write_sidecar,
)
from comani.tasks import Split
from comani.tasks.leakage import merge_provenance, ood_elsewhere, trained_tasks_from_demos

if TYPE_CHECKING:
    from comani.datagen.hdf5 import DemoMeta


def dataset_provenance(dataset: Any, init_from: Mapping[str, Any] | None = None
                       ) -> dict[str, Any] | None:
    """Provenance of a training run on ``dataset`` (a :class:`WindowDataset`: its selected
    demos and files), merged with a warm start's; None for datasets without demo metadata."""
    demos, paths = getattr(dataset, "demos", None), getattr(dataset, "paths", None)
    if demos is None or paths is None:
        return None
    # a training pack names the HDF5 files it was packed from (WindowDataset.source_datasets)
    sources = getattr(dataset, "source_datasets", None)
    # paths relative to the checkout, as records name checkpoints: a shipped model must not
    # carry the trainer's home directory, and the hash identifies the file anyway
    # (source_entry makes them so; packs written before it hold absolute paths)
    datasets = (sources() if callable(sources) else
                [{"path": portable_path(p), "sha256": sha256_of(p)} for p in paths])
    datasets = [{**d, "path": portable_path(d["path"])} if Path(d["path"]).is_absolute()
                else dict(d) for d in datasets]
    own = {"trained_tasks": trained_tasks_from_demos(demos), "datasets": datasets}
    if init_from is None:
        return own
    earlier = init_from.get("provenance")
    if earlier is None and init_from.get("path"):  # an older checkpoint with a sidecar
        earlier = checkpoint_provenance(init_from["path"])
    return merge_provenance(own, earlier)


def _training_demo_metas(paths: Iterable[str | Path]) -> list[DemoMeta]:
    """The ``comani`` metadata of every demo a training run would use (OOD demos of their own
    suite are skipped, as the dataset loader does by default)."""
    import h5py

    from comani.datagen.hdf5 import DatasetError, DemoMeta

    metas = []
    for path in paths:
        with h5py.File(path, "r") as handle:
            for group in handle["data"].values():
                try:
                    meta = DemoMeta.from_json(group.attrs["comani"])
                except (KeyError, DatasetError):
                    continue  # the loader names the broken demo; nothing to warn about here
                if meta.task().split is Split.ID:
                    metas.append(meta)
    return metas


def training_leakage_warnings(paths: Iterable[str | Path]) -> list[str]:
    """Each trained task of the data that is OOD in some suite (``"Act ID 1 = Mod OOD 13
    (put/right bowl → stove)"``); ``comani train`` warns about them, or says it leaves them
    out."""
    trained = trained_tasks_from_demos(_training_demo_metas(paths))
    return ood_elsewhere({"trained_tasks": trained})


def _recorded_perceptions(path: str | Path) -> list[dict[str, Any]]:
    """How the points of ``path`` were perceived, one entry per source file (a pack names the
    files it was packed from), in :func:`policies.common.dataset.source_entry`'s keys."""
    import h5py

    from comani.datagen.hdf5 import recorded_perception
    from policies.common.dataset import read_pack_header

    with h5py.File(path, "r") as handle:
        pack = read_pack_header(handle)
    if pack is not None:
        return [dict(source) for source in pack["sources"]]
    perceived = recorded_perception(path)
    return [{"perception_version": perceived.get("version"),
             "perceived_every": perceived.get("perceived_every")}]


def training_perception_warnings(paths: Iterable[str | Path]) -> list[str]:
    """One line per training file whose points another perception version made than this
    CoMani's (``comani evaluate`` refuses the model it trains); files that do not record a
    version (perception v1, synthetic data) pass unremarked."""
    from comani.sim.perception_spec import PERCEPTION_VERSION

    lines = []
    for path in paths:
        versions = {s.get("perception_version") for s in _recorded_perceptions(path)}
        stale = sorted(v for v in versions if isinstance(v, int) and v != PERCEPTION_VERSION)
        if stale:
            lines.append(f"{path} holds points of perception "
                         f"{', '.join(f'v{v}' for v in stale)}, this CoMani perceives with "
                         f"v{PERCEPTION_VERSION}")
    return lines


def training_cadence_warnings(paths: Iterable[str | Path]) -> list[str]:
    """One line per training file whose entity points were perceived only every K-th step and
    carried with their objects in between (``comani generate --points-every K``): most of its
    frames are not what the evaluator would perceive there."""
    lines = []
    for path in paths:
        every = {s.get("perceived_every") for s in _recorded_perceptions(path)}
        carried = sorted(k for k in every if isinstance(k, int) and k > 1)
        if carried:
            lines.append(f"{path} holds entity points perceived every "
                         f"{' / '.join(str(k) for k in carried)} steps and carried in between")
    return lines
