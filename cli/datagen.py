"""``comani generate`` (MimicGen demonstrations) and ``comani dataset info|verify``."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from cli.choices import PERCEPTION_FORMS, SuiteChoice
from comani.errors import CoManiValueError


class SelectionChoice(str, Enum):
    nearest = "nearest"
    random = "random"


def _fail(message: str) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=2)


#: Below this much free space a failed generation is reported as a full disk.
DISK_FULL_BYTES = 1 << 20


def generation_failure(out: Path, exc: BaseException) -> str:
    """The line to print for a generation that stopped: a full disk is named as such (its
    workers die on a write, which looks like an early exit), and the temporary files it left
    are removed; finished parts are kept for the rerun."""
    import errno
    import shutil

    from comani.datagen.generate import demos_dir

    folder = out.parent if str(out.parent) else Path(".")
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        free = DISK_FULL_BYTES
    full = (getattr(exc, "errno", None) in (errno.ENOSPC, errno.EDQUOT)
            or "No space left" in str(exc) or free < DISK_FULL_BYTES)
    if not full:
        return str(exc)
    parts = demos_dir(out)
    temporaries = [*parts.glob("*.tmp"), *parts.glob(".*.tmp"), *folder.glob(f".{out.name}.*.tmp")]
    for path in temporaries:
        path.unlink(missing_ok=True)
    kept = len(list(parts.glob("*.hdf5"))) if parts.exists() else 0
    return (f"no space left on {folder} ({free // 1024} KiB free): {kept} finished demo part(s) "
            f"kept in {parts}, {len(temporaries)} temporary file(s) removed; free some space and "
            "rerun the same command to resume")


def _tasks_for(suite_name: str, tasks: str | None, include_ood: bool):
    """Paper indices -> tasks; for Seq, sequence indices -> their atomic Mod subtasks."""
    from comani.datagen.generate import default_tasks
    from comani.tasks import PaperIndex, Split, Suite, get_task, parse_task_list

    suite = Suite.parse(suite_name)
    if tasks is None:
        return suite, default_tasks(suite, include_ood)
    chosen = parse_task_list(tasks, suite)
    if suite is Suite.SEQ:
        atomic = dict.fromkeys(s.atomic for seq in chosen for s in seq.subtasks if s.atomic)
        mod = [get_task(Suite.MOD, PaperIndex(Suite.MOD, i.value)) for i in atomic]
        return suite, tuple(t for t in mod if include_ood or t.split is Split.ID)
    ood = [t.label for t in chosen if t.split is Split.OOD]
    if ood and not include_ood:
        raise CoManiValueError(f"{', '.join(ood)} are OOD tasks (held out from training); "
                               "pass --include-ood to generate them anyway")
    return suite, chosen


def generate(
    suite: Annotated[SuiteChoice, typer.Option("--suite", "-s", help="Suite to generate for.")],
    tasks: Annotated[
        str | None,
        typer.Option(
            "--tasks",
            "-t",
            help="Paper indices (Table I), e.g. '0,2,5-7' or 'code:3'; default: every ID task. "
            "For seq: sequence indices, generating their atomic Mod subtasks.",
        ),
    ] = None,
    demos: Annotated[
        int, typer.Option("--demos", "-n", min=1, help="Successful demos per task.")
    ] = 50,
    workers: Annotated[
        int, typer.Option("--workers", "-w", min=0, help="Worker processes (0: in this process).")
    ] = 2,
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="Output HDF5 (default datasets/<suite>.hdf5)."),
    ] = None,
    include_ood: Annotated[
        bool,
        typer.Option(
            "--include-ood", help="Also generate OOD tasks (never trained on in the paper)."
        ),
    ] = False,
    obs: Annotated[
        str, typer.Option("--obs", help="Extra observations: rgb (the reference camera), "
                          "front_rgb, wrist_rgb, depth, scene_points.")
    ] = "",
    source: Annotated[
        Path | None,
        typer.Option(
            "--source",
            help="Source demos (robomimic-layout HDF5, e.g. teleoperation) "
            "instead of recording the scripted experts.",
        ),
    ] = None,
    num_sources: Annotated[
        int, typer.Option("--num-sources", min=1, help="Expert source demos recorded per task.")
    ] = 10,
    selection: Annotated[
        SelectionChoice, typer.Option("--selection", help="Source selection per segment.")
    ] = SelectionChoice.nearest,
    seed: Annotated[int, typer.Option("--seed", help="Base seed of the generation scenes.")] = 0,
    max_attempts: Annotated[
        int, typer.Option("--max-attempts", min=1, help="Attempts per demo before giving up on it.")
    ] = 30,
    valid_fraction: Annotated[
        float,
        typer.Option(
            "--valid-fraction", min=0.0, max=0.5, help="Share of each task's demos in mask/valid."
        ),
    ] = 0.0,
    image_size: Annotated[int, typer.Option("--image-size", min=16)] = 128,
    points_every: Annotated[
        int,
        typer.Option(
            "--points-every",
            min=1,
            help="Perceive entity points every K steps (default 1, as in evaluation); in between "
            "they move rigidly with their object. 5 is ~1.7x faster overall.",
        ),
    ] = 1,
    perception: Annotated[
        str | None,
        typer.Option(
            "--perception",
            help=f"Perceive the entity points with this setting: {PERCEPTION_FORMS}. The "
            "dataset records it; models trained on it are evaluated with it by default.",
        ),
    ] = None,
    fresh: Annotated[
        bool, typer.Option("--fresh", help="Discard unfinished parts of --out.")
    ] = False,
) -> None:
    """Generate demonstrations with MimicGen (resumable: rerun the same command after a crash)."""
    from rich.console import Console

    from comani.datagen.generate import FactorySpec, GenerationError, RunSettings, parts_dir
    from comani.datagen.hdf5 import OPTIONAL_OBS
    from comani.datagen.simgen import config_from_dict
    from comani.sim.perception_spec import PerceptionSpecError, parse_perception

    console = Console()
    try:
        spec = parse_perception(perception)
    except PerceptionSpecError as exc:
        _fail(str(exc))
    if spec.delay_steps:
        _fail(f"--perception {spec.name!r}: delay is the latency of the evaluator's policy "
              "calls, which generation does not make; drop the delay clause")
    extra_obs = [k.strip() for k in obs.split(",") if k.strip()]
    unknown = sorted(set(extra_obs) - set(OPTIONAL_OBS))
    if unknown:
        _fail(f"unknown --obs {unknown}; choose from {', '.join(OPTIONAL_OBS)}")
    if source is not None and not source.exists():
        _fail(f"--source {source} does not exist")
    try:
        suite_enum, task_list = _tasks_for(suite.value, tasks, include_ood)
    except (ValueError, KeyError) as exc:
        _fail(str(exc))
    if not task_list:
        _fail("no tasks selected (OOD tasks need --include-ood)")
    out = out or Path("datasets") / f"{suite.value}.hdf5"
    config = config_from_dict({"selection": selection.value}).to_dict()
    kwargs = {"suite": suite.value, "parts": str(parts_dir(out)), "obs_keys": extra_obs,
              "source_path": str(source) if source else None, "num_sources": num_sources,
              "config": config, "image_size": image_size, "points_every": points_every,
              "perception": spec.name}
    identity = {"obs": sorted(extra_obs), "source": str(source) if source else "experts",
                "num_sources": num_sources, "config": config, "image_size": image_size,
                "points_every": points_every}
    if not spec.is_default:  # absent when default, so parts written before the option resume
        identity["perception"] = spec.name
    settings = RunSettings(suite=suite_enum, tasks=task_list, demos=demos, out=out,
                           factory=FactorySpec("comani.datagen.simgen:MimicGenFactory", kwargs),
                           workers=workers, seed=seed, max_attempts=max_attempts,
                           valid_fraction=valid_fraction, identity=identity, fresh=fresh)
    labels = ", ".join(f"{t.label} (code:{t.code_id.value})" for t in task_list)
    perceived = "" if spec.is_default else f", perception {spec.name!r}"
    console.print(f"generating {demos} demos x {len(task_list)} tasks -> {out}{perceived}\n"
                  f"  {labels}")
    try:
        from cli.progress import generate_columns, rich_progress
        from comani.datagen.generate import run_generation

        report = run_generation(settings, console, rich_progress(generate_columns, console))
    except (GenerationError, OSError) as exc:
        _fail(generation_failure(out, exc))
    console.print(f"[green]{report.demos} demos in {report.out}[/] ({report.new_demos} new, "
                  f"{report.wall_seconds:.0f} s); stats: {report.stats_path}")
    if report.failed_slots:
        _fail(f"some demos could not be generated within --max-attempts {max_attempts}: "
              f"{report.failed_slots}; rerun to retry them, or raise --max-attempts")


dataset_app = typer.Typer(help="Inspect and check generated datasets.", no_args_is_help=True)


def perception_line(perception: dict) -> str:
    """How a dataset's entity points were perceived, as ``comani dataset info`` says it."""
    if not perception:
        return "perception: not recorded (perception v1 or synthetic data)"
    views = "+".join(perception.get("views") or ())
    mode = perception.get("point_mode")
    return (f"perception: v{perception.get('version')} {perception.get('spec', 'oracle')!r}"
            f" (views {views}{f', points as {mode}' if mode else ''})")


