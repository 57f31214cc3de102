"""Closed-loop object following: does a policy close its gripper where the patient is?

The open-loop checks (``open_loop.py --swap``, ``object_following.py``) feed stored windows, in
which the TCP's own motion already says where the demonstration went, so a policy that plays one
path whatever the scene can pass them (DP3 did; results/README.md). This one plays CoMani-Mod
episodes from a task's matched initial states, whose patient stands somewhere else in each, and
reads from the simulator where the TCP is at the policy's first close command. Across the
initial states of a task it regresses the TCP's horizontal position at the close on the
patient's at reset (each task centred on its own means, then pooled):

* **slope ~ 1**, small residual: the policy goes where the patient is (the scripted expert,
  played from the same initial states, is reported beside it as the reference);
* **slope ~ 0**: it closes in one place whatever the scene: a positional shortcut.

Also reported: episodes that never closed, and the policy's closing point against the expert's
on the same episode (height and horizontal distance). Results go to
``benchmarks/results/closed_loop_following-<policy>-<time>.json``.

    python benchmarks/closed_loop_following.py --policy dp3 \\
        --checkpoint policies/baselines/dp3/checkpoints/dp3-small-mod.pt --tasks 0,4,8 --inits 6
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for path in (REPO, REPO / "benchmarks"):  # run as a script from anywhere
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

from policy_options import add_policy_options, policy_from_options  # noqa: E402


@dataclass(frozen=True)
class Close:
    """Where one episode's first close command happened (``tcp`` None: it never closed)."""

    patient: np.ndarray  # the patient's position at reset
    tcp: np.ndarray | None  # the TCP's position at the step of the first close command
    success: bool
    patient_at_close: np.ndarray | None = None  # the patient's position at that step


def first_close(env: Any, policy: Any, task: Any, init: int, seed: int = 0,
                perception: str | None = None) -> Close:
    """Play one episode of ``task`` from initial state ``init`` and note its first close. The
    points are perceived as ``comani evaluate`` would for this policy: with ``perception`` (a
    ``--perception`` spec; None: the env's own) in the policy's declared point mode."""
    from comani.evaluation.rollout import run_episode
    from comani.protocol import declarations

    patient = task.subtasks[0].patient
    step, seen = env.step, {}

    def watched(action: np.ndarray) -> Any:
        obs, info = step(action)
        if "tcp" not in seen and float(np.asarray(action)[6]) > 0:
            world = info["world"]
            seen["tcp"] = np.array(world.eef.pos, dtype=float)
            seen["patient"] = np.array(world.poses[patient].pos, dtype=float)
        return obs, info

    env.step = watched
    try:
        mode = declarations(policy).point_mode
        result = run_episode(env, policy, task, init, seed=seed, perception=perception,
                             point_mode=None if mode == "sample" else mode)
    finally:
        env.step = step
    start = np.array(result.trajectory[0].poses[patient].pos, dtype=float)
    return Close(start, seen.get("tcp"), bool(result.success), seen.get("patient"))


def following_slope(groups: list[list[Close]]) -> dict[str, float | int | None]:
    """Least-squares slope of the closing TCP's horizontal position on the patient's, each
    group (one task) centred on its own means, and the residual's RMS (m)."""
    patients, tcps = [], []
    for group in groups:
        closed = [c for c in group if c.tcp is not None]
        if len(closed) < 2:
            continue
        p = np.array([c.patient[:2] for c in closed])
        t = np.array([c.tcp[:2] for c in closed])
        patients.append(p - p.mean(axis=0))
        tcps.append(t - t.mean(axis=0))
    if not patients:
        return {"slope": None, "residual_m": None, "episodes": 0}
    p, t = np.concatenate(patients), np.concatenate(tcps)
    slope = float(np.sum(p * t) / np.sum(p * p))
    residual = float(np.sqrt(np.mean(np.sum((t - slope * p) ** 2, axis=1))))
    return {"slope": slope, "residual_m": residual, "episodes": len(p),
            "patient_spread_m": float(np.sqrt(np.mean(np.sum(p * p, axis=1))))}


def player_env(player: Any) -> Any:
    """A CoMani-Mod env taking ``player``'s actions (its ``control``: absolute or delta)."""
    from comani.sim import make_env

    return make_env("mod", control=getattr(player, "control", "absolute"), seed=0)


