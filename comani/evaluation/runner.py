"""``comani evaluate``: plan a suite's episodes, play the missing ones, append their records.

The paper's protocol is the default: 30 trials per atomic task, 20 per sequence, trial ``k``
starts from the suite's matched initial state ``k`` (the same scene for every method) with a seed
fixed by ``(seed, suite, task code ID, trial)``. A rerun of the same command skips every episode
already in ``episodes.jsonl`` (keyed by suite, code ID, initial state and switching mode), so an
interrupted run resumes where it stopped; the set of episodes and every deterministic record are
the same whatever the backend or worker count.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from comani import __version__
from comani.evaluation.backends import check_backend_options, make_backend
from comani.evaluation.records import (
    EPISODES_FILE,
    RECORD_SCHEMA,
    EpisodeKey,
    EpisodeWriter,
    RunConfig,
    done_keys,
    prepare_run_dir,
    read_episodes,
    sha256_of,
)
from comani.evaluation.rollout import Switch
from comani.evaluation.worker import (
    DEFAULT_ENV_FACTORY,
    DEFAULT_EPISODE_FN,
    EpisodeSpec,
    EvaluationError,
    WorkerConfig,
)
from comani.tasks import Suite, Task, parse_task_list

#: Trials per task in the paper (Sec. V): 30 per atomic task, 20 per sequence.
DEFAULT_TRIALS = {Suite.MOD: 30, Suite.ACT: 30, Suite.SEQ: 20}
SWITCHES = tuple(mode.value for mode in Switch)
RECORD_MODES = ("none", "failures", "all")


def default_trials(suite: Suite | str) -> int:
    return DEFAULT_TRIALS[Suite.parse(suite)]


def episode_seed(seed: int, suite: Suite | str, code_id: int, trial: int) -> int:
    """A fixed 31-bit seed per (run seed, suite, task code ID, trial).

    Derived with NumPy's SeedSequence rather than Python's ``hash`` (randomised per process), so
    every method, worker and machine draws the same seed for the same trial.
    """
    suite_number = list(Suite).index(Suite.parse(suite))
    entropy = [int(seed), suite_number, int(code_id), int(trial)]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0] >> 1)


def plan_episodes(tasks: Iterable[Task], trials: int, switch: str, seed: int
                  ) -> list[EpisodeSpec]:
    """Every episode of a run, task by task in the order given, trial k on initial state k."""
    return [
        EpisodeSpec(task.suite.value, task.paper_index.value, task.code_id.value, trial, switch,
                    episode_seed(seed, task.suite, task.code_id.value, trial))
        for task in tasks
        for trial in range(trials)
    ]


def default_out_dir(policy: str, suite: Suite | str, variant: str | None = None) -> Path:
    """``runs/<policy>[-<variant>]-<suite>``, with import paths made file-name safe."""
    name = "-".join(part for part in (policy, variant, Suite.parse(suite).value) if part)
    return Path("runs") / re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def make_record(config: RunConfig, spec: EpisodeSpec, outcome: Mapping[str, Any]
                ) -> dict[str, Any]:
    """One ``episodes.jsonl`` line: the task under both numberings, provenance and the result."""
    task = spec.task
    return {
        "schema": RECORD_SCHEMA,
        "comani_version": __version__,
        "suite": spec.suite,
        "paper_index": task.paper_index.value,
        "code_id": task.code_id.value,
        "split": task.split.value,
        "instruction": task.instruction,
        "init_index": spec.init_index,
        "switch": spec.switch,
        "seed": spec.seed,
        "policy": config.policy,
        "checkpoint": config.checkpoint,
        "checkpoint_sha256": config.checkpoint_sha256,
        "variant": config.variant,
        "config": config.to_dict(),
        "result": dict(outcome["result"]),
        "wall_time": outcome["wall_time"],
        "replay": outcome.get("replay"),
    }


@dataclass
class RunSummary:
    """What ``evaluate`` did (the CLI prints it; tests check it)."""

    out_dir: Path
    planned: int
    skipped: int
    ran: int = 0
    successes: int = 0
    finished: int = 0
    errors: dict[str, int] = field(default_factory=dict)

    @property
    def success_rate(self) -> float:
        return self.successes / self.finished if self.finished else float("nan")


def evaluate(
    policy: str,
    suite: str,
    *,
    tasks: str | None = None,
    trials: int | None = None,
    switch: str = "es",
    workers: int = 1,
    backend: str = "local",
    ray_address: str | None = None,
    out_dir: str | Path | None = None,
    checkpoint: str | None = None,
    variant: str | None = None,
    record: str = "none",
    seed: int = 0,
    max_steps: int | None = None,
    image_size: int = 128,
    policy_kwargs: Mapping[str, Any] | None = None,
    env_factory: Callable[..., Any] | str | None = None,
    episode_fn: Callable[..., Any] | str | None = None,
    progress: bool = True,
) -> RunSummary:
    """Evaluate ``policy`` on ``suite`` and append each episode's record as it finishes.

    ``env_factory`` and ``episode_fn`` (callables or ``"module:function"``) default to the
    simulator and the real rollout; tests pass ``comani.evaluation.fakes`` versions so the
    runner is exercised without MuJoCo.
    """
    config, chosen = _run_config(policy, suite, tasks, trials, switch, checkpoint, variant,
                                 record, seed, max_steps, policy_kwargs or {})
    check_backend_options(backend, workers, ray_address)
    if env_factory is None:  # the simulator: its scene files bound the number of trials
        check_initial_states(config.suite, config.trials)
    out = Path(out_dir) if out_dir else default_out_dir(policy, config.suite, variant)
    out = out.resolve()
    prepare_run_dir(out, config)
    episodes_file = out / EPISODES_FILE
    previous = read_episodes(episodes_file)
    plan = plan_episodes(chosen, config.trials, switch, seed)
    finished = done_keys(previous)
    todo = [s for s in plan if _key(s) not in finished]
    summary = RunSummary(out, planned=len(plan), skipped=len(plan) - len(todo))
    planned_keys = {_key(s) for s in plan}
    for old in previous:
        if EpisodeKey.of(old) in planned_keys:
            _count(summary, old["result"])
    if not todo:
        return summary
    worker_config = WorkerConfig(
        policy=policy, suite=config.suite, out_dir=str(out), checkpoint=config.checkpoint,
        variant=variant, policy_kwargs=dict(config.policy_kwargs), record=record,
        max_steps=max_steps, seed=seed, image_size=image_size,
        env_factory=env_factory or DEFAULT_ENV_FACTORY, episode_fn=episode_fn or DEFAULT_EPISODE_FN)
    runner = make_backend(backend, worker_config, workers, ray_address)
    try:
        with EpisodeWriter(episodes_file) as writer, _Progress(progress, len(todo), summary) as bar:
            for spec, outcome in runner.run(todo):
                record_line = make_record(config, spec, outcome)
                writer.append(record_line)
                summary.ran += 1
                _count(summary, record_line["result"])
                bar.advance(summary)
    finally:
        runner.close()
    return summary


def check_initial_states(suite: str, trials: int) -> None:
    """Trial k needs matched initial state k: refuse more trials than the suite has states."""
    from comani.sim.scenes import SceneFileError, load_scene_set

    try:
        available = len(load_scene_set(suite))
    except SceneFileError as exc:
        raise EvaluationError(str(exc)) from None
    if trials > available:
        raise EvaluationError(
            f"{Suite.parse(suite).title} has {available} matched initial states "
            f"(0-{available - 1}), too few for --trials {trials}; lower --trials or generate "
            f"more with `comani scenes --suite {suite} --count {trials}`")


def _run_config(policy: str, suite: str, tasks: str | None, trials: int | None, switch: str,
                checkpoint: str | None, variant: str | None, record: str, seed: int,
                max_steps: int | None, policy_kwargs: Mapping[str, Any]
                ) -> tuple[RunConfig, tuple[Task, ...]]:
    """Validate what the user typed (one clear error each) before anything is started."""
    from policies.registry import POLICIES, default_checkpoint, resolve

    suite_value = Suite.parse(suite)
    chosen = parse_task_list(tasks, suite_value)
    if not chosen:
        raise EvaluationError(f"--tasks {tasks!r} selects no {suite_value.title} task")
    trials = default_trials(suite_value) if trials is None else trials
    if trials < 1:
        raise EvaluationError(f"--trials must be at least 1, got {trials}")
    if max_steps is not None and max_steps < 1:
        raise EvaluationError(f"--max-steps must be at least 1, got {max_steps}")
    if switch not in SWITCHES:
        raise EvaluationError(f"unknown switch {switch!r}; choose one of: {', '.join(SWITCHES)}")
    if record not in RECORD_MODES:
        raise EvaluationError(f"unknown record mode {record!r}; choose one of: "
                              f"{', '.join(RECORD_MODES)}")
    resolve(policy, POLICIES, "policy")  # unknown names fail here, listing the valid ones
    if checkpoint is None:  # record the weights the policy will load on its own
        checkpoint = default_checkpoint(policy, variant, **policy_kwargs)
    sha = None
    if checkpoint is not None and Path(checkpoint).exists():
        checkpoint = str(Path(checkpoint).resolve())
        sha = sha256_of(checkpoint)
    config = RunConfig(
        policy=policy, suite=suite_value.value,
        tasks=tuple(t.paper_index.value for t in chosen),
        task_code_ids=tuple(t.code_id.value for t in chosen),
        trials=trials, switch=switch, seed=seed, checkpoint=checkpoint,
        checkpoint_sha256=sha, variant=variant, record=record, max_steps=max_steps,
        policy_kwargs=dict(policy_kwargs))
    return config, chosen


def _key(spec: EpisodeSpec) -> EpisodeKey:
    return EpisodeKey(spec.suite, spec.code_id, spec.init_index, spec.switch)


def _count(summary: RunSummary, result: Mapping[str, Any]) -> None:
    summary.finished += 1
    summary.successes += bool(result.get("success"))
    if result.get("error"):
        kind = str(result["error"]).split(":", 1)[0]
        summary.errors[kind] = summary.errors.get(kind, 0) + 1


class _Progress:
    """Rich progress bar: episodes, episodes/min, ETA and the running success rate."""

    def __init__(self, enabled: bool, total: int, summary: RunSummary) -> None:
        self.enabled = enabled and total > 0
        self.total = total
        self.start = time.perf_counter()
        self.summary = summary

    def __enter__(self) -> _Progress:
        if not self.enabled:
            return self
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TextColumn("ETA"),
            TimeRemainingColumn(), TextColumn("SR {task.fields[sr]}"))
        self.progress.__enter__()
        resumed = f" ({self.summary.skipped} done before)" if self.summary.skipped else ""
        self.task = self.progress.add_task(f"episodes{resumed}", total=self.total,
                                           rate="-- ep/min", sr=self._sr())
        return self

    def _sr(self) -> str:
        rate = self.summary.success_rate
        return "--" if np.isnan(rate) else f"{100 * rate:.1f}%"

    def advance(self, summary: RunSummary) -> None:
        if not self.enabled:
            return
        per_minute = 60.0 * summary.ran / max(time.perf_counter() - self.start, 1e-9)
        self.progress.update(self.task, advance=1, rate=f"{per_minute:.1f} ep/min",
                             sr=self._sr())

    def __exit__(self, *exc: object) -> None:
        if self.enabled:
            self.progress.__exit__(None, None, None)
