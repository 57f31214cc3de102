"""Size of a training pack (``comani dataset pack``) against the 48 MiB budget of issue 17.

    python benchmarks/pack_size.py datasets/mod-id.pack.hdf5

Writes ``benchmarks/results/pack_size-<time>.json``: file size, demos, frames, bytes per frame.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import h5py

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    path = Path((argv or sys.argv[1:])[0])
    with h5py.File(path, "r") as handle:
        demos = [handle["data"][name] for name in handle["data"]]
        frames = sum(int(demo["actions"].shape[0]) for demo in demos)
    size = path.stat().st_size
    result = {"pack": str(path), "bytes": size, "mib": round(size / 2**20, 2),
              "demos": len(demos), "frames": frames, "bytes_per_frame": round(size / frames, 1),
              "budget_mib": 48}
    out = REPO / "benchmarks" / "results" / f"pack_size-{time.strftime('%Y%m%d-%H%M%S')}.json"
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"{path}: {result['mib']} MiB, {len(demos)} demos, {frames} frames, "
          f"{result['bytes_per_frame']} B per frame (budget 48 MiB); wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
