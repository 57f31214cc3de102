"""Size of a GraphPoint training pack for the 600-demo CoMani-Mod set, without generating it.

Generating the real Mod set takes ~40 min on 2 cores, so this writes synthetic demos with the
contract's arrays and the Mod set's shapes (12 ID tasks, ``--length`` frames each: 186 is the
mean of the scripted experts' ID episodes in results/experts/mod.md), then makes the entity
points as incompressible as real perception's: every frame re-samples its 32 points from a
512-point object cloud (oracle perception samples 32 masked pixels per frame), so float16 +
gzip gain nothing from repeated frames. It packs two sizes (``--demos`` and twice that) and
extrapolates linearly to 600 demos (the fixed part - the language table, headers - is then
counted once).

``--learning STEPS`` also checks that float16 loses nothing: ``tiny`` trained STEPS steps on a
float32 and on a float16 pack of the same demos (the float16 one rebuilds the actor keypoints
from its float16 TCP pose), open-loop chunk error on the same windows
(``benchmarks/open_loop.py``).

    python benchmarks/bench_pack.py --demos 24 --length 186
    python benchmarks/bench_pack.py --precision float16 --learning 400
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(REPO))

MOD_DEMOS = 600
PRECISIONS = ("float32", "float16")
BUDGET_MIB = 48.0


def realistic_dataset(path: Path, demos: int, length: int, seed: int = 0) -> Path:
    """Synthetic Mod demos whose entity points are re-sampled every frame (see module doc)."""
    import h5py

    from comani.tasks import Split, suite_tasks
    from policies.common.dataset import write_synthetic_dataset

    tasks = [t for t in suite_tasks("mod") if t.split is Split.ID]
    per_task = max(1, round(demos / len(tasks)))
    write_synthetic_dataset(path, tasks, demos_per_task=per_task, length=length, seed=seed)
    rng = np.random.default_rng(seed)
    with h5py.File(path, "r+") as handle:
        names = [n.decode() for n in handle["mask/train"][()]]
        valid = [n.decode() for n in handle["mask/valid"][()]]
        del handle["mask/train"], handle["mask/valid"]  # pack every demo: the Mod set's count
        handle.create_dataset("mask/train", data=np.array(names + valid, dtype="S"))
        handle.create_dataset("mask/valid", data=np.array(valid[:1], dtype="S"))
        for name in handle["data"]:
            for key in ("patient_points", "target_points"):
                data = handle[f"data/{name}/obs/{key}"]
                points = data[()]
                cloud = rng.uniform(-0.03, 0.03, (512, 3))
                picks = rng.integers(0, len(cloud), (len(points), 32))
                data[...] = (points.mean(1, keepdims=True) + cloud[picks]).astype(np.float32)
    return path


def measure(demos: int, length: int, precision: str) -> dict[str, Any]:
    from policies.common.pack import write_pack

    with tempfile.TemporaryDirectory() as tmp:
        source = realistic_dataset(Path(tmp) / "mod.hdf5", demos, length)
        start = time.perf_counter()
        report = write_pack([source], Path(tmp) / "mod.pack.hdf5", precision=precision,
                            text_encoder="fake")
        return {"demos": report.demos, "frames": report.frames, "bytes": report.bytes,
                "actor_rebuilt": report.actor_rebuilt,
                "source_bytes": source.stat().st_size,
                "pack_seconds": time.perf_counter() - start}


def learning_check(steps: int, demos: int = 24, length: int = 120,
                   windows: int = 128) -> dict[str, Any]:
    """Open-loop error of ``tiny`` after ``steps`` steps on a float32 vs a float16 pack."""
    import warnings

    import torch
    from open_loop import open_loop  # benchmarks/ is on sys.path when run as a script

    from policies.common.pack import write_pack
    from policies.graphpoint import make_policy
    from policies.graphpoint.training import train

    torch.set_num_threads(1)
    out: dict[str, Any] = {"steps": steps, "demos": demos, "length": length, "windows": windows}
    with tempfile.TemporaryDirectory() as tmp:
        source = realistic_dataset(Path(tmp) / "mod.hdf5", demos, length)
        for precision in PRECISIONS:
            pack = write_pack([source], Path(tmp) / f"{precision}.pack.hdf5",
                              precision=precision, text_encoder="fake").path
            checkpoint = train(pack, "tiny", steps=steps, out_dir=Path(tmp) / precision)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                policy = make_policy(checkpoint=checkpoint)
            out[precision] = open_loop(policy, source, windows=windows, history=4, stride=10)
            print(f"{precision} pack: open-loop chunk error "
                  f"{1e3 * out[precision]['position_error_m']:.3f} mm, gripper sign agreement "
                  f"{100 * out[precision]['gripper_sign_agreement']:.2f}%", flush=True)
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", type=int, default=24, help="the smaller of the two sizes")
    parser.add_argument("--length", type=int, default=186, help="frames per demo")
    parser.add_argument("--precision", default="float16,float32")
    parser.add_argument("--learning", type=int, default=0,
                        help="also train tiny this many steps on float32 and float16 packs")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = parser.parse_args(argv)
    from policies.common.pack import PRECISIONS as known

    precisions = [p.strip() for p in args.precision.split(",") if p.strip()]
    if unknown := sorted(set(precisions) - set(known)):
        parser.error(f"--precision {unknown}: choose from {', '.join(known)}")

    rows = []
    for precision in precisions:
        small, large = (measure(n, args.length, precision) for n in (args.demos, 2 * args.demos))
        per_demo = (large["bytes"] - small["bytes"]) / (large["demos"] - small["demos"])
        fixed = small["bytes"] - per_demo * small["demos"]
        estimate = fixed + per_demo * MOD_DEMOS
        rows.append({"precision": precision, "length": args.length, "measured": [small, large],
                     "bytes_per_demo": per_demo, "fixed_bytes": fixed,
                     "estimated_600_demo_mib": estimate / 2**20,
                     "within_budget": estimate / 2**20 <= BUDGET_MIB})
        print(f"{precision}: {per_demo / 1024:.1f} KiB per {args.length}-frame demo "
              f"({per_demo / args.length:.0f} B/frame), fixed {fixed / 1024:.0f} KiB -> "
              f"{estimate / 2**20:.1f} MiB for {MOD_DEMOS} demos (budget {BUDGET_MIB} MiB); "
              f"measured {small['bytes'] / 2**20:.2f} / {large['bytes'] / 2**20:.2f} MiB for "
              f"{small['demos']} / {large['demos']} demos")
    from comani.benchmark_results import write_benchmark_result

    report = {"rows": rows,
              "learning": learning_check(args.learning) if args.learning else None}
    path = write_benchmark_result("bench_pack", report, args.out)
    print(f"wrote {path}")
    return report


if __name__ == "__main__":
    main()
