"""``comani perception`` (what the cameras let the policy see) and ``comani sweep`` (one policy
over a list of ``--perception`` settings, plotted against the corruption level)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from cli.choices import CAMERA_NAMES, SUITE_NAMES
from comani.errors import CoManiValueError


def perception(
    suite: Annotated[
        str,
        typer.Option(
            "--suite",
            "-s",
            help=f"{SUITE_NAMES} (seq: its Mod subtasks are what the experts run).",
        ),
    ] = "mod",
    tasks: Annotated[
        str | None,
        typer.Option("--tasks", "-t", help="Paper indices, e.g. '0,4,8' (default: all)."),
    ] = None,
    scenes: Annotated[
        int,
        typer.Option("--scenes", "-n", help="Expert episodes per task (initial states 0..n-1)."),
    ] = 3,
    reset_scenes: Annotated[
        int | None,
        typer.Option("--reset-scenes", help="Initial states measured at reset (default: all)."),
    ] = None,
    cameras: Annotated[
        str | None,
        typer.Option(
            "--cameras",
            help="Camera settings, comma-separated; '+' fuses views (front+wrist). Default: "
            f"{CAMERA_NAMES} and their fusions.",
        ),
    ] = None,
    image_size: Annotated[
        int, typer.Option("--image-size", help="Camera resolution (pixels).")
    ] = 128,
    sampling: Annotated[
        str,
        typer.Option(
            "--sampling",
            help="How the 32 points are drawn from "
            "the visible pixels: area (default), uniform or spread.",
        ),
    ] = "area",
    point_mode: Annotated[
        str,
        typer.Option(
            "--point-mode",
            help="sample (fresh visible points each call, GraphPoint's) or track (the same "
            "surface points all episode, point-tracking policies').",
        ),
    ] = "sample",
    refresh_share: Annotated[
        float,
        typer.Option(
            "--refresh-share",
            help="Redraw an entity's points only when it shows this share of its best view so "
            "far; otherwise its last fuller set moves with it (0: any 16+ pixels redraw).",
        ),
    ] = 0.0,
    mesh_tolerance: Annotated[
        float,
        typer.Option(
            "--mesh-tolerance",
            help="Millimetres: draw depth and masks from meshes decimated within this "
            "(--perception decimate:mm=X; 0: the full meshes).",
        ),
    ] = 0.0,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Also write the report as JSON.")
    ] = None,
) -> None:
    """Per entity, camera and phase: visible share, pixels, distinct points, centroid and
    extent error; at the close, how precisely the patient's points locate the grasp."""
    from rich.console import Console

    from comani.sim.env import make_env
    from comani.sim.perception import POINT_MODES, SAMPLINGS
    from comani.sim.perception_report import DEFAULT_SETTINGS, build_report
    from comani.sim.perception_spec import KNOWN_VIEWS
    from comani.tasks import Suite, parse_task_list

    if scenes < 1:
        raise CoManiValueError(f"--scenes must be at least 1, got {scenes}")
    settings = (tuple(s.strip() for s in cameras.split(",") if s.strip()) if cameras is not None
                else DEFAULT_SETTINGS)
    if not settings:
        raise CoManiValueError("--cameras names no setting; e.g. --cameras front,shoulder+front")
    for setting in settings:
        unknown = [v for v in setting.split("+") if v not in KNOWN_VIEWS]
        if unknown:
            raise CoManiValueError(
                f"--cameras: unknown camera {unknown[0]!r} in {setting!r}; "
                f"choose from {', '.join(sorted(KNOWN_VIEWS))} ('+' fuses views)")
    if sampling not in SAMPLINGS:
        raise CoManiValueError(f"--sampling {sampling!r}: choose one of {', '.join(SAMPLINGS)}")
    if not 0.0 <= refresh_share <= 1.0:
        raise CoManiValueError(f"--refresh-share {refresh_share}: give a share in [0, 1]")
    if not 0.0 <= mesh_tolerance <= 10.0:
        raise CoManiValueError(f"--mesh-tolerance {mesh_tolerance}: give millimetres in [0, 10]")
    if point_mode not in POINT_MODES:
        raise CoManiValueError(
            f"--point-mode {point_mode!r}: choose one of {', '.join(POINT_MODES)}")
    suite_value = Suite.parse(suite)
    env_suite = Suite.MOD if suite_value is Suite.SEQ else suite_value
    chosen = parse_task_list(tasks, env_suite)
    if not chosen:
        raise CoManiValueError(f"--tasks {tasks!r} selects no {env_suite.title} task")
    console = Console(width=150) if not Console().is_terminal else Console()
    with make_env(env_suite, image_size=image_size) as env:
        report = build_report(env, chosen, scenes, settings, reset_scenes=reset_scenes,
                              on_episode=lambda line: console.print(f"[dim]{line}[/]"),
                              sampling=sampling, point_mode=point_mode,
                              refresh_share=refresh_share,
                              mesh_tolerance=mesh_tolerance / 1000)
    _print_report(console, report)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report.to_dict(), indent=1) + "\n")
        console.print(f"wrote {out}")