@dataset_app.command("info")
def info(
    path: Annotated[Path, typer.Argument(help="Dataset HDF5 file.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of tables.")] = False,
) -> None:
    """Summarise a dataset: demos and lengths per task, observation keys, generation stats."""
    from rich.console import Console
    from rich.table import Table

    from comani.datagen.hdf5 import DatasetError, open_dataset, summarize
    from comani.datagen.stats import stats_path

    try:
        with open_dataset(path) as ds:
            rows = summarize(ds)
            obs_shapes = {}
            if ds.names:
                first = ds.demo(ds.names[0])
                obs_shapes = {k: list(v.shape[1:]) for k, v in first.obs.items()}
            meta, total, names = ds.meta, ds.total, len(ds.names)
            perception = dict(ds.env_args.get("perception") or {})
            # a demo deleted from the file (h5py `del`) is still named by the masks
            missing = sorted((set(ds.mask("train")) | set(ds.mask("valid"))) - set(ds.names))
    except DatasetError as exc:
        _fail(str(exc))
    stats_file = stats_path(path)
    stats = json.loads(stats_file.read_text()) if stats_file.exists() else {}
    rates = {(r["suite"], r["paper_index"]): r for r in stats.get("tasks", [])}
    if as_json:
        typer.echo(json.dumps({"path": str(path), "meta": meta, "demos": names, "total": total,
                               "missing_demos": missing, "obs": obs_shapes,
                               "perception": perception, "tasks": [
                                   {"suite": r.suite, "paper_index": r.paper_index,
                                    "code_id": r.code_id, "instruction": r.instruction,
                                    "demos": r.demos, "valid": r.valid,
                                    "mean_length": r.mean_length} for r in rows]}, indent=2))
        return
    console = Console()
    console.print(f"[bold]{path}[/]: {names} demos, {total} samples, suite "
                  f"{meta.get('suite')}, format {meta.get('version')}, scenes "
                  f"{meta.get('scene_set_version')}")
    table = Table(title="per task (task = paper index; code ID labelled)", title_justify="left")
    for column in ("task", "code", "instruction", "demos", "valid", "length mean [min-max]",
                   "gen. success"):
        table.add_column(column)
    for r in rows:
        rate = rates.get((r.suite, r.paper_index), {}).get("generation_success_rate")
        table.add_row(f"{r.suite}:{r.paper_index}", f"code:{r.code_id}", r.instruction,
                      str(r.demos), str(r.valid),
                      f"{r.mean_length:.0f} [{min(r.lengths)}-{max(r.lengths)}]",
                      f"{rate:.0%}" if rate is not None else "-")
    console.print(table)
    console.print("obs: " + ", ".join(f"{k}{tuple(v)}" for k, v in obs_shapes.items()))
    console.print(perception_line(perception), highlight=False)
    if missing:
        console.print(f"[yellow]warning: the train/valid masks name {len(missing)} demo(s) the "
                      f"file lacks ({', '.join(missing[:10])}); `comani dataset verify {path}` "
                      "checks every demo", highlight=False)
    if stats:
        run = stats.get("last_run", {})
        console.print(f"generation: {stats.get('successes')} / {stats.get('attempts')} attempts "
                      f"kept; last run {run.get('new_demos')} demos in "
                      f"{run.get('wall_seconds')} s on {run.get('workers')} workers "
                      f"({run.get('demos_per_minute')} demos/min)")


