"""``comani evaluate``, ``comani replay``, ``comani bench`` and ``comani serve``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from cli.choices import PERCEPTION_FORMS, SUITE_NAMES
from comani.errors import CoManiError
from comani.policy_registry import POLICIES, parse_policy_args

DEVICE_HELP = ("cpu (default), cuda, cuda:N or auto (CUDA when available) for the policy's "
               "torch model; worker processes may share one GPU. Not part of the run's identity.")


def use_device(device: str | None) -> str | None:
    """Check ``--device`` and hand it to the policy factories in this process and its workers
    (``$COMANI_DEVICE``; a device never changes which episodes a run holds).

    Returns the resolved device when one was chosen, ``None`` when not (the policies' default,
    the CPU): records name a device only when the command chose one, so a CLI run and an API
    run of the same episodes write equal records.
    """
    import os

    from policies.common.runtime import DEVICE_ENV, resolve_device

    resolved = resolve_device(device or "cpu")
    os.environ[DEVICE_ENV] = resolved
    return resolved if device is not None else None


#: Built from the registry, so a newly registered policy is listed without editing this text.
POLICY_HELP = (", ".join(POLICIES) + ", or an import path such as my_pkg.my_module:make_policy")


def evaluate(
    policy: Annotated[str, typer.Option("--policy", "-p", help=POLICY_HELP)],
    suite: Annotated[str, typer.Option("--suite", "-s", help=f"{SUITE_NAMES}.")],
    tasks: Annotated[
        str | None,
        typer.Option(
            "--tasks",
            "-t",
            help="Paper indices (Table I): "
            "'0,2,5-7', 'id', 'ood', or 'code:3' for a code ID. "
            "Default: all.",
        ),
    ] = None,
    trials: Annotated[
        int | None,
        typer.Option(
            "--trials",
            "-n",
            help="Trials per task (trial k "
            "starts from matched initial state k). Default: the "
            "paper's 30 per atomic task, 20 per sequence.",
        ),
    ] = None,
    switch: Annotated[
        str,
        typer.Option(
            "--switch",
            help="Subtask switching: es (environment) or ss (the policy's predicted progress).",
        ),
    ] = "es",
    workers: Annotated[
        int, typer.Option("--workers", "-w", help="Parallel workers (one env each).")
    ] = 1,
    envs_per_worker: Annotated[
        int,
        typer.Option(
            "--envs-per-worker",
            help="Environments each worker steps, asking the policy once per batch "
            "(infer_batch where the policy has it, else infer per env); records are those of "
            "1. For GPU policies. Not part of the run's identity.",
        ),
    ] = 1,
    backend: Annotated[
        str, typer.Option("--backend", help="local (worker processes) or ray.")
    ] = "local",
    ray_address: Annotated[
        str | None,
        typer.Option("--ray-address", help="Ray cluster address (default: start a local Ray)."),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            "-o",
            help="Run directory (default runs/<policy>-<suite>). Rerunning resumes it.",
        ),
    ] = None,
    checkpoint: Annotated[
        str | None, typer.Option("--checkpoint", "-c", help="Policy weights.")
    ] = None,
    variant: Annotated[
        str | None, typer.Option("--variant", help="Policy variant (ablations).")
    ] = None,
    record: Annotated[
        str, typer.Option("--record", help="Replays (.rrd) to keep: none, failures or all.")
    ] = "none",
    seed: Annotated[
        int, typer.Option("--seed", help="Run seed; episode seeds derive from it.")
    ] = 0,
    max_steps: Annotated[
        int | None,
        typer.Option("--max-steps", help="Cap on steps per episode (default: the task's budget)."),
    ] = None,
    image_size: Annotated[
        int, typer.Option("--image-size", help="Camera resolution (pixels).")
    ] = 128,
    policy_arg: Annotated[
        list[str] | None,
        typer.Option(
            "--policy-arg",
            help="Extra KEY=VALUE for the policy factory, e.g. url=ws://gpu-host:8000.",
        ),
    ] = None,
    progress: Annotated[
        bool, typer.Option("--progress/--no-progress", help="Show a progress bar.")
    ] = True,
    device: Annotated[str | None, typer.Option("--device", help=DEVICE_HELP)] = None,
    policy_timeout: Annotated[
        float | None,
        typer.Option(
            "--policy-timeout",
            help="Seconds one policy call (reset or infer) may take; a "
            "longer one ends its episode as an error record, which a rerun plays again.",
        ),
    ] = None,
    allow_leakage: Annotated[
        bool,
        typer.Option(
            "--allow-leakage",
            help="Evaluate OOD tasks the "
            "checkpoint was trained on anyway; records and tables "
            "mark them.",
        ),
    ] = False,
    allow_perception_mismatch: Annotated[
        bool,
        typer.Option(
            "--allow-perception-mismatch",
            help="Evaluate a checkpoint whose training points another perception version "
            "made; its records say so.",
        ),
    ] = False,
    perception: Annotated[
        str | None,
        typer.Option(
            "--perception",
            help=f"Perception setting: {PERCEPTION_FORMS}. Default: the one the checkpoint's "
            "training points were perceived with (oracle when it does not say). Part of the "
            "run's identity.",
        ),
    ] = None,
    isolate: Annotated[
        str,
        typer.Option(
            "--isolate",
            help="Run the policy in a process of its own, out of reach of the simulator, "
            "checkers and records: auto (every policy that is not CoMani's own), yes or no.",
        ),
    ] = "auto",
    env_factory: Annotated[
        str | None,
        typer.Option(
            "--env-factory",
            hidden=True,
            help="module:function building the env (tests, other sims).",
        ),
    ] = None,
    episode_fn: Annotated[
        str | None,
        typer.Option("--episode-fn", hidden=True, help="module:function playing one episode."),
    ] = None,
) -> None:
    """Evaluate a policy on a suite under the paper's protocol; resumable, parallel."""
    from rich.console import Console
    from rich.markup import escape

    resolved_device = use_device(device)

    from cli.progress import evaluate_columns, rich_progress
    from comani.evaluation.request import EvaluationRequest
    from comani.evaluation.runner import evaluate_request
    from comani.progress import NoProgress

    request = EvaluationRequest(
        policy, suite, tasks=tasks, trials=trials, switch=switch, workers=workers,
        backend=backend, ray_address=ray_address, out_dir=out, checkpoint=checkpoint,
        variant=variant, record=record, seed=seed, max_steps=max_steps, image_size=image_size,
        policy_kwargs=parse_policy_args(policy_arg or []), env_factory=env_factory,
        episode_fn=episode_fn, allow_leakage=allow_leakage,
        allow_perception_mismatch=allow_perception_mismatch, device=resolved_device,
        policy_timeout=policy_timeout,
        perception=perception, isolate=isolate, envs_per_worker=envs_per_worker)
    summary = evaluate_request(
        request, progress=rich_progress(evaluate_columns) if progress else NoProgress)
    console = Console()
    rate = "--" if summary.finished == 0 else f"{100 * summary.success_rate:.1f}%"
    console.print(f"[bold]{summary.finished}/{summary.planned}[/] episodes in "
                  f"{escape(str(summary.out_dir))} "
                  f"(ran {summary.ran}, {summary.skipped} already done); SR {rate}")
    if summary.errors:
        errors = ", ".join(f"{kind} x{count}" for kind, count in sorted(summary.errors.items()))
        console.print(f"[yellow]episodes that failed with an error:[/] {errors} (reasons in "
                      "episodes.jsonl, result.error)")
    console.print(f"tables: comani table {escape(str(summary.out_dir))}")
    if summary.under_trained:
        console.print(f"[yellow]under-trained:[/] {escape(summary.under_trained)}; its records "
                      "and tables say so (not a result of the method at its config)")
    if summary.unevaluated:
        kinds = "; ".join(f"{kind} x{count}: {summary.not_evaluated_reasons[kind]}"
                          for kind, count in sorted(summary.not_evaluated.items()))
        console.print(f"[red]{summary.unevaluated} episode(s) could not be evaluated[/] (not "
                      f"counted in SR; rerun the same command to play them): {kinds}",
                      markup=True, highlight=False)
        raise typer.Exit(1)


