"""``comani bench``: what an evaluation costs, and where the time goes.

Three measurements in one run, on the same scene:

* **env steps/s** and their cost relative to raw physics: one ``env.step`` (a 20 Hz control step)
  against ``n_substeps`` (25) bare ``mujoco.mj_step`` calls from the same saved state, so the
  ratio is the price of the controller, the world state and the proprioceptive observation
  (the method of ``bench_sim.py``, whose ``best_of`` this reuses). Timed **without rendering**:
  the env's observation keys are the proprioceptive ones while it runs, whatever the policy
  observes;
* **policy latency** per ``infer`` call (median and 95th percentile), and for a policy that
  observes camera keys the **observation** of one call apart: ``env.observe`` with the
  policy's keys, split into its **rendering** (the GL draws, counted) and its **perception**
  (points, crops and copies made from the renders), then the full pipeline (observation +
  infer);
* **episodes/min** of the real evaluation runner (``comani evaluate``'s code path, one worker),
  plus the set-up time (scene build, policy load) that a run pays once per worker;
* with ``--envs-per-worker 1,4,8``: episodes/min of one worker stepping N environments and
  asking the policy once per batch (``comani evaluate --envs-per-worker N``), side by side,
  the same episodes at each N, timed from the first episode to the last record (set-up apart).

Results go to ``benchmarks/results/bench_eval-<suite>-<policy>-<time>.json`` with the context
every benchmark result carries (git revision, time, CPUs, load average:
``comani.benchmark_results``), so numbers from different machines are not compared by accident.

    python benchmarks/bench_eval.py --suite mod --policy scripted     # or: comani bench
    python benchmarks/bench_eval.py --policy graphpoint --device cuda --envs-per-worker 1,4,8
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for _path in (REPO, REPO / "benchmarks"):  # run as a script from anywhere; bench_sim beside us
    if str(_path) not in sys.path:
        sys.path.insert(0, str(_path))

from comani.benchmark_results import RESULTS_DIR, write_benchmark_result  # noqa: E402
from comani.protocol import STATE_KEYS  # noqa: E402
from comani.tasks import parse_task_list  # noqa: E402


def hold_action(obs: dict[str, Any]) -> np.ndarray:
    """Absolute action that keeps the TCP where it is with the gripper open (a cheap no-op)."""
    from comani.sim.rotations import quat_to_rotvec

    return np.concatenate([np.asarray(obs["eef_pos"], float),
                           quat_to_rotvec(np.asarray(obs["eef_quat"], float)), [-1.0]])


def time_env_steps(env: Any, obs: dict[str, Any], steps: int, rounds: int = 3,
                   observation_keys: frozenset[str] = STATE_KEYS
                   ) -> dict[str, float | None]:
    """Seconds per env.step and per bare mj_step, from the same saved state.

    Same method as ``bench_sim.py`` (its ``best_of``; rounds interleaved so a load change hits
    both alike; the best round of each), so the two benchmarks' ratios agree. The steps carry
    the proprioceptive keys only (no rendering: :func:`time_pipeline` times the observation);
    ``observation_keys`` are the env's again afterwards.
    """
    env.set_observation_keys(STATE_KEYS)
    try:
        return _time_env_steps(env, obs, steps, rounds)
    finally:
        env.set_observation_keys(observation_keys)


def _time_env_steps(env: Any, obs: dict[str, Any], steps: int, rounds: int
                    ) -> dict[str, float | None]:
    from bench_sim import best_of

    action = hold_action(obs)
    saved = env.get_state() if hasattr(env, "get_state") else None

    def control() -> None:
        if saved is not None:
            env.set_state(saved)
        for _ in range(steps):
            env.step(action)

    model, data = getattr(env, "model", None), getattr(env, "data", None)
    if model is None or data is None:  # the fake env has no physics
        per_env_step = best_of(rounds, control) / steps
        return {"env_step_ms": 1e3 * per_env_step, "env_steps_per_s": 1.0 / per_env_step,
                "mj_step_us": None, "substeps": None, "env_step_over_physics": None}
    import mujoco

    substeps = int(env.n_substeps)

    def physics() -> None:
        env.set_state(saved)
        for _ in range(steps * substeps):
            mujoco.mj_step(model, data)

    raw, lean = [], []
    for _ in range(rounds):
        raw.append(best_of(1, physics) / steps)
        lean.append(best_of(1, control) / steps)
    per_env_step, per_physics = min(lean), min(raw)
    return {"env_step_ms": 1e3 * per_env_step, "env_steps_per_s": 1.0 / per_env_step,
            "mj_step_us": 1e6 * per_physics / substeps, "substeps": substeps,
            "env_step_over_physics": per_env_step / per_physics}


def time_policy(policy: Any, obs: dict[str, Any], calls: int) -> dict[str, float]:
    """Milliseconds per ``policy.infer`` (after one warm-up call, which may compile or load)."""
    policy.infer(obs)
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        policy.infer(obs)
        times.append(1e3 * (time.perf_counter() - start))
    return {"policy_ms_median": statistics.median(times),
            "policy_ms_p95": float(np.percentile(times, 95)), "policy_calls": calls}


class TimedCameras:
    """Stands in for ``env.cameras`` and adds up the time its ``render`` calls take (and how
    many of them draw), so an observation's rendering and perception can be told apart."""

    def __init__(self, cameras: Any) -> None:
        self.cameras = cameras
        self.seconds = 0.0
        self.draws = 0

    def render(self, images: frozenset[str], *args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        try:
            return self.cameras.render(images, *args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - start
            self.draws += bool(images)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.cameras, name)


def time_pipeline(env: Any, policy: Any, calls: int) -> dict[str, float]:
    """Milliseconds per policy call *including* the observation it consumes (``env.observe``
    with the policy's keys), i.e. what a deployed call costs, with the observation split into
    rendering (time inside ``env.cameras.render``) and perception (the rest of it)."""
    keys = STATE_KEYS | frozenset(getattr(policy, "observation_keys", ()))
    policy.infer(env.observe(keys))  # warm-up: GL context, renderers, first inference
    cameras = env.cameras
    timed = env.cameras = TimedCameras(cameras)
    observe, render, total = [], [], []
    try:
        for _ in range(calls):
            timed.seconds = 0.0
            start = time.perf_counter()
            obs = env.observe(keys)
            middle = time.perf_counter()
            policy.infer(obs)
            end = time.perf_counter()
            observe.append(1e3 * (middle - start))
            render.append(1e3 * timed.seconds)
            total.append(1e3 * (end - start))
    finally:
        env.cameras = cameras
    median = statistics.median(total)
    return {"perception_ms_median": statistics.median(observe),
            "render_ms_median": statistics.median(render),
            "points_ms_median": statistics.median(o - r for o, r in zip(observe, render,
                                                                         strict=True)),
            "renders_per_observation": timed.draws / calls,
            "pipeline_ms_median": median, "pipeline_hz": 1e3 / median}


def time_episodes(suite: str, policy: str, checkpoint: str | None, variant: str | None,
                  episodes: int, max_steps: int | None, fake: bool, envs_per_worker: int = 1,
                  perception: str | None = None) -> dict[str, float]:
    """Episodes/min through the evaluation runner itself (records, checkers and all).

    ``episodes_per_min`` divides by the episodes' own wall times (one env: they do not
    overlap); ``run_episodes_per_min`` by the time from the first episode's start to the last
    record, which is what N interleaved environments are compared by.
    """
    from comani.evaluation import fakes
    from comani.evaluation.records import EPISODES_FILE, read_episodes
    from comani.evaluation.request import EvaluationRequest
    from comani.evaluation.runner import evaluate_request
    from comani.progress import NoProgress

    with tempfile.TemporaryDirectory(prefix="comani-bench-") as out_dir:
        start = time.perf_counter()
        request = EvaluationRequest(
            policy, suite, tasks="0", trials=episodes, out_dir=out_dir, checkpoint=checkpoint,
            variant=variant, max_steps=max_steps, env_factory=fakes.make_env if fake else None,
            episode_fn=(fakes.run_episode if envs_per_worker == 1 else fakes.play_episode)
            if fake else None, envs_per_worker=envs_per_worker, perception=perception)
        summary = evaluate_request(request, progress=NoProgress)
        total = time.perf_counter() - start
        records = read_episodes(Path(out_dir) / EPISODES_FILE)
    in_episodes = sum(r["wall_time"] for r in records)
    steps = sum(int(r["result"].get("steps") or 0) for r in records)
    return {"episodes": len(records), "episodes_per_min": 60.0 * len(records) / in_episodes,
            "episode_steps_per_s": steps / in_episodes, "mean_episode_steps": steps / len(records),
            "setup_s": total - in_episodes,
            "run_episodes_per_min": 60.0 * len(records) / max(summary.play_s, 1e-9),
            "run_setup_s": summary.setup_s,
            "success_rate": sum(bool(r["result"]["success"]) for r in records) / len(records)}


def time_batched(suite: str, policy: str, checkpoint: str | None, variant: str | None,
                 episodes: int, max_steps: int | None, fake: bool, envs: Sequence[int]
                 ) -> list[dict[str, Any]]:
    """Episodes/min at each ``--envs-per-worker`` N in ``envs``, the same episodes each time
    (at least max(N) of them, so every environment has one)."""
    count = max(episodes, *envs)
    rows = []
    for n in envs:
        measured = time_episodes(suite, policy, checkpoint, variant, count, max_steps, fake,
                                 envs_per_worker=n)
        rows.append({"envs_per_worker": n, "episodes": measured["episodes"],
                     "episodes_per_min": measured["run_episodes_per_min"],
                     "setup_s": measured["run_setup_s"],
                     "success_rate": measured["success_rate"]})
    base = rows[0]["episodes_per_min"]
    for row in rows:
        row["speedup_vs_first"] = row["episodes_per_min"] / base
    return rows


def run_bench(suite: str = "mod", policy: str = "scripted", checkpoint: str | None = None,
              variant: str | None = None, episodes: int = 2, steps: int = 200, calls: int = 50,
              max_steps: int | None = None, fake: bool = False,
              envs_per_worker: Sequence[int] = (), perception: str | None = None
              ) -> dict[str, Any]:
    """All three measurements (and, for ``envs_per_worker``, batched episodes/min at each N),
    the env perceiving as the ``--perception`` spec says; returns the JSON-able result."""
    from comani.sim.perception_spec import parse_perception
    from policies.registry import make_policy

    if fake:
        from comani.evaluation.fakes import make_env
    else:
        from comani.sim import make_env

    spec = parse_perception(perception)
    if fake and not spec.is_default:
        from comani.errors import CoManiValueError

        raise CoManiValueError(f"--perception {spec.name} needs the simulator (the fake env "
                               "has no cameras); drop --fake or the --perception setting")
    task = parse_task_list("0", suite)[0]
    built = time.perf_counter()
    the_policy = make_policy(policy, checkpoint=checkpoint, variant=variant)
    needs_camera = bool(frozenset(getattr(the_policy, "observation_keys", ())) - STATE_KEYS)
    env = (make_env(suite, control=getattr(the_policy, "control", "absolute"))
           if fake else make_env(suite, camera=needs_camera,
                                 control=getattr(the_policy, "control", "absolute")))
    setup_s = time.perf_counter() - built
    if not spec.is_default:
        from comani.sim.perception import perception_from_spec

        env.set_perception(perception_from_spec(spec))
    try:
        keys = STATE_KEYS | frozenset(getattr(the_policy, "observation_keys", ()))
        env.set_observation_keys(keys)
        obs = env.reset(task, 0)
        the_policy.reset(task.subtasks[0].instruction, task.subtasks[0])
        latency = time_policy(the_policy, obs, calls)
        if needs_camera and not fake:
            latency.update(time_pipeline(env, the_policy, max(calls // 5, 5)))
        obs = env.reset(task, 0)
        stepping = time_env_steps(env, obs, steps, observation_keys=keys)
    finally:
        env.close()
    running = time_episodes(suite, policy, checkpoint, variant, episodes, max_steps, fake,
                            perception=perception)
    batched = {"batched": time_batched(suite, policy, checkpoint, variant, episodes, max_steps,
                                       fake, envs_per_worker)} if envs_per_worker else {}
    return {
        "suite": suite, "policy": policy, "checkpoint": checkpoint, "variant": variant,
        "fake_env": fake, "perception": spec.name,
        "task": {"paper_index": task.paper_index.value, "code_id": task.code_id.value},
        "env_and_policy_setup_s": setup_s,
        **stepping, **latency, **running, **batched,
    }


def write_result(result: dict[str, Any], out_dir: Path = RESULTS_DIR) -> Path:
    return write_benchmark_result("bench_eval", result, out_dir,
                                  tag=f"{result['suite']}-{result['policy']}")


ROWS = (
    ("env.step (no rendering)", "env_step_ms", "{:.2f} ms"),
    ("env steps/s (no rendering)", "env_steps_per_s", "{:.0f}"),
    ("mj_step", "mj_step_us", "{:.1f} µs"),
    ("env.step / (substeps x mj_step)", "env_step_over_physics", "{:.2f}x"),
    ("policy.infer (median)", "policy_ms_median", "{:.2f} ms"),
    ("policy.infer (p95)", "policy_ms_p95", "{:.2f} ms"),
    ("observation per call (render + perception)", "perception_ms_median", "{:.1f} ms"),
    ("  rendering", "render_ms_median", "{:.1f} ms"),
    ("  GL draws per observation", "renders_per_observation", "{:.1f}"),
    ("  perception (points from the renders)", "points_ms_median", "{:.1f} ms"),
    ("full pipeline per call", "pipeline_ms_median", "{:.1f} ms"),
    ("full pipeline rate", "pipeline_hz", "{:.1f} Hz"),
    ("episodes/min (1 worker)", "episodes_per_min", "{:.2f}"),
    ("steps/s inside episodes", "episode_steps_per_s", "{:.0f}"),
    ("set-up per worker", "setup_s", "{:.1f} s"),
)


def print_table(result: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    title = (f"comani bench: {result['suite']} task {result['task']['paper_index']}, "
             f"policy {result['policy']}{' (fake env)' if result['fake_env'] else ''}, "
             f"{os.cpu_count()} CPUs")
    table = Table(title=title, title_justify="left")
    table.add_column("measure")
    table.add_column("value", justify="right")
    for label, key, fmt in ROWS:
        value = result.get(key)
        if value is not None or not key.startswith(("perception", "pipeline", "render",
                                                     "points")):
            table.add_row(label, "n/a" if value is None else fmt.format(value))
    Console().print(table)
    if result.get("batched"):
        Console().print(batched_table(result))


def batched_table(result: dict[str, Any]) -> Any:
    """``--envs-per-worker``: one column per N, side by side."""
    from rich.table import Table

    rows = result["batched"]
    table = Table(title=f"one worker, N environments, one policy call per batch "
                        f"({rows[0]['episodes']} episodes at each N)", title_justify="left")
    table.add_column("envs per worker")
    for row in rows:
        table.add_column(str(row["envs_per_worker"]), justify="right")
    table.add_row("episodes/min", *(f"{r['episodes_per_min']:.1f}" for r in rows))
    table.add_row("vs the first N", *(f"{r['speedup_vs_first']:.2f}x" for r in rows))
    table.add_row("set-up (policy, N envs)", *(f"{r['setup_s']:.1f} s" for r in rows))
    table.add_row("success rate", *(f"{100 * r['success_rate']:.0f}%" for r in rows))
    return table


def parse_envs(text: str | None) -> list[int]:
    """``--envs-per-worker 1,4,8`` -> [1, 4, 8] (each at least 1)."""
    if not text:
        return []
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        values = []
    if not values or min(values) < 1:
        from comani.errors import CoManiValueError

        raise CoManiValueError(f"--envs-per-worker takes counts of at least 1, comma-separated "
                               f"(e.g. 1,4,8), got {text!r}")
    return values


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suite", default="mod")
    parser.add_argument("--policy", default="scripted")
    parser.add_argument("--checkpoint")
    parser.add_argument("--variant")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--calls", type=int, default=50)
    parser.add_argument("--max-steps", type=int)
    parser.add_argument("--fake", action="store_true")
    parser.add_argument("--envs-per-worker", help="e.g. 1,4,8: batched episodes/min at each N")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    parser.add_argument("--perception", help="a --perception spec (e.g. decimate:mm=1)")
    args = parser.parse_args()
    from policies.common.runtime import DEVICE_ENV, resolve_device

    os.environ[DEVICE_ENV] = resolve_device(args.device)  # as `comani bench --device` does
    bench_result = run_bench(args.suite, args.policy, args.checkpoint, args.variant,
                             args.episodes, args.steps, args.calls, args.max_steps, args.fake,
                             parse_envs(args.envs_per_worker), args.perception)
    print_table(bench_result)
    print(f"wrote {write_result(bench_result)}")
