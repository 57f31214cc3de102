"""What one ``env.step`` costs beyond its physics: this checkout beside an older revision, in one
process, and where the remaining time goes.

* **old vs new**: the ``comani.sim`` step code of ``--revision`` (its ``rotations``,
  ``controller`` and ``env`` modules, read with ``git show`` and loaded beside this checkout's)
  and this checkout's, stepped through the same reaching motion from the same state in
  interleaved rounds; the best round of each, wall clock and CPU time of this thread (on a
  machine shared with other jobs the CPU time is the steadier of the two). Both end in the same
  state, bit for bit, or the benchmark says so.
* **where the time goes** (this checkout): the same trajectory built up one part at a time,
  from recorded per-substep controls: bare ``mj_step`` -> the env's substep loop with the
  end-of-step ``mj_forward`` -> + the controller's per-control-step refresh (Jacobian, mass
  matrix, Λ, null space) -> + its per-substep law -> ``env.step`` (action check and frame
  conversion, world state, proprioceptive observation). No rendering anywhere.

The issue's ratio is env.step / (25 x mj_step); ``comani bench`` reports it too, against bare
``mj_step`` calls from the same saved state (there the arm is not driven, so the physics differ
a little from the driven trajectory's used here).

    MUJOCO_GL=egl python benchmarks/bench_step.py [--steps 40] [--rounds 7] [--revision 0b1b2b0]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(REPO))

#: The last revision before the step was tuned (issue 21).
BEFORE_TUNING = "0b1b2b0"
#: The step code read from ``--revision``, in import order.
STEP_MODULES = ("comani.sim.rotations", "comani.sim.controller", "comani.sim.env")


def load_revision(revision: str, names: tuple[str, ...] = STEP_MODULES) -> dict[str, Any]:
    """``names`` as they were at ``revision``, as modules of their own: while they load, each
    is what ``sys.modules`` holds under its name (so the old env binds the old controller);
    afterwards the checkout's modules are back."""
    saved = {name: sys.modules.get(name) for name in names}
    loaded = {}
    try:
        for name in names:
            path = name.replace(".", "/") + ".py"
            source = subprocess.run(["git", "-C", str(REPO), "show", f"{revision}:{path}"],
                                    capture_output=True, text=True, check=True).stdout
            module = types.ModuleType(name)
            module.__file__ = f"{revision}:{path}"
            sys.modules[name] = module
            exec(compile(source, module.__file__, "exec"), module.__dict__)
            loaded[name] = module
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module
    return loaded


def best(rounds: int, runs: dict[str, Callable[[], None]], per: int) -> dict[str, dict]:
    """Best wall and CPU (this thread) milliseconds per ``per`` of each run, rounds interleaved
    so a load change hits them all alike."""
    out = {name: {"wall_ms": float("inf"), "cpu_ms": float("inf")} for name in runs}
    for _ in range(rounds):
        for name, run in runs.items():
            wall, cpu = time.perf_counter(), time.thread_time()
            run()
            wall, cpu = time.perf_counter() - wall, time.thread_time() - cpu
            out[name]["wall_ms"] = min(out[name]["wall_ms"], 1e3 * wall / per)
            out[name]["cpu_ms"] = min(out[name]["cpu_ms"], 1e3 * cpu / per)
    return out


class ReplayController:
    """Writes recorded per-substep controls instead of computing them (``refresh``: the real
    controller's ``set_action`` still runs, to time it)."""

    def __init__(self, controls: list[np.ndarray], data: Any, refresh: Any = None) -> None:
        self.controls, self.data, self.refresh = controls, data, refresh
        self.next = iter(())

    def rewind(self) -> None:
        self.next = iter(self.controls)

    def set_action(self, action: np.ndarray) -> None:
        if self.refresh is not None:
            self.refresh.set_action(action)

    def apply(self) -> None:
        self.data.ctrl[:] = next(self.next)


def reaching_action(env: Any) -> np.ndarray:
    """The bench_sim motion: 10 cm forward, 10 cm right, 25 cm down, gripper open."""
    from comani.sim.rotations import matrix_to_rotvec

    pos, rot = env.tcp_pose()
    return np.concatenate([pos + np.array([0.1, -0.1, -0.25]), matrix_to_rotvec(rot), [-1.0]])


def record_controls(env: Any, task: Any, action: np.ndarray, steps: int) -> list[np.ndarray]:
    """The ``ctrl`` the env's controller writes at every substep of ``steps`` steps."""
    controller, data = env.controller, env.data
    controls: list[np.ndarray] = []

    class Recording:
        def set_action(self, act: np.ndarray) -> None:
            controller.set_action(act)

        def apply(self) -> None:
            controller.apply()
            controls.append(data.ctrl.copy())

    env.reset(task, 0)
    env.controller = Recording()
    try:
        for _ in range(steps):
            env.step(action)
    finally:
        env.controller = controller
    return controls


def bare_physics(env: Any, task: Any, controls: list[np.ndarray]) -> Callable[[], None]:
    """25 x ``mj_step`` per control step, replaying ``controls``: the physics of the driven
    trajectory with nothing else."""
    import mujoco

    model, data = env.model, env.data

    def run() -> None:
        env.reset(task, 0)
        for control in controls:
            data.ctrl[:] = control
            mujoco.mj_step(model, data)
    return run


