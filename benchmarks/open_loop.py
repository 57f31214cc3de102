"""Open-loop fit: how far a policy's action chunks are from the demonstrations it learned from.

Before blaming the benchmark for a low success rate, check the policy fits its own training
data. For sampled windows of a CoMani HDF5 dataset this feeds the policy, through the normal
protocol (``reset`` then one ``infer`` per history frame, ``--stride`` control steps apart, as
the evaluator does), the stored observations of that window, and compares the chunk returned at
the window's current step ``t`` with the demonstrated commands ``actions[t .. t+H-1]``:

* **position error**: mean distance between predicted and demonstrated TCP targets, per chunk
  step and overall;
* **hold**: the same for a policy that keeps the TCP where it is (``eef_pos[t]``), the score of
  doing nothing;
* **gripper sign agreement**: the fraction of steps whose open/close command matches;
* **progress** (policies that return one): mean absolute error against the dataset's progress
  label, and how often it exceeds the SS threshold 0.9 where the label is still below 0.8;
* **swapped** (``--swap KEY,...``; ``scene``: every input but the robot's own state and the
  camera pose): the same chunk error when those observation keys come from another
  demonstration's window (same frame offsets) and everything else is the window's own.
  A policy whose error does not grow does not use those inputs: it fits its data from the rest
  (DP3's closed-loop failure, docs/baselines.md, was read this way). For images and scene
  point clouds that swap is confounded: the other window's pixels show the other robot too.
  ``--swap objects`` removes it: the window's own states, with only the objects moved to where
  the other window's objects stood, are re-rendered (the same robot, the objects elsewhere), and
  every scene input is taken from those frames. This one needs the simulator.

No simulator is involved, so it runs anywhere the dataset is. Results go to
``benchmarks/results/open_loop-<policy>-<time>.json``.

    python benchmarks/open_loop.py --policy graphpoint --data datasets/mod.hdf5 --windows 64
    python benchmarks/open_loop.py --policy dp3 --checkpoint runs/train/dp3-small-mod \
        --data datasets/mod-rgb-points.hdf5 --swap scene
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for path in (REPO, REPO / "benchmarks"):  # run as a script from anywhere
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

from policy_options import add_policy_options, policy_from_options  # noqa: E402


def window_subtask(dataset: Any, sample: dict[str, Any]) -> tuple[Any, int]:
    """The subtask a training window belongs to, and the first of its history frames that is
    not padding (a window clamped at frame 0 repeats frame 0): the policy is fed from there."""
    from comani.tasks import PaperIndex, Suite, get_task

    demo, t = (int(v) for v in sample["index"])
    info = dataset.demos[demo]
    suite = Suite.parse(info.suite)
    task = get_task(suite, PaperIndex(suite, info.paper_index))
    subtask = task.subtasks[info.subtask_starts.index(info.subtask_start(t))]
    frames = dataset.window_frames(demo, t)[0]
    return subtask, int(np.sum(frames == frames[0])) - 1


#: ``--swap scene``: what a policy reads that is not the robot's own state or the camera.
ROBOT_AND_CAMERA_KEYS = frozenset({"actor_points", "cam_extrinsics", "cam_intrinsics"})


def scene_keys(observation_keys: frozenset[str]) -> list[str]:
    """The inputs that say where the objects are (``--swap scene``)."""
    from comani.protocol import PROPRIO_KEYS

    return sorted(set(observation_keys) - PROPRIO_KEYS - ROBOT_AND_CAMERA_KEYS)


class ObjectSwap:
    """``--swap objects``: a window's frames re-rendered with the objects where another
    demonstration's window had them, the robot left where it was."""

    def __init__(self, data: str | Path, keys: Sequence[str]) -> None:
        from comani.datagen.hdf5 import open_dataset
        from comani.datagen.verify import dataset_env

        with open_dataset(data) as opened:
            self.env = dataset_env(opened)
        self.keys = tuple(keys)

    def _stored(self, dataset: Any, sample: dict[str, Any], key: str) -> np.ndarray:
        """``key`` (``states`` or an ``obs/`` array) at the window's observation frames."""
        import h5py

        demo, t = (int(v) for v in sample["index"])
        info = dataset.demos[demo]
        frames = dataset.window_frames(demo, t)[0]
        with h5py.File(dataset.paths[info.file_index], "r") as handle:
            return np.asarray(handle[f"data/{info.group}/{key}"][:])[frames]

    def frames(self, dataset: Any, sample: dict[str, Any], donor: dict[str, Any],
               subtask: Any) -> dict[str, np.ndarray]:
        """The scene keys of ``sample``'s window, its objects posed as in ``donor``'s."""
        from comani.datagen.hdf5 import OBJECT_NAMES
        from comani.datagen.observations import render_observations
        from comani.tasks import Entity

        states = self._stored(dataset, sample, "states")
        poses = self._stored(dataset, donor, "obs/object_poses")
        env, moved = self.env, []
        for state, posed in zip(states, poses, strict=True):
            env.set_state(state)
            for name, pose in zip(OBJECT_NAMES, posed, strict=True):
                address = env.index.free_qpos[Entity(name)]
                env.data.qpos[address:address + 7] = pose
            moved.append(env.get_state())
        env.set_subtask(subtask)
        return render_observations(env, moved, self.keys)

    def close(self) -> None:
        self.env.close()


