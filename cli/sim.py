"""``comani scenes`` (generate + validate the matched initial states) and ``comani render``."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.tasks import SuiteChoice

#: Colours (RGB) of the entity points drawn by ``comani render --points``.
POINT_COLOURS = {
    "actor_points": (255, 60, 60),
    "patient_points": (60, 220, 60),
    "target_points": (60, 140, 255),
}


def scenes(
    suite: SuiteChoice = typer.Option(..., "--suite", "-s", help="Suite to generate states for."),
    count: int = typer.Option(50, "--count", "-n", min=1, help="Number of initial states."),
    seed: int = typer.Option(0, "--seed", help="Seed of the placement sampler."),
    out: Path | None = typer.Option(
        None, "--out", help="Write here instead of comani/data/scenes/<suite>.json."),
    goal_check: bool = typer.Option(
        True, "--goal-check/--no-goal-check",
        help="Reject states where a task goal already holds (needs comani.checkers)."),
    check_only: bool = typer.Option(
        False, "--check", help="Only re-validate the stored file; write nothing."),
) -> None:
    """Generate, validate and store a suite's matched initial scenes (state k = same scene for
    every task of the suite)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    from comani.sim import make_env
    from comani.sim.scenes import generate_scene_set, load_scene_set, validate_scene_set

    console = Console()
    env = make_env(suite.value)
    try:
        if check_only:
            scene_set = load_scene_set(suite.value, out)
            with Progress("[progress.description]{task.description}", BarColumn(),
                          MofNCompleteColumn(), TimeElapsedColumn(), console=console) as progress:
                bar = progress.add_task(f"checking {env.suite.title}", total=len(scene_set))
                failures = validate_scene_set(
                    env, scene_set, goal_check=None if goal_check else False,
                    progress=lambda done: progress.update(bar, completed=done))
            for index, problems in failures.items():
                console.print(f"[red]state {index}[/]: {'; '.join(problems)}")
            console.print(f"{len(scene_set) - len(failures)}/{len(scene_set)} states valid")
            raise typer.Exit(1 if failures else 0)
        with Progress("[progress.description]{task.description}", BarColumn(),
                      MofNCompleteColumn(), TimeElapsedColumn(), console=console) as progress:
            bar = progress.add_task(f"{env.suite.title} scenes", total=count)
            scene_set = generate_scene_set(
                env, count, seed, goal_check=None if goal_check else False,
                progress=lambda done: progress.update(bar, completed=done),
            )
        path = scene_set.save(out)
        rejected = ", ".join(f"{k}: {v}" for k, v in scene_set.meta["rejections"].items())
        console.print(
            f"wrote {len(scene_set)} states (seed {seed}, version {scene_set.version}, "
            f"goal check {'on' if scene_set.meta['goal_check'] else 'OFF'}) to {path}"
            + (f"\nredrawn: {rejected}" if rejected else "")
        )
    finally:
        env.close()


def render(
    suite: SuiteChoice = typer.Option(..., "--suite", "-s"),
    task: str = typer.Option("0", "--task", "-t", help="Paper index (Table I), or code:N."),
    init: int = typer.Option(0, "--init", "-k", min=0, help="Initial state index."),
    out: Path = typer.Option(Path("frame.png"), "--out", "-o", help="PNG file to write."),
    size: int = typer.Option(512, "--size", help="Image width and height in pixels."),
    points: bool = typer.Option(False, "--points", help="Overlay actor/patient/target points."),
) -> None:
    """Render the default camera for one task and initial state."""
    import cv2
    import numpy as np

    from comani.sim import make_env
    from comani.sim.camera import camera_model
    from comani.tasks import parse_task_ref

    chosen = parse_task_ref(task, suite.value)
    env = make_env(suite.value, image_size=size)
    try:
        env.reset(chosen, init)
        image = env.render(size, size).copy()
        if points:
            keys = frozenset(POINT_COLOURS)
            observed = env.observe(keys)
            camera = camera_model(env, size, size)
            for key, colour in POINT_COLOURS.items():
                cloud = observed[key]
                if not np.any(cloud):
                    continue
                for u, v in camera.project(cloud):
                    cv2.circle(image, (int(u), int(v)), max(2, size // 128), colour, -1)
        out.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out), image[..., ::-1])
    finally:
        env.close()
    typer.echo(f"{chosen.label} (paper {chosen.paper_index.value}, code:{chosen.code_id.value}), "
               f"init {init} -> {out}")


def register(app: typer.Typer) -> None:
    app.command("scenes")(scenes)
    app.command("render")(render)