def replay(
    target: Annotated[
        Path,
        typer.Argument(help="A run directory (from `comani evaluate --record`) or an .rrd file."),
    ],
    episode: Annotated[
        int | None,
        typer.Option(
            "--episode",
            "-e",
            help="Record number K (line K of episodes.jsonl, from 0); omit to list the replays.",
        ),
    ] = None,
    export: Annotated[
        Path | None,
        typer.Option(
            "--export",
            help="Write frames to an .mp4 video "
            "or a .png contact sheet instead of opening the viewer.",
        ),
    ] = None,
    fps: Annotated[
        int, typer.Option("--fps", help="Video frame rate (the control rate is 20 Hz).")
    ] = 20,
    frames: Annotated[int, typer.Option("--frames", help="Frames in a .png contact sheet.")] = 8,
) -> None:
    """Open an episode replay in the rerun viewer, or export its camera frames."""
    from comani.replay import export_frames, open_viewer

    path = target if target.suffix == ".rrd" else _replay_of(target, episode)
    if path is None:
        return
    if export is not None:
        typer.echo(f"wrote {export_frames(path, export, fps=fps, sheet_frames=frames)}")
    else:
        open_viewer(path)
        typer.echo(f"opened {path} in the rerun viewer")


def _replay_of(run_dir: Path, episode: int | None) -> Path | None:
    """The replay file of record ``episode``; without one, print the table of replays."""
    from rich.console import Console
    from rich.table import Table

    from comani.evaluation.records import EPISODES_FILE, read_episodes
    from comani.replay import ReplayError

    records = read_episodes(run_dir / EPISODES_FILE)
    if not records:
        raise ReplayError(f"{run_dir} has no {EPISODES_FILE}; give a run directory or an .rrd")
    with_replay = [k for k, r in enumerate(records) if r.get("replay")]
    if episode is None:
        table = Table(title=f"replays in {run_dir}", title_justify="left")
        for column in ("K", "task", "code", "init", "switch", "success"):
            table.add_column(column, no_wrap=True)
        table.add_column("reason", overflow="fold")
        table.add_column("file", no_wrap=True)
        for k in with_replay:
            r = records[k]
            result = r["result"] or {"error": r.get("error")}  # an error record has no result
            table.add_row(str(k), f"{r['suite']} {r['paper_index']}", f"code:{r['code_id']}",
                          str(r["init_index"]), r["switch"], str(result.get("success")),
                          str(result.get("error") or result.get("reason") or "")[:60],
                          Path(r["replay"]).name)
        Console().print(table if with_replay else
                        "no replays: evaluate with --record failures or --record all")
        return None
    if not 0 <= episode < len(records):
        raise ReplayError(f"--episode {episode} is out of range: {run_dir} has records "
                          f"0-{len(records) - 1}")
    if not records[episode].get("replay"):
        choices = ", ".join(map(str, with_replay[:20])) or "none"
        raise ReplayError(f"episode {episode} has no replay (kept replays: {choices}); "
                          "evaluate with --record all to keep every episode")
    return run_dir / records[episode]["replay"]


