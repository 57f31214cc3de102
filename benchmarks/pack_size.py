"""Size of training packs (``comani dataset pack``) against the 48 MiB budget of issue 17.

    python benchmarks/pack_size.py /tmp/mod-600.pack.hdf5 datasets/mod-id.pack.hdf5

Writes ``benchmarks/results/pack_size-<time>.json``, one row per pack: file size, demos,
frames, bytes per frame, the bytes each array takes (all demos together; the rest is HDF5
headers), how many demos rebuild their actor keypoints from the TCP pose, and the pack's header
(format, precision, ``exclude_ood_anywhere``, dataset hash).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import h5py

REPO = Path(__file__).resolve().parents[1]
BUDGET_MIB = 48


def measure(path: Path) -> dict[str, Any]:
    """One pack's sizes (see module doc)."""
    from policies.common.dataset import REBUILT_ATTR, read_pack_header

    arrays: dict[str, int] = {}
    with h5py.File(path, "r") as handle:
        header = read_pack_header(handle) or {}
        demos = [handle["data"][name] for name in handle["data"]]
        frames = sum(int(demo.attrs.get("num_samples", demo["actions"].shape[0]))
                     for demo in demos)
        rebuilt = sum(REBUILT_ATTR in demo["obs/actor_points"].attrs for demo in demos
                      if "obs/actor_points" in demo)

        def add(name: str, item: h5py.HLObject) -> None:
            if isinstance(item, h5py.Dataset):
                key = name.split("/")[-1]
                arrays[key] = arrays.get(key, 0) + item.id.get_storage_size()

        handle.visititems(add)
    size = path.stat().st_size
    return {"pack": str(path), "bytes": size, "mib": round(size / 2**20, 2),
            "demos": len(demos), "frames": frames, "bytes_per_frame": round(size / frames, 1),
            "actor_rebuilt_demos": rebuilt,
            "array_mib": {k: round(v / 2**20, 3) for k, v in sorted(arrays.items(),
                                                                   key=lambda kv: -kv[1])},
            "header_mib": round((size - sum(arrays.values())) / 2**20, 2),
            **{k: header.get(k) for k in ("format", "precision", "split", "include_ood",
                                          "exclude_ood_anywhere", "fingerprint")},
            "within_budget": size <= BUDGET_MIB * 2**20}


def main(argv: list[str] | None = None) -> int:
    paths = [Path(p) for p in (sys.argv[1:] if argv is None else argv)]
    if not paths:
        sys.exit("usage: python benchmarks/pack_size.py PACK.hdf5 [more packs]")
    if str(REPO) not in sys.path:  # run as a script from anywhere
        sys.path.insert(0, str(REPO))
    rows = [measure(path) for path in paths]
    from comani.benchmark_results import write_benchmark_result

    out = write_benchmark_result("pack_size", {"budget_mib": BUDGET_MIB, "packs": rows})
    for row in rows:
        print(f"{row['pack']}: {row['mib']} MiB, {row['demos']} demos, {row['frames']} frames, "
              f"{row['bytes_per_frame']} B per frame (budget {BUDGET_MIB} MiB)")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
