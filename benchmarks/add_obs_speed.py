"""Frames/s of ``comani dataset add-obs``: the old path (``env.observe`` per state) beside the
new one (fewest GL draws, ``--workers`` processes), on the first few demos of a dataset.

Each path writes its own copy of the same demos (under a temporary folder; the input is only
read) and the copies are compared array for array, so a faster path that changed an observation
shows as ``"identical": false``. CPU seconds (this process and its workers) are reported beside
the wall clock: on a machine shared with other jobs the wall clock is pessimistic, the CPU time
per frame much less so. The full-set estimates scale the measured rates to ``--full-frames``
(127,695: the 600-demo Mod set). A few demos carry the start-up (imports, building the env, the
GL context) that the full set pays once per process, so it is measured on its own and taken out
of the steady per-frame CPU time, from which ``full_set_free_cores_min`` is the wall clock on
``min(workers, 2)`` otherwise idle cores.

``--every 1,2`` also times ``--every 2`` (half the frames rendered; its copy is checked against
the every-step copy's rows 0, 2, 4, ...): the rates are per dataset step, so the full-set
estimates are what the whole set would take that way.

    python benchmarks/add_obs_speed.py --data datasets/mod.hdf5 --demos 4 --workers 1,2
    python benchmarks/add_obs_speed.py --demos 3 --workers 1 --skip-old --every 1,2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(REPO))

MOD_FRAMES = 127_695  # datasets/mod.hdf5: 600 demos
CORES = 2


def first_demos(src: Path, out: Path, count: int) -> Path:
    """A copy of ``src`` holding its first ``count`` demos (all in the train mask)."""
    import h5py

    from comani.datagen.hdf5 import open_dataset

    with open_dataset(src) as dataset:
        names = dataset.names[:count]
    with h5py.File(src, "r") as source, h5py.File(out, "w") as copy:
        data = copy.create_group("data")
        for key, value in source["data"].attrs.items():
            data.attrs[key] = value
        total = 0
        for name in names:
            source.copy(source[f"data/{name}"], data, name=name)
            total += int(source[f"data/{name}"].attrs["num_samples"])
        data.attrs["total"] = total
        copy.create_dataset("mask/train", data=np.array(names, dtype="S"))
        copy.create_dataset("mask/valid", data=np.array([], dtype="S"))
    return out


def startup_cpu_seconds(src: Path) -> dict[str, float]:
    """CPU seconds before the first frame: in this process (the env and its GL context, the
    modules already imported) and in a fresh process (a ``--workers`` worker's start)."""
    from comani.datagen.hdf5 import open_dataset
    from comani.datagen.observations import RenderJob

    before = _cpu_seconds()
    with open_dataset(src) as dataset:
        env = RenderJob(str(src), ("rgb",), 128).make_env(dataset)
        env.render()
        env.close()
    in_process = _cpu_seconds() - before
    code = (f"import sys; sys.path.insert(0, {str(REPO)!r})\n"
            "from comani.datagen.hdf5 import open_dataset\n"
            "from comani.datagen.observations import RenderJob\n"
            f"env = RenderJob({str(src)!r}, ('rgb',), 128).make_env(open_dataset({str(src)!r}))\n"
            "env.render(); env.close()\n")
    before = _cpu_seconds()
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ,
                                                                   "LP_NUM_THREADS": "1"})
    return {"env": round(in_process, 2), "worker": round(_cpu_seconds() - before, 2)}


def _cpu_seconds() -> float:
    times = os.times()
    return times.user + times.system + times.children_user + times.children_system


def timed_run(src: Path, out: Path, keys: list[str], workers: int, fewest_draws: bool,
              every: int = 1) -> dict[str, Any]:
    from comani.datagen.observations import add_observations

    wall, cpu = time.perf_counter(), _cpu_seconds()
    report = add_observations(src, out, keys, workers=workers, fewest_draws=fewest_draws,
                              every=every)
    wall, cpu = time.perf_counter() - wall, _cpu_seconds() - cpu
    return {"path": "new" if fewest_draws else "old", "workers": workers, "every": every,
            "demos": report.demos, "frames": report.steps, "wall_s": round(wall, 2),
            "cpu_s": round(cpu, 2), "frames_per_s": round(report.steps / wall, 3),
            "cpu_ms_per_frame": round(1000 * cpu / report.steps, 2)}


