"""Benchmark MimicGen generation: demos per minute on N workers, and where the time goes.

Run (MUJOCO_GL=egl)::

    .venv/bin/python benchmarks/bench_datagen.py --tasks 2,4 --demos 3 --workers 2

Two runs into a temporary folder: a warm-up that records the expert sources and one demo per
task, then a resumed run that adds ``--demos`` more per task (sources already on disk), so the
steady-state rate is measured apart from the one-off source recording. Per-phase times come from
the stats file (wall and process CPU, renderer threads included). On a shared machine the wall
clock mostly measures the neighbours, so the extrapolation to the full CoMani-Mod training set
(12 tasks x 50 demos) is given both from wall time and from CPU seconds on dedicated cores.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import comani  # noqa: F401  (sets the headless MUJOCO_GL default before MuJoCo loads)

#: The paper's CoMani-Mod training set: 12 ID tasks x 50 demos.
FULL_TASKS, FULL_DEMOS = 12, 50
PHASES = ("physics", "points", "observation", "scene", "checker", "sources")


def run(tasks: str, demos: int, workers: int, points_every: int, num_sources: int,
        out_dir: Path) -> dict:
    from rich.console import Console

    from comani.datagen.generate import FactorySpec, RunSettings, parts_dir, run_generation
    from comani.tasks import Suite, parse_task_list

    console = Console()
    out = out_dir / "bench.hdf5"
    task_list = parse_task_list(tasks, Suite.MOD)

    def settings(n: int) -> RunSettings:
        kwargs = {"suite": "mod", "parts": str(parts_dir(out)), "num_sources": num_sources,
                  "points_every": points_every}
        return RunSettings(Suite.MOD, task_list, n, out,
                           FactorySpec("comani.datagen.simgen:MimicGenFactory", kwargs),
                           workers=workers, identity={"bench": True})

    start = time.perf_counter()
    run_generation(settings(1), console)
    warmup = time.perf_counter() - start
    warm_stats = json.loads(out.with_name("bench.stats.json").read_text())
    report = run_generation(settings(1 + demos), console)
    stats = json.loads(out.with_name("bench.stats.json").read_text())

    def phase_totals(doc: dict) -> dict[str, float]:
        totals: dict[str, float] = {}
        for row in doc["tasks"]:
            for key, value in row["timing_seconds"].items():
                totals[key] = totals.get(key, 0.0) + value
        return totals

    before, after = phase_totals(warm_stats), phase_totals(stats)
    steady = {k: after.get(k, 0.0) - before.get(k, 0.0) for k in after}
    new = report.new_demos
    attempts = stats["attempts"] - warm_stats["attempts"]
    cpu_per_demo = sum(steady.get(f"{p}_cpu", 0.0) for p in PHASES) / max(new, 1)
    sources_cpu_per_task = after.get("sources_cpu", 0.0) / len(task_list)
    full = FULL_TASKS * FULL_DEMOS
    return {
        "tasks": [t.label for t in task_list], "workers": workers, "new_demos": new,
        "attempts": attempts, "generation_success_rate": round(new / max(attempts, 1), 3),
        "points_every": points_every, "num_sources": num_sources,
        "warmup_wall_s": round(warmup, 1),
        "steady_wall_s": round(report.wall_seconds, 1),
        "demos_per_minute_wall": round(60.0 * new / report.wall_seconds, 2),
        "cpu_s_per_demo_by_phase": {p: round(steady.get(f"{p}_cpu", 0.0) / max(new, 1), 2)
                                    for p in PHASES},
        "wall_s_per_demo_by_phase": {p: round(steady.get(p, 0.0) / max(new, 1), 2)
                                     for p in PHASES},
        "cpu_s_per_demo": round(cpu_per_demo, 2),
        "sources_cpu_s_per_task": round(sources_cpu_per_task, 1),
        "extrapolated_full_mod_minutes_wall": round(
            full / (60.0 * new / report.wall_seconds), 1),
        "extrapolated_full_mod_minutes_dedicated_cores": round(
            (full * cpu_per_demo + FULL_TASKS * sources_cpu_per_task) / workers / 60.0, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", default="2,4", help="CoMani-Mod paper indices")
    parser.add_argument("--demos", type=int, default=3, help="demos per task (steady run)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--points-every", type=int, default=1)
    parser.add_argument("--num-sources", type=int, default=10)
    parser.add_argument("--json", type=Path, help="also write the result here")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_datagen_") as tmp:
        result = run(args.tasks, args.demos, args.workers, args.points_every, args.num_sources,
                     Path(tmp))
    print(json.dumps(result, indent=2))
    if args.json:
        from comani.benchmark_results import write_benchmark_result

        print(f"wrote {write_benchmark_result('bench_datagen', result, path=args.json)}")


if __name__ == "__main__":
    main()