@dataset_app.command("verify")
def verify(
    path: Annotated[Path, typer.Argument(help="Dataset HDF5 file.")],
    limit: Annotated[
        int | None, typer.Option("--limit", min=1, help="Replay only the first N.")
    ] = None,
) -> None:
    """Replay every demo from its stored initial state and check it with the ACSR checker."""
    from rich.console import Console
    from rich.progress import track

    from comani.datagen.hdf5 import DatasetError, open_dataset
    from comani.datagen.verify import ReplayChecker

    console = Console()
    try:
        with open_dataset(path) as ds:
            problems = ds.check()
            for problem in problems:
                console.print(f"[red]layout: {problem}")
            checker = ReplayChecker.for_dataset(ds)
            names = ds.names[:limit] if limit else ds.names
            failures, drifts = [], []
            for name in track(names, description="replaying", console=console):
                try:  # a demo that cannot be read is named, and the others still checked
                    result = checker.replay(ds.demo(name, ["object_poses"]))
                except (DatasetError, KeyError, OSError, ValueError) as exc:
                    failures.append((name, f"cannot be replayed: {type(exc).__name__}: {exc}"))
                    continue
                drifts.append(result.drift)
                if not result.success:
                    failures.append((name, result.reason))
            checker.close()
    except DatasetError as exc:
        _fail(str(exc))
    for name, reason in failures:
        console.print(f"[red]{name}: {reason}")
    drift = max((d for d in drifts if d == d), default=float("nan"))  # ignore NaN
    console.print(f"{len(names) - len(failures)}/{len(names)} demos replay to ACSR success; "
                  f"largest object drift from the stored poses {1000 * drift:.2f} mm"
                  + (f"; {len(problems)} layout problems" if problems else ""))
    if failures or problems:
        raise typer.Exit(code=1)