def bench(
    suite: Annotated[
        str, typer.Option("--suite", "-s", help="Suite whose scene to measure.")
    ] = "mod",
    policy: Annotated[str, typer.Option("--policy", "-p", help=POLICY_HELP)] = "scripted",
    checkpoint: Annotated[str | None, typer.Option("--checkpoint", "-c")] = None,
    variant: Annotated[str | None, typer.Option("--variant")] = None,
    episodes: Annotated[int, typer.Option("--episodes", help="Episodes to time.")] = 2,
    steps: Annotated[int, typer.Option("--steps", help="env.step calls to time.")] = 200,
    calls: Annotated[int, typer.Option("--calls", help="policy.infer calls to time.")] = 50,
    max_steps: Annotated[
        int | None, typer.Option("--max-steps", help="Cap on steps per episode.")
    ] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Where the JSON goes.")] = Path(
        "benchmarks/results"
    ),
    fake: Annotated[
        bool,
        typer.Option(
            "--fake",
            help="Time the pipeline on the fake env (no "
            "MuJoCo): a smoke test of the benchmark itself.",
        ),
    ] = False,
    graphpoint_sizes: Annotated[
        str | None,
        typer.Option(
            "--graphpoint-sizes",
            help="Instead: GraphPoint's latency per 10-action chunk at "
            "these config sizes (e.g. small,paper; untrained weights, no simulator), against the "
            "20 Hz / 7.8 Hz targets (benchmarks/bench_policy.py).",
        ),
    ] = None,
    encoder_precision: Annotated[
        str,
        typer.Option(
            "--encoder-precision",
            help="With --graphpoint-sizes: float32 and/or "
            "bfloat16 (comma-separated) for GraphPoint's encoder.",
        ),
    ] = "float32",
    threads: Annotated[
        int | None,
        typer.Option(
            "--threads",
            help="With --graphpoint-sizes: torch threads (default: the inference default, 1).",
        ),
    ] = None,
    freeze: Annotated[
        str,
        typer.Option(
            "--freeze",
            help="With --graphpoint-sizes: yes (default: "
            "TorchScript-frozen encoder and flow) and/or no (eager).",
        ),
    ] = "yes",
    train_steps: Annotated[
        int,
        typer.Option(
            "--train-steps",
            min=0,
            help="With --graphpoint-sizes: also time this many training steps per size.",
        ),
    ] = 0,
    train_precision: Annotated[
        str,
        typer.Option(
            "--train-precision",
            help="With --train-steps: float32 and/or bfloat16 "
            "(autocast), comma-separated, timed side by side.",
        ),
    ] = "float32",
    batch_size: Annotated[
        int | None,
        typer.Option(
            "--batch-size", min=1, help="With --train-steps: batch size (default: each config's)."
        ),
    ] = None,
    envs_per_worker: Annotated[
        str | None,
        typer.Option(
            "--envs-per-worker",
            help="Also episodes/min of one worker stepping N environments with one policy "
            "call per batch, at each N given (e.g. 1,4,8), side by side.",
        ),
    ] = None,
    device: Annotated[str | None, typer.Option("--device", help=DEVICE_HELP)] = None,
    perception: Annotated[
        str,
        typer.Option("--perception", help=f"Perceive as in evaluation: {PERCEPTION_FORMS}."),
    ] = "oracle",
) -> None:
    """Episodes/min, env steps/s versus raw MuJoCo (no rendering), policy latency per call and
    what its observation costs (rendering and perception apart)."""
    resolved = use_device(device)
    if graphpoint_sizes:
        _load_benchmark("bench_policy").main(
            ["--configs", graphpoint_sizes, "--calls", str(calls), "--out", str(out),
             "--encoder-precision", encoder_precision, "--freeze", freeze,
             "--device", resolved or "cpu", "--train-steps", str(train_steps),
             "--train-precision", train_precision,
             *(["--batch-size", str(batch_size)] if batch_size else []),
             *(["--threads", str(threads)] if threads else [])])
        return
    bench_eval = _load_benchmark("bench_eval")
    envs = bench_eval.parse_envs(envs_per_worker)
    result = bench_eval.run_bench(suite=suite, policy=policy, checkpoint=checkpoint,
                                  variant=variant, episodes=episodes, steps=steps, calls=calls,
                                  max_steps=max_steps, fake=fake, envs_per_worker=envs,
                                  perception=perception)
    bench_eval.print_table(result)
    typer.echo(f"wrote {bench_eval.write_result(result, out)}")


