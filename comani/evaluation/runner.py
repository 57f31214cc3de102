"""``comani evaluate``: plan a suite's episodes, play the missing ones, append their records.

The paper's protocol is the default: 30 trials per atomic task, 20 per sequence, trial ``k``
starts from the suite's matched initial state ``k`` (the same scene for every method) with a seed
fixed by ``(seed, suite, task code ID, trial)``. A rerun of the same command skips every episode
already in ``episodes.jsonl`` (keyed by suite, code ID, initial state and switching mode), so an
interrupted run resumes where it stopped; the set of episodes and every deterministic record are
the same whatever the backend or worker count. A rerun with other result-changing settings is
refused (:func:`~comani.evaluation.records.check_run_identity`), episodes that could not be
evaluated (error records) are played again, and one evaluation at a time holds the directory.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from comani import __version__
from comani.episode_records import EPISODES_FILE, EpisodeRecord, shortfall
from comani.evaluation.backends import check_backend_options, make_backend
from comani.evaluation.records import (
    EpisodeKey,
    EpisodeWriter,
    RunConfig,
    check_run_identity,
    effective_records,
    is_error_record,
    read_episodes,
    run_lock,
    write_run_file,
)
from comani.evaluation.request import DEFAULT_TRIALS as DEFAULT_TRIALS
from comani.evaluation.request import RECORD_MODES as RECORD_MODES
from comani.evaluation.request import SWITCHES as SWITCHES
from comani.evaluation.request import EvaluationRequest
from comani.evaluation.request import default_out_dir as default_out_dir
from comani.evaluation.request import default_trials as default_trials
from comani.evaluation.worker import EpisodeSpec, EvaluationError
from comani.progress import ProgressFactory, progress_bar, resolve_progress
from comani.run_dir import remaining
from comani.tasks import Suite, Task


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


def make_record(config: RunConfig, spec: EpisodeSpec, outcome: Mapping[str, Any],
                training: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """One ``episodes.jsonl`` line: the task under both numberings, provenance and the result.

    ``training`` is the leakage guard's answer (comani.provenance.guard): the record
    then says what the checkpoint was trained on and which of it overlaps this task.

    An outcome with ``status: "error"`` (the episode could not be evaluated) keeps that status
    and its reason, with no result: it must never be read as a policy failure.
    """
    provenance: dict[str, Any] = {}
    if training is not None:
        from comani.provenance import record_fields

        provenance = record_fields(training, spec.paper_index)
    status = {}
    if outcome.get("status"):
        status = {"status": outcome["status"], "error": outcome.get("error"),
                  "error_type": outcome.get("error_type")}
    return EpisodeRecord.for_task(
        spec.task, spec.init_index, policy=config.policy, switch=spec.switch,
        variant=config.variant, result=outcome.get("result"), comani_version=__version__,
        checkers_version=config.checkers_version, seed=spec.seed, checkpoint=config.checkpoint,
        checkpoint_sha256=config.checkpoint_sha256, config=config.to_dict(),
        wall_time=outcome["wall_time"], replay=outcome.get("replay"), **provenance, **status,
        policy_isolated=bool(outcome.get("policy_isolated")),
    ).to_dict()


@dataclass
class RunSummary:
    """What ``evaluate`` did (the CLI prints it; tests check it). Counts are over the planned
    episodes, each counted once (its effective record)."""

    out_dir: Path
    planned: int
    skipped: int
    ran: int = 0
    successes: int = 0
    finished: int = 0
    #: Episodes failed by a policy fault, by kind (an exception type, "invalid policy output").
    errors: dict[str, int] = field(default_factory=dict)
    #: Episodes that could not be evaluated (error records), by kind; a rerun plays them.
    not_evaluated: dict[str, int] = field(default_factory=dict)
    #: One example reason per kind in ``not_evaluated``.
    not_evaluated_reasons: dict[str, str] = field(default_factory=dict)
    #: The record that counts for each planned episode.
    effective: dict[EpisodeKey, Any] = field(default_factory=dict, repr=False)
    #: Seconds the backend took to start (in-process workers build their policy and envs
    #: then; pool processes on their first episode) and to play the episodes after that.
    setup_s: float = 0.0
    play_s: float = 0.0
    #: Why the evaluated model counts as under-trained (comani.episode_records.shortfall).
    under_trained: str | None = None

    @property
    def success_rate(self) -> float:
        return self.successes / self.finished if self.finished else float("nan")

    @property
    def unevaluated(self) -> int:
        return sum(self.not_evaluated.values())

    def add(self, key: EpisodeKey, record: Mapping[str, Any]) -> None:
        """A new record for ``key``: a result replaces an error record, never the reverse."""
        if key not in self.effective or is_error_record(self.effective[key]):
            self.effective[key] = record
        self.count()

    def count(self) -> None:
        """(Re)compute the counts from each planned episode's effective record."""
        self.successes = self.finished = 0
        self.errors, self.not_evaluated, self.not_evaluated_reasons = {}, {}, {}
        for record in self.effective.values():
            if is_error_record(record):
                kind = str(record.get("error_type") or "error")
                self.not_evaluated[kind] = self.not_evaluated.get(kind, 0) + 1
                self.not_evaluated_reasons.setdefault(kind, str(record.get("error")))
                continue
            result = record["result"]
            self.finished += 1
            self.successes += bool(result.get("success"))
            if result.get("error"):
                kind = str(result["error"]).split(":", 1)[0]
                self.errors[kind] = self.errors.get(kind, 0) + 1