@dataset_app.command("add-obs")
def add_obs(
    path: Annotated[Path, typer.Argument(help="Dataset HDF5 file (left unchanged).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Where to write the copy.")],
    obs: Annotated[str, typer.Option("--obs", help="Keys to render: rgb (the reference camera), "
                                     "front_rgb, wrist_rgb (ACT's and DP's cameras), depth, "
                                     "scene_points.")] = "",
    point_mode: Annotated[
        str | None,
        typer.Option("--point-mode", help="Re-perceive patient/target points: sample, or track "
                     "(the same surface points all episode; Point Policy trains on these)."),
    ] = None,
    per_task: Annotated[
        int | None,
        typer.Option("--per-task", min=1, help="Keep only the first N demos of each task."),
    ] = None,
    image_size: Annotated[
        int | None,
        typer.Option("--image-size", min=16, help="Image side (default: the dataset's)."),
    ] = None,
    workers: Annotated[
        int,
        typer.Option("--workers", "-w", min=1, help="Render demos in this many processes "
                     "(one per core; the copy is the same)."),
    ] = 1,
    every: Annotated[
        int,
        typer.Option("--every", min=1, help="Render --obs at steps 0, N, 2N, ... only (N times "
                     "faster; trainers cut windows there, so N must divide their obs_stride, "
                     "10: use 2 or 5)."),
    ] = 1,
) -> None:
    """Render extra observations (images, scene points) from the stored states into a copy;
    ``--point-mode track`` re-perceives the entity points as tracks."""
    from rich.console import Console
    from rich.progress import Progress

    from comani.datagen.hdf5 import DatasetError, open_dataset
    from comani.datagen.observations import add_observations, select_demos

    console = Console()
    keys = [k.strip() for k in obs.split(",") if k.strip()]
    try:
        with open_dataset(path) as ds:
            total = len(select_demos(ds, per_task))
        with Progress(*Progress.get_default_columns(), console=console) as progress:
            bar = progress.add_task("rendering", total=total)
            report = add_observations(path, out, keys, per_task=per_task, image_size=image_size,
                                      on_demo=lambda _: progress.advance(bar),
                                      point_mode=point_mode, workers=workers, every=every)
    except (DatasetError, ValueError) as exc:
        _fail(str(exc))
    console.print(f"[green]{report.demos} demos ({report.steps} steps) with "
                  f"{', '.join(report.keys)} -> {report.out}")