def _print_report(console, report) -> None:
    from rich.table import Table

    from comani.sim.perception_report import DISTINCT_TARGET, GRASP_STD_TARGET

    cases = ("seen", "tracked", "box") + (("track",) if report.point_mode == "track" else ())
    share = f", refresh share {report.refresh_share:g}" if report.refresh_share else ""
    if report.mesh_tolerance:
        share += f", meshes decimated within {1000 * report.mesh_tolerance:g} mm"
    table = Table(title=f"perception, {report.suite}: {report.episodes} expert episodes, "
                  f"{report.point_mode} points{share}", title_justify="left")
    for column in ("camera", "role", "phase", "frames", "visible", "px (median)", "0 px",
                   "/".join(cases), "distinct min/med", "centroid mm", "extent mm"):
        table.add_column(column, no_wrap=True)
    for row in report.rows():
        table.add_row(row["setting"], row["role"], row["phase"], str(row["frames"]),
                      f"{100 * row['visible']:.0f}%", f"{row['pixels']:.0f}",
                      f"{100 * row['zero_px']:.0f}%",
                      "/".join(f"{100 * row[case]:.0f}" for case in cases) + "%",
                      f"{row['distinct_min']}/{row['distinct_median']:.0f}",
                      f"{row['centroid_mm']:.1f}", f"{row['extent_mm']:.1f}")
    console.print(table)
    summary = Table(title=f"targets: grasp std <= {1000 * GRASP_STD_TARGET:.0f} mm, "
                    f">= {DISTINCT_TARGET} distinct points; per patient: perceived (the "
                    "object's true position)", title_justify="left")
    rows = report.summary()
    patients = sorted(rows[0]["by_patient_mm"]) if rows else []
    for column in ("camera", "grasp std mm", *patients, "truth std mm", "min distinct",
                   "meets"):
        summary.add_column(column, no_wrap=True)
    for row in rows:
        summary.add_row(row["setting"], _mm(row["grasp_std_mm"]),
                        *(f"{_mm(row['by_patient_mm'][p])} "
                          f"({_mm(row['truth_by_patient_mm'][p])})" for p in patients),
                        _mm(row["truth_std_mm"]), str(row["min_distinct"]),
                        "yes" if row["meets_targets"] else "no")
    console.print(summary)


def _mm(value: float | None) -> str:
    return "--" if value is None else f"{value:.1f}"


def sweep(
    *,
    policy: Annotated[str, typer.Option("--policy", "-p", help="As for `comani evaluate`.")],
    suite: Annotated[str, typer.Option("--suite", "-s", help=f"{SUITE_NAMES}.")],
    settings: Annotated[
        str | None,
        typer.Option(
            "--settings",
            help="';'-separated --perception "
            "settings (default: oracle; noisy:erode=1; "
            "noisy:erode=2; noisy:erode=1,dropout=0.2,"
            "jitter=0.005; delay:steps=5). oracle is added first "
            "when missing: it is the paired reference.",
        ),
    ] = None,
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            "-o",
            help="Sweep directory: one run per setting, "
            "sweep.json and sweep.png. Rerunning resumes it.",
        ),
    ],
    tasks: Annotated[
        str | None, typer.Option("--tasks", "-t", help="As for `comani evaluate`.")
    ] = None,
    trials: Annotated[int | None, typer.Option("--trials", "-n", help="Trials per task.")] = None,
    checkpoint: Annotated[str | None, typer.Option("--checkpoint", "-c")] = None,
    variant: Annotated[str | None, typer.Option("--variant")] = None,
    switch: Annotated[str, typer.Option("--switch")] = "es",
    workers: Annotated[int, typer.Option("--workers", "-w")] = 1,
    seed: Annotated[
        int,
        typer.Option(
            "--seed", help="The same for every setting: same initial states, same episode seeds."
        ),
    ] = 0,
    max_steps: Annotated[int | None, typer.Option("--max-steps")] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress")] = True,
    env_factory: Annotated[str | None, typer.Option("--env-factory", hidden=True)] = None,
    episode_fn: Annotated[str | None, typer.Option("--episode-fn", hidden=True)] = None,
) -> None:
    """Evaluate one policy under several --perception settings and plot SR/ACSR against the
    corruption level, with Wilson intervals and paired tests against the clean run."""
    from rich.console import Console
    from rich.table import Table

    from cli.progress import evaluate_columns, rich_progress
    from comani.evaluation.sweep import DEFAULT_SWEEP
    from comani.evaluation.sweep import sweep as run_sweep

    chosen = [s.strip() for s in settings.split(";")] if settings else list(DEFAULT_SWEEP)
    rows = run_sweep(policy, suite, [s for s in chosen if s], out, tasks=tasks, trials=trials,
                     checkpoint=checkpoint, variant=variant, switch=switch, workers=workers,
                     seed=seed, max_steps=max_steps,
                     progress=rich_progress(evaluate_columns) if progress else False,
                     env_factory=env_factory, episode_fn=episode_fn)
    table = Table(title=f"sweep of {policy} on {suite} ({out})", title_justify="left")
    for column in ("setting", "metric", "rate", "95% CI", "n", "only clean / only this", "p"):
        table.add_column(column, no_wrap=True)
    for r in rows:
        table.add_row(r.setting, r.metric.upper(), f"{100 * r.rate:.1f}%",
                      f"{100 * r.low:.1f}-{100 * r.high:.1f}", str(r.episodes),
                      "--" if r.p_value is None else f"{r.only_clean} / {r.only_this}",
                      "--" if r.p_value is None else f"{r.p_value:.3g}")
    Console().print(table)
    typer.echo(f"wrote {out / 'sweep.json'} and {out / 'sweep.png'}")


def register(app: typer.Typer) -> None:
    app.command("perception")(perception)
    app.command("sweep")(sweep)
