"""Benchmark the CoMani simulation: physics vs control step, reset, render and perception.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_sim.py [--suite mod] [--steps 100]

The target (issue 21): one 20 Hz control step costs at most 1.3x its raw physics (25 x mj_step
at 2 ms). Raw physics and env steps are timed interleaved from the same saved state, several
rounds, and the best round of each is reported (the machines are shared and noisy). Where the
step's time goes, and an older revision's step beside this one: ``bench_step.py``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def best_of(rounds: int, fn) -> float:
    """Smallest wall time of ``rounds`` calls of ``fn`` (seconds)."""
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    import comani  # noqa: F401  (sets the headless MUJOCO_GL default before MuJoCo loads)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="mod")
    parser.add_argument("--steps", type=int, default=40, help="control steps per round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--image-size", type=int, default=128)
    args = parser.parse_args()

    import mujoco
    from rich.console import Console
    from rich.table import Table

    from comani.sim import make_env
    from comani.sim.rotations import matrix_to_rotvec
    from comani.tasks import suite_tasks

    started = time.perf_counter()
    env = make_env(args.suite, image_size=args.image_size)
    build_s = time.perf_counter() - started
    task = suite_tasks(args.suite)[0]
    env.reset(task, 0)
    pos, rot = env.tcp_pose()
    # a reaching motion, so the controller works and contacts stay realistic
    action = np.concatenate([pos + np.array([0.1, -0.1, -0.25]), matrix_to_rotvec(rot), [-1.0]])
    saved = env.get_state()
    model, data, substeps = env.model, env.data, env.n_substeps

    def physics() -> None:
        env.set_state(saved)
        for _ in range(args.steps * substeps):
            mujoco.mj_step(model, data)

    def control() -> None:
        env.set_state(saved)
        for _ in range(args.steps):
            env.step(action)

    raw, lean = [], []
    for _ in range(args.rounds):  # interleaved, so load changes hit both alike
        raw.append(best_of(1, physics) / args.steps)
        lean.append(best_of(1, control) / args.steps)
    raw_step, env_step = min(raw), min(lean)

    reset_s = best_of(20, lambda: env.reset(task, 1))
    first_render = best_of(1, lambda: env.render())  # builds the GL context, uploads textures
    rgb_s = best_of(10, lambda: env.render())

    depth_seg_s = best_of(10, lambda: env.cameras.render(frozenset({"depth", "segmentation"})))
    point_keys = frozenset({"actor_points", "patient_points", "target_points"})
    perception_s = best_of(10, lambda: env.observe(point_keys))
    scene_s = best_of(10, lambda: env.observe({"scene_points"}))
    env.close()

    table = Table(title=f"CoMani sim benchmark ({args.suite}, {args.image_size}² camera)")
    table.add_column("measure")
    table.add_column("value", justify="right")
    rows = [
        ("build (compile + first reset)", f"{build_s:.2f} s"),
        (f"raw physics ({substeps} x mj_step)", f"{raw_step * 1e3:.2f} ms"),
        ("  per mj_step", f"{raw_step / substeps * 1e6:.0f} µs"),
        ("CoMani env.step", f"{env_step * 1e3:.2f} ms"),
        ("ratio env.step / physics (target <= 1.3)", f"{env_step / raw_step:.2f}"),
        ("reset (matched state k)", f"{reset_s * 1e3:.2f} ms"),
        ("first render (GL context + textures)", f"{first_render:.2f} s"),
        ("render RGB", f"{rgb_s * 1e3:.1f} ms/frame"),
        ("render depth + segmentation", f"{depth_seg_s * 1e3:.1f} ms"),
        ("perception (actor + patient + target)", f"{perception_s * 1e3:.1f} ms"),
        ("scene_points (1024)", f"{scene_s * 1e3:.1f} ms"),
    ]
    for name, value in rows:
        table.add_row(name, value)
    Console().print(table)


if __name__ == "__main__":
    main()