def closed_loop_following(policy: Any, tasks: list[Any], inits: int,
                          reference: Any | None = None,
                          progress: Callable[[str], None] | None = None,
                          perception: str | None = None) -> dict[str, Any]:
    """The slope (see module doc) of ``policy`` and, if given, of ``reference`` on the same
    episodes, with each episode's closing point against the reference's; ``progress`` gets a
    line per task played; ``perception`` is the policy's (see :func:`first_close`)."""
    players = {"policy": policy, **({"reference": reference} if reference is not None else {})}
    closes: dict[str, list[list[Close]]] = {who: [] for who in players}
    for who, player in players.items():
        seen_as = perception if who == "policy" else None
        with player_env(player) as env:
            for task in tasks:
                closes[who].append([first_close(env, player, task, k, perception=seen_as)
                                    for k in range(inits)])
                if progress is not None:
                    closed = sum(c.tcp is not None for c in closes[who][-1])
                    progress(f"{who}: Mod {task.paper_index.value}, {inits} episodes, "
                             f"{closed} closed")
    result: dict[str, Any] = {"tasks": [t.paper_index.value for t in tasks], "inits": inits,
                              "following": {}}
    for who, groups in closes.items():
        episodes = [c for g in groups for c in g]
        result["following"][who] = {
            **following_slope(groups), "never_closed": sum(c.tcp is None for c in episodes),
            "success_rate": float(np.mean([c.success for c in episodes]))}
    if reference is not None:
        pairs = [(a.tcp, b.tcp) for ga, gb in zip(closes["policy"], closes["reference"],
                                                  strict=True)
                 for a, b in zip(ga, gb, strict=True) if a.tcp is not None and b.tcp is not None]
        if pairs:
            own, ref = (np.array(side) for side in zip(*pairs, strict=True))
            result["against_reference"] = {
                "episodes": len(pairs),
                "height_abs_mm_median": float(np.median(np.abs(own[:, 2] - ref[:, 2])) * 1e3),
                "horizontal_mm_median": float(
                    np.median(np.linalg.norm(own[:, :2] - ref[:, :2], axis=1)) * 1e3)}
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_policy_options(parser)
    parser.add_argument("--tasks", default="0,4,8",
                        help="CoMani-Mod tasks as comani evaluate takes them, e.g. 0,4,8 or 0-5 "
                             "(default: one task per patient)")
    parser.add_argument("--inits", type=int, default=6, help="initial states per task")
    parser.add_argument("--no-reference", action="store_true",
                        help="skip the scripted expert's run on the same episodes")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = parser.parse_args(argv)

    from comani.benchmark_results import write_benchmark_result
    from comani.errors import CoManiError
    from comani.policy_registry import make_policy
    from comani.provenance import training_perception
    from comani.tasks import Suite, parse_task_list

    if args.inits < 1:
        parser.error(f"--inits {args.inits}: play at least 1 initial state per task")
    try:  # a bad --tasks fails in one line, before the policy loads
        tasks = list(parse_task_list(args.tasks, Suite.MOD))
    except CoManiError as exc:
        parser.error(f"--tasks {args.tasks!r}: {exc}")
    policy, checkpoint = policy_from_options(args)
    perception = training_perception(checkpoint)  # as comani evaluate perceives for it
    reference = None if args.no_reference else make_policy("scripted")
    start = time.perf_counter()
    result = closed_loop_following(policy, tasks, args.inits, reference,
                                   progress=lambda line: print(line, flush=True),
                                   perception=perception)
    result.update(policy=args.policy, policy_args=args.policy_arg, checkpoint=checkpoint,
                  perception=perception or "oracle", wall_s=round(time.perf_counter() - start, 1))
    path = write_benchmark_result("closed_loop_following", result, args.out, tag=args.policy)
    for who, row in result["following"].items():
        name = args.policy if who == "policy" else "scripted expert"
        slope = "n/a" if row["slope"] is None else f"{row['slope']:.2f}"
        residual = ("" if row["residual_m"] is None
                    else f", residual {100 * row['residual_m']:.1f} cm")
        print(f"{name}: following slope {slope}{residual} over {row['episodes']} closes "
              f"({row['never_closed']} episodes never closed; SR {100 * row['success_rate']:.0f}%)")
    if "against_reference" in result:
        against = result["against_reference"]
        print(f"closing point against the expert's on the same episode: height "
              f"{against['height_abs_mm_median']:.1f} mm, horizontal "
              f"{against['horizontal_mm_median']:.1f} mm (medians, {against['episodes']} pairs)")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