def _window_of_another_demo(dataset: Any, demo: int, rng: np.random.Generator) -> dict:
    """A random window of ``dataset`` from any demonstration but ``demo``."""
    while True:
        window = dataset[int(rng.integers(len(dataset)))]
        if int(window["index"][0]) != demo:
            return window


def _chunk(policy: Any, subtask: Any, frames: list[dict[str, Any]]) -> dict[str, Any]:
    """The policy's output after it was reset and fed ``frames``, one call each."""
    policy.reset(subtask.instruction, subtask)
    for obs in frames:
        out = policy.infer(obs)
    return out


def open_loop(policy: Any, data: str | Path, windows: int = 64, history: int = 10,
              stride: int = 10, seed: int = 0, swap: Sequence[str] = ()) -> dict[str, Any]:
    """Chunk errors of ``policy`` on ``windows`` random windows of ``data`` (see module doc)."""
    from policies.common.dataset import WindowDataset

    keys = sorted(set(policy.observation_keys) | {"eef_pos"})
    moving = "objects" in swap
    if moving and len(swap) > 1:
        raise SystemExit("--swap objects re-renders every scene input itself; give it alone")
    if moving or "scene" in swap:
        swap = sorted((set(swap) - {"scene", "objects"}) | set(scene_keys(policy.observation_keys)))
    unread = sorted(set(swap) - set(policy.observation_keys))
    if unread:
        raise SystemExit(f"--swap {','.join(unread)}: not an input of this policy; it reads "
                         f"{', '.join(sorted(policy.observation_keys))}")
    dataset = WindowDataset(data, obs_keys=keys, future_keys=("actions",), n_obs=history,
                            obs_stride=stride)
    if swap and len(dataset.demos) < 2:
        raise SystemExit(f"--swap needs another demonstration to take {','.join(swap)} from; "
                         f"{data} holds one")
    mover = ObjectSwap(data, swap) if moving else None
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(dataset), size=min(windows, len(dataset)), replace=False)
    errors, swapped, holds, gripper_ok, progress = [], [], [], [], []
    for item in picks:
        sample = dataset[int(item)]
        subtask, first = window_subtask(dataset, sample)
        frames = [{k: sample["obs"][k][i] for k in keys} for i in range(first, history)]
        out = _chunk(policy, subtask, frames)  # the policy builds its own history
        predicted = np.asarray(out["actions"], float)
        demonstrated = np.asarray(sample["future"]["actions"], float)[:len(predicted)]
        errors.append(np.linalg.norm(predicted[:, :3] - demonstrated[:, :3], axis=-1))
        if swap:  # the same window, with ``swap`` seen in another demonstration's window
            donor = _window_of_another_demo(dataset, int(sample["index"][0]), rng)
            seen = donor["obs"] if mover is None else mover.frames(dataset, sample, donor, subtask)
            for i, obs in zip(range(first, history), frames, strict=True):
                obs.update({k: seen[k][i] for k in swap})
            other = np.asarray(_chunk(policy, subtask, frames)["actions"], float)
            swapped.append(np.linalg.norm(other[:, :3] - demonstrated[:, :3], axis=-1))
        holds.append(np.linalg.norm(sample["obs"]["eef_pos"][-1] - demonstrated[:, :3], axis=-1))
        gripper_ok.append(np.sign(predicted[:, 6]) == np.sign(demonstrated[:, 6]))
        if "progress" in out and "progress" in sample:
            progress.append((float(sample["progress"]), float(out["progress"])))
    per_step = np.mean(errors, axis=0)
    result = {"windows": len(picks), "position_error_m": float(np.mean(errors)),
              "position_error_per_step_m": [round(float(e), 4) for e in per_step],
              "hold_error_m": float(np.mean(holds)),
              "gripper_sign_agreement": float(np.mean(gripper_ok))}
    if mover is not None:
        mover.close()
    if swap:
        result["swapped_keys"] = sorted(swap)
        result["swap"] = "objects moved, re-rendered" if moving else "another window's inputs"
        result["position_error_swapped_m"] = float(np.mean(swapped))
    if progress:  # a policy with a progress head, on a dataset with progress labels
        label, predicted_progress = np.asarray(progress).T
        result["progress_mae"] = float(np.mean(np.abs(predicted_progress - label)))
        result["progress_above_0.9_while_label_below_0.8"] = float(
            np.mean(predicted_progress[label < 0.8] > 0.9)) if (label < 0.8).any() else None
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_policy_options(parser)
    parser.add_argument("--data", required=True, help="a CoMani HDF5 dataset")
    parser.add_argument("--windows", type=int, default=64)
    parser.add_argument("--history", type=int, default=10, help="frames fed before the chunk")
    parser.add_argument("--stride", type=int, default=10,
                        help="control steps between fed frames (the evaluator's chunk length)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--swap", default="",
                        help="KEY,... or 'scene': also score each window with these observation "
                             "keys taken from another demonstration's window (does the policy "
                             "use them?); 'objects': its own frames re-rendered with the "
                             "objects where another window's were (images: the same robot)")
    parser.add_argument("--require-fit", action="store_true",
                        help="exit 1 unless the chunks are closer to the demonstrations than "
                             "holding the TCP still (scripts/baselines.sh check: a model that "
                             "does not fit its own data is not evaluated)")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = parser.parse_args(argv)

    policy, checkpoint = policy_from_options(args)
    start = time.perf_counter()
    swap = [key for key in args.swap.split(",") if key]
    result = open_loop(policy, args.data, args.windows, args.history, args.stride, args.seed,
                       swap)
    result.update(policy=args.policy, checkpoint=checkpoint, data=str(args.data),
                  policy_args=args.policy_arg,
                  seed=args.seed, wall_s=round(time.perf_counter() - start, 1))
    args.out.mkdir(parents=True, exist_ok=True)
    from comani.benchmark_results import write_benchmark_result

    path = write_benchmark_result("open_loop", result, args.out, tag=args.policy)
    print(f"{args.policy}: chunk position error {100 * result['position_error_m']:.1f} cm "
          f"(hold the TCP: {100 * result['hold_error_m']:.1f} cm), gripper sign agreement "
          f"{100 * result['gripper_sign_agreement']:.0f}% over {result['windows']} windows")
    if swap:
        where = ("re-rendered with another demonstration's object placements" if
                 "objects" in swap else "from another demonstration")
        own = result["position_error_m"]
        growth = (f" ({result['position_error_swapped_m'] / own:.2f}x its own; near 1: the "
                  "policy does not read them)") if own > 0 else ""
        print(f"with {', '.join(result['swapped_keys'])} {where}: "
              f"{100 * result['position_error_swapped_m']:.1f} cm{growth}")
    if "progress_mae" in result:
        print(f"progress head: mean absolute error {result['progress_mae']:.3f} against the "
              "dataset's progress labels")
    print(f"wrote {path}")
    if args.require_fit and not result["position_error_m"] < result["hold_error_m"]:
        print(f"{args.policy} does not fit its training data: its chunks are no closer to the "
              "demonstrations than holding the TCP still; do not evaluate it (train longer, or "
              "see docs/baselines.md on checking a model)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
