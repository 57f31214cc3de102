"""Object following near the grasp: does a policy's predicted grasp move with the patient's points?

A policy that reads its entity points should, just before the gripper closes, aim where the
patient's points say the patient is. For windows of a CoMani HDF5 dataset that end shortly before
the demonstrated close, this feeds the policy (through the normal protocol, one ``infer`` per
history frame, as ``open_loop.py`` does) the stored window twice: as stored, and with the
patient's points shifted rigidly by ``--shift`` metres along a horizontal world direction (x, then
y) in every history frame. The **gain** is how far the predicted TCP targets of the chunk moved
along that direction, divided by the shift:

* gain ~ 1: the policy follows the object (what a grasp needs);
* gain ~ 0: it ignores the points (a visual or positional shortcut: it grasps where the
  patient usually is).

The flow noise is re-seeded identically for both passes, so the difference is the shift's alone.
Also reported: the same gain from the current frame's shift only (history as stored), which says
whether the policy reads the present or the past, and the grasp error at the close: the
unshifted chunk's TCP target at the demonstrated close step against the demonstration's (height
and horizontal distance, mm; open loop, from the stored history). No simulator; results go to
``benchmarks/results/object_following-<policy>-<time>.json``.

    python benchmarks/object_following.py --data datasets/mod.hdf5 --windows 48
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for path in (REPO, REPO / "benchmarks"):  # run as a script from anywhere
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

#: Horizontal world directions the patient is shifted along (x: away from the robot, y: left).
DIRECTIONS = {"x": np.array([1.0, 0.0, 0.0]), "y": np.array([0.0, 1.0, 0.0])}


def pre_grasp_windows(dataset: Any, lead_steps: int, windows: int, seed: int) -> list[int]:
    """Window indices whose current step is ``lead_steps`` control steps before a demo's first
    close command (one window per demo, ``windows`` demos drawn at random)."""
    rng = np.random.default_rng(seed)
    found = []
    for demo in range(len(dataset.demos)):
        closes = np.flatnonzero(dataset.demo_array(demo, "actions")[:, 6] > 0)
        if len(closes) and closes[0] >= lead_steps:
            found.append(dataset.item_of(demo, int(closes[0]) - lead_steps))
    rng.shuffle(found)
    return found[:windows]


def _predict(policy: Any, sample: dict[str, Any], keys: list[str], subtask: Any, first: int,
             history: int, seed: int) -> np.ndarray:
    policy.reset(subtask.instruction, subtask)
    if hasattr(policy, "set_seed"):
        policy.set_seed(seed)
    out: dict[str, Any] = {}
    for i in range(first, history):
        out = policy.infer({k: sample["obs"][k][i] for k in keys})
    return np.asarray(out["actions"], float)


def _shifted(sample: dict[str, Any], shift_world: np.ndarray, frames: slice) -> dict[str, Any]:
    """``sample`` with the patient's camera-frame points moved by ``shift_world`` in ``frames``."""
    obs = dict(sample["obs"])
    points = np.array(obs["patient_points"], dtype=np.float64)
    for i in range(len(points))[frames]:
        rotation = np.asarray(obs["cam_extrinsics"][i], float)[:3, :3]  # camera -> world
        points[i] = points[i] + rotation.T @ shift_world
    obs["patient_points"] = points.astype(np.asarray(sample["obs"]["patient_points"]).dtype)
    return {**sample, "obs": obs}