def evaluate(policy: str, suite: str, *,
             progress: bool | ProgressFactory | None = None, **options: Any) -> RunSummary:
    """Evaluate ``policy`` on ``suite`` with :class:`EvaluationRequest`'s options as keywords.

    A convenience for scripts and tests: ``evaluate("scripted", "mod", tasks="0", trials=5)``
    is ``evaluate_request(EvaluationRequest("scripted", "mod", tasks="0", trials=5))``.
    ``progress``: a bar factory (comani.progress), False for none, True or None for the one
    the caller installed (:func:`comani.progress.use_progress`; by default none).
    """
    return evaluate_request(EvaluationRequest(policy, suite, **options),
                            progress=resolve_progress(progress))


def evaluate_request(request: EvaluationRequest, *,
                     progress: ProgressFactory | None = None) -> RunSummary:
    """Play the episodes of ``request`` missing from its run directory, appending each record
    as it finishes; return what the directory holds for the plan.

    OOD tasks the checkpoint was trained on are refused unless ``request.allow_leakage`` (then
    every record names the overlap; comani.provenance). ``progress`` draws the episodes bar
    (None: the installed renderer, comani.progress).
    """
    config, chosen, checkpoint_path = request.run_config()
    from comani.provenance import guard

    training = guard(request.policy, checkpoint_path, chosen, request.allow_leakage,
                     request.allow_perception_mismatch)
    check_backend_options(request.backend, request.workers, request.ray_address,
                          request.envs_per_worker)
    if request.uses_simulator:  # its scene files bound the number of trials
        check_initial_states(config.suite, config.trials)
    out = request.run_dir()
    worker_config = request.worker_config(config, checkpoint_path, out)
    plan = plan_episodes(chosen, config.trials, request.switch, request.seed)
    summary, todo = _resume_state(out, config, plan)
    if todo:  # else nothing to write: no lock, so a finished run may sit in a read-only place
        out.mkdir(parents=True, exist_ok=True)
        with run_lock(out):
            summary, todo = _resume_state(out, config, plan)  # as it is now that we hold the lock
            if todo:
                runner = make_backend(request.backend, worker_config, request.workers,
                                      request.ray_address)
                try:
                    _play(runner, out, config, todo, summary, progress, training)
                finally:
                    runner.close()
    summary.under_trained = shortfall(training.get("trained_on"))
    return summary


def _resume_state(out: Path, config: RunConfig, plan: list[EpisodeSpec]
                  ) -> tuple[RunSummary, list[EpisodeSpec]]:
    """What the run directory already holds for ``plan`` (checked to be this run), and what is
    left to play: episodes with no record, or only error records."""
    previous = read_episodes(out / EPISODES_FILE)
    check_run_identity(out, config, previous)
    planned_keys = {_key(s) for s in plan}
    effective = {key: record for key, record in effective_records(previous).items()
                 if key in planned_keys}
    todo = remaining(plan, lambda s: _key(s) in effective
                     and not is_error_record(effective[_key(s)]))
    summary = RunSummary(out, planned=len(plan), skipped=len(plan) - len(todo),
                         effective=effective)
    summary.count()
    return summary, todo


def _play(runner: Any, out: Path, config: RunConfig, todo: list[EpisodeSpec],
          summary: RunSummary, progress: ProgressFactory | None,
          training: Mapping[str, Any] | None) -> None:
    """Play ``todo`` and append each record as it arrives; run.json goes with the first one,
    so a start that fails (a bad checkpoint, a policy that cannot be built) binds nothing."""
    begun = time.perf_counter()
    runner.start()
    resumed = f" ({summary.skipped} done before)" if summary.skipped else ""
    start = time.perf_counter()
    summary.setup_s = start - begun
    with EpisodeWriter(out / EPISODES_FILE) as writer, \
            progress_bar(progress, len(todo), f"episodes{resumed}", rate="-- ep/min",
                         sr=_success_rate(summary)) as bar:
        for spec, outcome in runner.run(todo):
            record_line = make_record(config, spec, outcome, training)
            if summary.ran == 0:
                write_run_file(out, config)
            writer.append(record_line)
            summary.ran += 1
            summary.add(_key(spec), record_line)
            summary.play_s = time.perf_counter() - start
            per_minute = 60.0 * summary.ran / max(summary.play_s, 1e-9)
            bar.advance(1, rate=f"{per_minute:.1f} ep/min", sr=_success_rate(summary))


def _success_rate(summary: RunSummary) -> str:
    """The running SR as the progress bar shows it."""
    rate = summary.success_rate
    return "--" if np.isnan(rate) else f"{100 * rate:.1f}%"


def check_initial_states(suite: str, trials: int) -> None:
    """Trial k needs matched initial state k: refuse more trials than the suite has states."""
    from comani.sim.scene_sets import SceneFileError, load_scene_set

    try:
        available = len(load_scene_set(suite))
    except SceneFileError as exc:
        raise EvaluationError(str(exc)) from None
    if trials > available:
        raise EvaluationError(
            f"{Suite.parse(suite).title} has {available} matched initial states "
            f"(0-{available - 1}), too few for --trials {trials}; lower --trials or generate "
            f"more with `comani scenes --suite {suite} --count {trials}`")


def _key(spec: EpisodeSpec) -> EpisodeKey:
    return EpisodeKey(spec.suite, spec.code_id, spec.init_index, spec.switch)
