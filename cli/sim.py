"""``comani scenes`` (generate + validate the matched initial states) and ``comani render``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cli.choices import SuiteChoice

#: Colours (RGB) of the entity points drawn by ``comani render --points``.
POINT_COLOURS = {
    "actor_points": (255, 60, 60),
    "patient_points": (60, 220, 60),
    "target_points": (60, 140, 255),
}


def scenes(
    suite: Annotated[
        SuiteChoice, typer.Option("--suite", "-s", help="Suite to generate states for.")
    ],
    count: Annotated[
        int, typer.Option("--count", "-n", min=1, help="Number of initial states.")
    ] = 50,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the placement sampler.")] = 0,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Write here instead of comani/data/scenes/<suite>.json."),
    ] = None,
    goal_check: Annotated[
        bool,
        typer.Option(
            "--goal-check/--no-goal-check",
            help="Reject states where a task goal already holds (needs comani.checkers).",
        ),
    ] = True,
    check_only: Annotated[
        bool, typer.Option("--check", help="Only re-validate the stored file; write nothing.")
    ] = False,
) -> None:
    """Generate, validate and store a suite's matched initial scenes (state k = same scene for
    every task of the suite)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    from comani.sim import make_env
    from comani.sim.scene_generation import generate_scene_set, validate_scene_set
    from comani.sim.scene_sets import load_scene_set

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
    suite: Annotated[SuiteChoice, typer.Option("--suite", "-s")],
    task: Annotated[
        str, typer.Option("--task", "-t", help="Paper index (Table I), or code:N.")
    ] = "0",
    init: Annotated[int, typer.Option("--init", "-k", min=0, help="Initial state index.")] = 0,
    out: Annotated[Path, typer.Option("--out", "-o", help="PNG file to write.")] = Path(
        "frame.png"
    ),
    size: Annotated[int, typer.Option("--size", help="Image width and height in pixels.")] = 512,
    points: Annotated[
        bool, typer.Option("--points", help="Overlay actor/patient/target points.")
    ] = False,
) -> None:
    """Render the default camera for one task and initial state."""
    import cv2
    import numpy as np

    from comani.sim import make_env
    from comani.tasks import parse_task_ref

    chosen = parse_task_ref(task, suite.value)
    env = make_env(suite.value, image_size=size)
    try:
        env.reset(chosen, init)
        image = env.render(size, size).copy()
        if points:
            keys = frozenset(POINT_COLOURS)
            observed = env.observe(keys)
            camera = env.cameras.camera_model(size, size)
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