def object_following(policy: Any, data: str | Path, windows: int = 48, shift: float = 0.02,
                     lead_steps: int = 5, history: int = 10, stride: int = 10,
                     seed: int = 0) -> dict[str, Any]:
    """Gains of ``policy`` on pre-grasp windows of ``data`` (see the module doc)."""
    from open_loop import window_subtask

    from policies.common.dataset import WindowDataset

    keys = sorted(set(policy.observation_keys) | {"patient_points", "cam_extrinsics"})
    dataset = WindowDataset(data, obs_keys=keys, future_keys=("actions",), n_obs=history,
                            obs_stride=stride)
    picks = pre_grasp_windows(dataset, lead_steps, windows, seed)
    if not picks:
        raise SystemExit(f"{data}: no demo closes its gripper after step {lead_steps}")
    gains: dict[str, list[float]] = {"all_frames": [], "current_frame": []}
    grasp_errors: list[np.ndarray] = []  # predicted - demonstrated TCP target at the close
    for n, item in enumerate(picks):
        sample = dataset[int(item)]
        subtask, first = window_subtask(dataset, sample)
        base = _predict(policy, sample, keys, subtask, first, history, seed + n)
        demonstrated = np.asarray(sample["future"]["actions"], float)
        if lead_steps < min(len(base), len(demonstrated)):
            grasp_errors.append(base[lead_steps, :3] - demonstrated[lead_steps, :3])
        for direction in DIRECTIONS.values():
            for mode, span in (("all_frames", slice(None)), ("current_frame", slice(-1, None))):
                moved = _predict(policy, _shifted(sample, shift * direction, span), keys,
                                 subtask, first, history, seed + n)
                along = (moved[:, :3] - base[:, :3]) @ direction
                gains[mode].append(float(np.mean(along)) / shift)
    summary = {mode: {"mean": float(np.mean(v)), "median": float(np.median(v)),
                      "p10": float(np.percentile(v, 10)), "p90": float(np.percentile(v, 90))}
               for mode, v in gains.items()}
    errors = np.array(grasp_errors).reshape(-1, 3)
    grasp = ({"height_abs_mm_median": float(np.median(np.abs(errors[:, 2])) * 1e3),
              "height_mm_mean": float(np.mean(errors[:, 2]) * 1e3),
              "horizontal_mm_median": float(np.median(np.linalg.norm(errors[:, :2], axis=1))
                                            * 1e3)}
             if len(errors) else None)
    return {"windows": len(picks), "shift_m": shift, "lead_steps": lead_steps,
            "directions": list(DIRECTIONS), "gain": summary,
            # the unshifted prediction at the demonstrated close against the demo's target
            "grasp_error_at_close": grasp,
            "gains": {mode: [round(g, 4) for g in v] for mode, v in gains.items()}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="graphpoint")
    parser.add_argument("--checkpoint", default=None,
                        help="default: the policy's own (GraphPoint: the shipped Mod model)")
    parser.add_argument("--data", required=True, help="a CoMani HDF5 dataset")
    parser.add_argument("--windows", type=int, default=48, help="demos (one window each)")
    parser.add_argument("--shift", type=float, default=0.02, help="metres")
    parser.add_argument("--lead-steps", type=int, default=5,
                        help="control steps between the window's current frame and the close")
    parser.add_argument("--history", type=int, default=10)
    parser.add_argument("--stride", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = parser.parse_args(argv)

    from policies.registry import default_checkpoint, make_policy

    checkpoint = args.checkpoint or default_checkpoint(args.policy)
    policy = make_policy(args.policy, checkpoint=checkpoint)
    start = time.perf_counter()
    result = object_following(policy, args.data, args.windows, args.shift, args.lead_steps,
                              args.history, args.stride, args.seed)
    result.update(policy=args.policy, checkpoint=checkpoint, data=str(args.data),
                  seed=args.seed, wall_s=round(time.perf_counter() - start, 1))
    args.out.mkdir(parents=True, exist_ok=True)
    from comani.benchmark_results import write_benchmark_result

    path = write_benchmark_result("object_following", result, args.out, tag=args.policy)
    gain = result["gain"]
    print(f"{args.policy} ({checkpoint}): object-following gain {gain['all_frames']['mean']:.2f} "
          f"(patient shifted {100 * args.shift:.0f} cm in all frames; current frame only: "
          f"{gain['current_frame']['mean']:.2f}) over {result['windows']} pre-grasp windows")
    if result["grasp_error_at_close"]:
        grasp = result["grasp_error_at_close"]
        print(f"grasp target at the demonstrated close, against the demonstration's: height "
              f"{grasp['height_abs_mm_median']:.1f} mm (median |dz|, mean dz "
              f"{grasp['height_mm_mean']:+.1f}), horizontal {grasp['horizontal_mm_median']:.1f} "
              "mm (median)")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
