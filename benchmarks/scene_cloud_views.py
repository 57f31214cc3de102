"""How many of a scene cloud's points lie on the patient, per camera: why DP3's cloud is fused.

For every ``--every``-th frame of a dataset's demos, each camera's depth is back-projected,
cropped to the workspace box (as ``Perception.scene_cloud`` does) and 1024 points are drawn at
random; a point is on the patient when it lies within its collision box (+1 cm). Reported per
view (shoulder, front, wrist, front+wrist fused): the median count, the 10th percentile and the
share of frames where the patient has none. Needs the simulator (the demos' stored states are
rendered again). Results go to ``benchmarks/results/scene_cloud_views-<time>.json``.

    python benchmarks/scene_cloud_views.py --data datasets/act.hdf5 --per-task 1
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(REPO))

VIEWS = ("shoulder", "front", "wrist")
POINTS = 1024


def patient_counts(data: str | Path, every: int = 10, per_task: int | None = None,
                   seed: int = 0) -> dict[str, list[int]]:
    """Patient points of ``POINTS`` per view and frame (see the module docstring)."""
    import h5py

    from comani.datagen.hdf5 import open_dataset
    from comani.datagen.observations import select_demos
    from comani.datagen.verify import dataset_env
    from comani.sim.perception import workspace_points
    from comani.sim.rotations import quat_to_matrix
    from comani.tasks import Entity

    with open_dataset(data) as dataset:
        env = dataset_env(dataset)
        names = select_demos(dataset, per_task)
    rng = np.random.default_rng(seed)
    counts: dict[str, list[int]] = {v: [] for v in (*VIEWS, "front+wrist")}
    try:
        with h5py.File(data, "r") as handle:
            for name in names:
                group = handle["data"][name]
                patient = Entity(json.loads(group.attrs["comani"])["subtask"]["patient"])
                box = env.geometry[patient]
                states = group["states"][:]
                for t in range(0, len(states), every):
                    env.set_state(states[t])
                    pose = env.entity_pose(patient)
                    clouds = {view: workspace_points(env.cameras.render(
                        frozenset({"depth"}), camera=view)) for view in VIEWS}
                    clouds["front+wrist"] = np.concatenate([clouds["front"], clouds["wrist"]])
                    for view, world in clouds.items():
                        if not len(world):
                            counts[view].append(0)
                            continue
                        drawn = world[rng.choice(len(world), POINTS)]
                        local = (drawn - pose.pos) @ quat_to_matrix(pose.quat) - box.center
                        on = np.all(np.abs(local) <= box.half_extents + 0.01, axis=1)
                        counts[view].append(int(on.sum()))
    finally:
        env.close()
    return counts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a CoMani HDF5 dataset (with states)")
    parser.add_argument("--every", type=int, default=10, help="every N-th frame of each demo")
    parser.add_argument("--per-task", type=int, default=None, help="first N demos per task")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = parser.parse_args(argv)
    counts = patient_counts(args.data, args.every, args.per_task)
    result = {"data": str(args.data), "every": args.every, "per_task": args.per_task,
              "points": POINTS, "views": {}}
    for view, values in counts.items():
        c = np.asarray(values)
        result["views"][view] = {"frames": len(c), "median": float(np.median(c)),
                                 "p10": float(np.percentile(c, 10)),
                                 "none_share": float(np.mean(c == 0))}
        print(f"{view:12s} patient points of {POINTS}: median {np.median(c):.0f}, "
              f"p10 {np.percentile(c, 10):.0f}, none in {100 * np.mean(c == 0):.0f}% of "
              f"{len(c)} frames")
    from comani.benchmark_results import write_benchmark_result

    print(f"wrote {write_benchmark_result('scene_cloud_views', result, args.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