def same_observations(a: Path, b: Path, keys: list[str], every: int = 1) -> bool:
    """``b``'s arrays equal ``a``'s (an every-step copy) at the steps ``b`` stores."""
    from comani.datagen.hdf5 import open_dataset

    with open_dataset(a) as first, open_dataset(b) as second:
        return first.names == second.names and all(
            np.array_equal(first.demo(n).obs[k][::every], second.demo(n).obs[k])
            for n in first.names for k in keys)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=REPO / "datasets" / "mod.hdf5")
    parser.add_argument("--demos", type=int, default=4)
    parser.add_argument("--obs", default="rgb,scene_points")
    parser.add_argument("--workers", default="1,2", help="New-path process counts to time.")
    parser.add_argument("--skip-old", action="store_true", help="Time the new path only.")
    parser.add_argument("--every", default="1", help="add-obs --every spacings to time (new "
                        "path; the first run of the plan is the every-step reference).")
    parser.add_argument("--full-frames", type=int, default=MOD_FRAMES)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = parser.parse_args(argv)
    keys = [k.strip() for k in args.obs.split(",") if k.strip()]
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="add-obs-bench-") as tmp:
        src = first_demos(args.data, Path(tmp) / "src.hdf5", args.demos)
        startup = startup_cpu_seconds(src)
        print(f"start-up CPU seconds: {startup}", flush=True)
        spacings = sorted({int(e) for e in args.every.split(",")})
        plan = [] if args.skip_old else [(1, False, 1)]
        plan += [(int(w), True, e) for e in spacings for w in args.workers.split(",")]
        if plan[0][2] != 1:
            parser.error("--every must include 1 (the reference the other copies are checked "
                         "against)")
        copies = []
        for workers, fewest, every in plan:
            out = Path(tmp) / f"{'new' if fewest else 'old'}-{workers}-every{every}.hdf5"
            run = timed_run(src, out, keys, workers, fewest, every)
            runs.append(run)
            copies.append((out, every))
            print(json.dumps(run), flush=True)
        identical = all(same_observations(copies[0][0], other, keys, every)
                        for other, every in copies[1:])
    old = next((r for r in runs if r["path"] == "old"), None)
    for run in runs:
        run["full_set_wall_min"] = round(args.full_frames / run["frames_per_s"] / 60, 1)
        starts = (run["workers"], startup["worker"]) if run["workers"] > 1 else (1, startup["env"])
        steady = max(0.0, run["cpu_s"] - starts[0] * starts[1]) / run["frames"]
        run["steady_cpu_ms_per_frame"] = round(1000 * steady, 2)
        # the CPU time spread over the cores a run uses: the wall clock of an unloaded machine
        run["full_set_free_cores_min"] = round(
            (starts[0] * starts[1] + args.full_frames * steady) / min(run["workers"], CORES) / 60,
            1)
        if old is not None:
            run["speedup_vs_old_wall"] = round(run["frames_per_s"] / old["frames_per_s"], 2)
            run["speedup_vs_old_cpu"] = round(old["steady_cpu_ms_per_frame"]
                                              / max(run["steady_cpu_ms_per_frame"], 1e-9), 2)
    from comani.benchmark_results import write_benchmark_result

    result = {"data": str(args.data), "demos": args.demos, "obs": keys, "identical": identical,
              "full_frames": args.full_frames, "startup_cpu_s": startup, "runs": runs}
    path = write_benchmark_result("add_obs_speed", result, args.out)
    print(f"identical: {identical}; wrote {path}")
    return result


if __name__ == "__main__":
    main()