def old_vs_new(old_env: Any, new_env: Any, task: Any, steps: int, rounds: int
               ) -> dict[str, Any]:
    new_env.reset(task, 0)
    action = reaching_action(new_env)
    controls = record_controls(new_env, task, action, steps)

    def stepping(env: Any) -> Callable[[], None]:
        def run() -> None:
            env.reset(task, 0)
            for _ in range(steps):
                env.step(action)
        return run

    timed = best(rounds, {"physics": bare_physics(new_env, task, controls),
                          "old": stepping(old_env), "new": stepping(new_env)}, steps)
    ends = []
    for env in (old_env, new_env):
        stepping(env)()
        ends.append(env.get_state())
    for name in ("old", "new"):
        for clock in ("wall", "cpu"):
            timed[name][f"{clock}_over_physics"] = (timed[name][f"{clock}_ms"]
                                                    / timed["physics"][f"{clock}_ms"])
    return {**timed, "identical_end_state": bool(np.array_equal(ends[0], ends[1]))}


def breakdown(env: Any, task: Any, steps: int, rounds: int) -> list[dict[str, Any]]:
    """The parts of the step, cumulative, on one trajectory (see the module docstring)."""
    env.reset(task, 0)
    action = reaching_action(env)
    controller, data = env.controller, env.data
    controls = record_controls(env, task, action, steps)
    final = env.get_state()
    replay = ReplayController(controls, data)
    replay_refresh = ReplayController(controls, data, refresh=controller)
    converted = env._controller_action(action)

    def advancing(stand_in: Any) -> Callable[[], None]:
        def run() -> None:
            env.reset(task, 0)
            stand_in.rewind()
            env.controller = stand_in
            try:
                for _ in range(steps):
                    env.advance(converted)
            finally:
                env.controller = controller
        return run

    def controlled() -> None:
        env.reset(task, 0)
        for _ in range(steps):
            env.advance(converted)

    def stepped() -> None:
        env.reset(task, 0)
        for _ in range(steps):
            env.step(action)

    parts = {
        "physics: 25 x mj_step (recorded controls)": bare_physics(env, task, controls),
        "+ the env's substep loop and end-of-step mj_forward": advancing(replay),
        "+ controller refresh (per control step)": advancing(replay_refresh),
        "+ controller law (per substep)": controlled,
        "+ action check/conversion, world state, observation": stepped,
    }
    timed = best(rounds, parts, steps)
    if not np.array_equal(env.get_state(), final):
        raise AssertionError("the breakdown's runs left another state than the recording")
    rows, before = [], None
    base = timed[next(iter(parts))]
    for name, times in timed.items():
        row = {"part": name, **times,
               "wall_over_physics": times["wall_ms"] / base["wall_ms"],
               "cpu_over_physics": times["cpu_ms"] / base["cpu_ms"]}
        if before is not None:
            row["cpu_added_over_physics"] = row["cpu_over_physics"] - before["cpu_over_physics"]
        rows.append(row)
        before = row
    return rows


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suite", default="mod")
    parser.add_argument("--steps", type=int, default=40, help="control steps per round")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--revision", default=BEFORE_TUNING,
                        help="the older step code to compare with (a git revision)")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = parser.parse_args(argv)

    from comani.sim.env import CoManiEnv
    from comani.tasks import suite_tasks

    old_modules = load_revision(args.revision)
    task = suite_tasks(args.suite)[0]
    new_env = CoManiEnv(args.suite)
    old_env = old_modules["comani.sim.env"].CoManiEnv(args.suite)
    try:
        compared = old_vs_new(old_env, new_env, task, args.steps, args.rounds)
        parts = breakdown(new_env, task, args.steps, args.rounds)
    finally:
        old_env.close()
        new_env.close()

    print(f"env.step / (25 x mj_step), best of {args.rounds} interleaved rounds of "
          f"{args.steps} steps (load average {os.getloadavg()[0]:.1f}, "
          f"{os.cpu_count()} CPUs):")
    print(f"  {'':28s} {'wall ms':>8s} {'ratio':>6s} {'CPU ms':>8s} {'ratio':>6s}")
    for name, label in (("physics", "25 x mj_step"), ("old", f"env.step at {args.revision}"),
                        ("new", "env.step, this checkout")):
        row = compared[name]
        ratios = ((f"{row['wall_over_physics']:6.2f}", f"{row['cpu_over_physics']:6.2f}")
                  if name != "physics" else ("", ""))
        print(f"  {label:28s} {row['wall_ms']:8.2f} {ratios[0]:>6s} {row['cpu_ms']:8.2f} "
              f"{ratios[1]:>6s}")
    print(f"  same end state, bit for bit: {compared['identical_end_state']}")
    print("where this checkout's step goes (CPU time, cumulative; added share of physics):")
    for row in parts:
        added = row.get("cpu_added_over_physics")
        print(f"  {row['part']:54s} {row['cpu_ms']:7.2f} ms {row['cpu_over_physics']:5.2f}x"
              + (f"  (+{added:.3f})" if added is not None else ""))
    from comani.benchmark_results import write_benchmark_result

    result = {"revision": args.revision, "suite": args.suite, "steps": args.steps,
              "rounds": args.rounds, "old_vs_new": compared, "breakdown": parts}
    path = write_benchmark_result("bench_step", result, args.out)
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