def _load_benchmark(name: str) -> Any:
    """benchmarks/ is no package (it is not installed); load ``name``.py from the checkout."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    if not path.exists():
        raise CoManiError(f"{path} is missing: `comani bench` runs from a source checkout")
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(module)
    return module


def serve(
    policy: Annotated[str, typer.Option("--policy", "-p", help=POLICY_HELP)],
    checkpoint: Annotated[str | None, typer.Option("--checkpoint", "-c")] = None,
    variant: Annotated[str | None, typer.Option("--variant")] = None,
    host: Annotated[
        str,
        typer.Option("--host", help="Interface to listen on (0.0.0.0 to accept other machines)."),
    ] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port")] = 8000,
    policy_arg: Annotated[
        list[str] | None,
        typer.Option("--policy-arg", help="Extra KEY=VALUE for the policy factory."),
    ] = None,
    device: Annotated[str | None, typer.Option("--device", help=DEVICE_HELP)] = None,
) -> None:
    """Serve a CoMani policy over a websocket, for `comani evaluate --policy remote`.

    Each connection (each evaluation worker) gets its own policy instance, built on connect.
    """
    from functools import partial

    use_device(device)

    from comani.policy_registry import POLICIES, make_policy, resolve
    from policies.remote import PolicyServer, ServeError

    resolve(policy, POLICIES, "policy")  # an unknown name is one line listing the valid ones
    factory = partial(make_policy, policy, checkpoint=checkpoint, variant=variant,
                      **parse_policy_args(policy_arg or []))
    try:  # fail now, not on the first connection, if the policy cannot be built
        probe = factory()
    except Exception as exc:
        raise ServeError(f"could not build policy {policy!r}: {type(exc).__name__}: {exc}"
                         ) from None
    if callable(getattr(probe, "close", None)):
        probe.close()
    server = PolicyServer(factory, host=host, port=port, name=policy)
    typer.echo(f"serving {policy} on ws://{host}:{server.port}, one policy per connection "
               "(Ctrl-C to stop)")
    server.serve_forever()


def register(app: typer.Typer) -> None:
    app.command("evaluate")(evaluate)
    app.command("replay")(replay)
    app.command("bench")(bench)
    app.command("serve")(serve)