@dataset_app.command("export-lerobot")
def export_lerobot_cmd(
    path: Annotated[Path, typer.Argument(help="Dataset HDF5 file.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="New folder for the LeRobot dataset.")],
) -> None:
    """Write the dataset in the LeRobot v3.0 layout (LeRobotDataset reads it; no images)."""
    from rich.console import Console
    from rich.progress import Progress

    from comani.datagen.hdf5 import DatasetError, open_dataset
    from comani.datagen.lerobot import export_lerobot

    console = Console()
    try:
        with open_dataset(path) as ds:
            total = len(ds.names)
        with Progress(*Progress.get_default_columns(), console=console) as progress:
            bar = progress.add_task("exporting", total=total)
            info = export_lerobot(path, out, on_episode=lambda _: progress.advance(bar))
    except (DatasetError, FileExistsError) as exc:
        _fail(str(exc))
    console.print(f"[green]{info['total_episodes']} episodes, {info['total_frames']} frames, "
                  f"{info['total_tasks']} tasks -> {out}")


@dataset_app.command("pack")
def pack_cmd(
    paths: Annotated[list[Path], typer.Argument(help="Dataset HDF5 file(s).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The pack file to write.")],
    split: Annotated[
        str, typer.Option("--split", help="Mask to pack (train, valid) or 'all'.")
    ] = "train",
    include_ood: Annotated[
        bool, typer.Option("--include-ood", help="Also pack OOD-task demos.")
    ] = False,
    exclude_ood_anywhere: Annotated[
        bool,
        typer.Option("--exclude-ood-anywhere",
                     help="Leave out ID demos whose composition is OOD in another suite "
                          "(Mod ID 7 = Act OOD 7, Act ID 1 = Mod OOD 13)."),
    ] = False,
    precision: Annotated[
        str,
        typer.Option(
            "--precision", help="float16 (points, TCP pose, progress; the actor keypoints "
            "rebuilt from the pose) or float32 (exact)."
        ),
    ] = "float16",
    text_encoder: Annotated[
        str,
        typer.Option(
            "--text-encoder",
            help="Encoder whose embeddings the pack carries (minilm; fake for tests).",
        ),
    ] = "minilm",
) -> None:
    """Write a compact GraphPoint training pack: no simulator or text encoder needed to train."""
    from policies.common.dataset import DatasetFormatError
    from policies.common.pack import describe, write_pack

    try:
        report = write_pack(paths, out, split=None if split == "all" else split,
                            include_ood=include_ood,
                            exclude_ood_anywhere=exclude_ood_anywhere, precision=precision,
                            text_encoder=text_encoder)
    except DatasetFormatError as exc:
        _fail(str(exc))
    typer.echo(describe(report))


def register(app: typer.Typer) -> None:
    app.command("generate")(generate)
    app.add_typer(dataset_app, name="dataset")
