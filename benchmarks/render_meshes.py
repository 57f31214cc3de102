"""Perception on decimated render meshes against the full meshes, side by side.

    MUJOCO_GL=egl .venv/bin/python benchmarks/render_meshes.py --tasks 0,4,8 --scenes 2 --mm 1

Every ``--every``-th state of scripted-expert CoMani-Mod episodes is perceived twice,
interleaved, each time afresh (no track history): once with the default perception, once with
``--perception decimate:mm=X``. Reported: CPU per perceived frame
(renders + points), milliseconds per depth + segmentation draw of each view, the faces drawn,
how many pixels are labelled otherwise, and, per patient and target, how far the centroid of
everything the views see of it moves and how much its visible pixel count changes (every
visible pixel, so point sampling plays no part). JSON to
``benchmarks/results/render_meshes-<time>.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import comani  # noqa: F401  (sets the headless MUJOCO_GL default before MuJoCo loads)

RESULTS = Path(__file__).parent / "results"
KEYS = ("patient_points", "target_points")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="0,4,8", help="CoMani-Mod paper indices")
    parser.add_argument("--scenes", type=int, default=2, help="expert episodes per task")
    parser.add_argument("--mm", type=float, default=1.0, help="decimation tolerance (mm)")
    parser.add_argument("--every", type=int, default=5, help="perceive every k-th state")
    args = parser.parse_args()

    from rich.console import Console

    from comani.datagen.source_demos import run_expert
    from comani.sim import make_env
    from comani.sim.perception import Perception
    from comani.tasks import Suite, parse_task_list

    console = Console()
    env = make_env("mod", image_size=128)
    tolerance = args.mm / 1000
    started = time.perf_counter()
    render_model = env.cameras.renderer(mesh_tolerance=tolerance)._model
    decimate_s = time.perf_counter() - started
    perceptions = {"full": Perception(), "decimated": Perception(mesh_tolerance=tolerance)}
    cpu = {name: 0.0 for name in perceptions}
    gaps: dict[str, list[float]] = {key: [] for key in KEYS}
    pixel_change: dict[str, list[float]] = {key: [] for key in KEYS}
    tasks = parse_task_list(args.tasks, Suite.MOD)
    env.reset(tasks[0], 0)
    for perception in perceptions.values():  # GL contexts and first draws out of the timing
        env.set_perception(perception)
        env.observe(KEYS)
    frames = 0
    for task in tasks:
        for k in range(args.scenes):
            env.reset(task, k)
            episode = run_expert(env, task)
            for t in range(0, len(episode.states), args.every):
                env.set_state(episode.states[t])
                env.step_count = t
                observed = {}
                for name, perception in perceptions.items():
                    perception.reset()  # each state perceived afresh, both seeded alike
                    perception.rng = np.random.default_rng([t, k])
                    env.set_perception(perception)
                    start = time.process_time()
                    observed[name] = env.observe(KEYS)
                    cpu[name] += time.process_time() - start
                subtask = task.subtasks[0]
                views = {name: view_frames(env, tol)
                         for name, tol in (("full", 0.0), ("decimated", tolerance))}
                for key, entity in (("patient_points", subtask.patient),
                                    ("target_points", subtask.target)):
                    if entity is None:
                        continue
                    full, fast = (visible_surface(entity, views["full"]),
                                  visible_surface(entity, views["decimated"]))
                    if full.pixels and fast.pixels:
                        gaps[key].append(float(np.linalg.norm(
                            full.world_points.mean(0) - fast.world_points.mean(0))))
                        pixel_change[key].append(abs(fast.pixels - full.pixels) / full.pixels)
                frames += 1
            console.print(f"[dim]{task.label} scene {k}: {len(episode.states)} states[/]")
    env.set_perception(Perception())
    draws = {view: draw_ms(env, view, tolerance) for view in ("front", "wrist")}
    labels = {view: relabelled_share(env, view, tolerance) for view in ("front", "wrist")}
    rgb = {view: rgb_on_decimated_meshes(env, view, tolerance) for view in ("front", "wrist")}
    result = {
        "tolerance_mm": args.mm, "tasks": args.tasks, "scenes": args.scenes, "frames": frames,
        "faces": {"full": int(env.model.mesh_facenum.sum()),
                  "decimated": int(render_model.mesh_facenum.sum())},
        "decimation_s_first_env": round(decimate_s, 1),
        "perception_cpu_ms_per_frame": {n: round(1000 * c / frames, 2) for n, c in cpu.items()},
        "draw_ms": draws, "relabelled_pixel_share_last_state": labels,
        "rgb_on_decimated_meshes_last_state": rgb,
        "visible_centroid_gap_mm": {key: summary(v, 1000) for key, v in gaps.items() if v},
        "visible_pixel_change_share": {key: summary(v, 1) for key, v in pixel_change.items()
                                       if v},
    }
    speedup = cpu["full"] / cpu["decimated"]
    console.print_json(json.dumps(result))
    console.print(f"perception CPU per frame: {speedup:.2f}x faster with decimate:mm={args.mm:g}")
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"render_meshes-{time.strftime('%Y%m%d-%H%M%S')}.json"
    path.write_text(json.dumps(result, indent=1) + "\n")
    console.print(f"wrote {path}")


def summary(values: list[float], scale: float) -> dict[str, float]:
    return {"median": round(scale * float(np.median(values)), 3),
            "p95": round(scale * float(np.percentile(values, 95)), 3),
            "max": round(scale * float(np.max(values)), 3)}


def view_frames(env, tolerance: float) -> list:
    """Depth + segmentation of the default views now, drawn with ``tolerance``."""
    from comani.sim.perception import DEFAULT_VIEWS

    images = frozenset({"depth", "segmentation"})
    return [env.cameras.render(images, camera=view, mesh_tolerance=tolerance)
            for view in DEFAULT_VIEWS]


def visible_surface(entity, frames: list):
    """What ``frames`` see of ``entity``: every visible pixel, back-projected."""
    from comani.sim.perception import Perception

    return Perception().visible_surface(entity, frames)


def draw_ms(env, view: str, tolerance: float, rounds: int = 20) -> dict[str, float]:
    """Best-of-``rounds`` milliseconds of one depth + segmentation draw, interleaved."""
    times: dict[str, list[float]] = {"full": [], "decimated": []}
    images = frozenset({"depth", "segmentation"})
    for _ in range(rounds):
        for name, tol in (("full", 0.0), ("decimated", tolerance)):
            start = time.perf_counter()
            env.cameras.render(images, camera=view, mesh_tolerance=tol)
            times[name].append(time.perf_counter() - start)
    return {name: round(1000 * min(v), 2) for name, v in times.items()}


def relabelled_share(env, view: str, tolerance: float) -> float:
    images = frozenset({"depth", "segmentation"})
    full = env.cameras.render(images, camera=view).segmentation
    fast = env.cameras.render(images, camera=view, mesh_tolerance=tolerance).segmentation
    return round(float(np.mean(full != fast)), 5)


def rgb_on_decimated_meshes(env, view: str, tolerance: float, rounds: int = 20
                            ) -> dict[str, float]:
    """What CoMani does not do, measured: the RGB + depth draw (what ``add-obs`` renders for
    the image baselines) on the decimated meshes. Best-of-``rounds`` ms each way, interleaved,
    and how much the image changes (decimation welds texture seams, so colours move too)."""
    from comani.sim.camera import CAMERA_ALIASES, rgb_and_depth_buffer, visible_geoms_option

    option, camera = visible_geoms_option(), CAMERA_ALIASES[view]
    renderers = {"full": env.cameras.renderer(), "decimated":
                 env.cameras.renderer(mesh_tolerance=tolerance)}
    times: dict[str, list[float]] = {name: [] for name in renderers}
    images = {}
    for _ in range(rounds):
        for name, renderer in renderers.items():
            start = time.perf_counter()
            renderer.update_scene(env.data, camera=camera, scene_option=option)
            images[name] = rgb_and_depth_buffer(renderer)[0].astype(int)
            times[name].append(time.perf_counter() - start)
    change = np.abs(images["full"] - images["decimated"])
    return {**{f"{name}_ms": round(1000 * min(v), 2) for name, v in times.items()},
            "mean_abs_change": round(float(change.mean()), 3),
            "pixel_share_changed_over_8": round(float(np.mean(change.max(axis=-1) > 8)), 4)}


if __name__ == "__main__":
    main()
