"""The parallel, resumable generation driver behind ``comani generate``.

Work is cut into *slots*: slot ``k`` of task ``t`` is "the k-th successful demo of t". Each slot
has its own seeds, so it is generated the same way whichever worker takes it and however often
the run is restarted. A worker writes each finished slot as its own small HDF5 file
``<out>.parts/demos/<task>_slot<k>.hdf5`` through a temporary name and an atomic rename, so a
part file either is complete or does not exist: ``kill -9`` at any moment loses at most the
slots in progress, and a rerun generates exactly the missing slots (no loss, no duplicate). At
the end the parts are merged, in task and slot order, into ``<out>`` (again atomically) and the
stats are written beside it.

The simulator is behind :class:`DemoFactory` (built inside each worker process from a picklable
:class:`FactorySpec`), so the bookkeeping is tested without MuJoCo.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import queue
import shutil
import time
import traceback
from collections.abc import Callable, Mapping
from contextlib import AbstractContextManager, ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from comani.datagen.hdf5 import Dataset, DatasetError, DatasetWriter, Demo
from comani.datagen.stats import TaskStats, build_stats, write_stats
from comani.errors import CoManiError
from comani.importing import load_target
from comani.progress import ProgressFactory, progress_bar
from comani.run_dir import check_same_run, read_identity, remaining, run_lock, write_atomically
from comani.tasks import Split, Suite, Task, suite_tasks


def sequence_atomic_tasks(include_ood: bool = False) -> tuple[Task, ...]:
    """``--suite seq`` trains on atomic Mod subtasks only: those the sequences use."""
    mod = {t.paper_index: t for t in suite_tasks(Suite.MOD)}
    used = dict.fromkeys(s.atomic for seq in suite_tasks(Suite.SEQ) for s in seq.subtasks)
    tasks = [mod[i] for i in used if i is not None]
    return tuple(sorted((t for t in tasks if include_ood or t.split is Split.ID),
                        key=lambda t: t.paper_index.value))


def default_tasks(suite: Suite, include_ood: bool = False) -> tuple[Task, ...]:
    """What ``comani generate --suite S`` makes without ``--tasks``: the ID tasks (+ OOD)."""
    if suite is Suite.SEQ:
        return sequence_atomic_tasks(include_ood)
    return tuple(t for t in suite_tasks(suite) if include_ood or t.split is Split.ID)


@dataclass(frozen=True)
class Slot:
    """The ``index``-th successful demo of ``task``."""

    task: Task
    index: int

    @property
    def file_name(self) -> str:
        return f"{self.task.label}_slot{self.index:03d}.hdf5"

    def seed(self, base_seed: int) -> int:
        """A seed of its own, independent of workers and restarts."""
        seq = np.random.SeedSequence([base_seed, list(Suite).index(self.task.suite),
                                      self.task.paper_index.value, self.index])
        return int(seq.generate_state(1)[0])


@dataclass
class SlotResult:
    """What a factory returns for one slot: the demo (None if every attempt failed)."""

    demo: Demo | None
    attempts: int
    seconds: float
    env_args: dict[str, Any]
    timing: dict[str, float] = field(default_factory=dict)
    failures: dict[str, int] = field(default_factory=dict)


class DemoFactory(Protocol):
    """Makes demos for slots; one lives in each worker process (it owns an env)."""

    def generate(self, slot: Slot, seed: int, max_attempts: int,
                 on_attempt: Callable[[bool], None]) -> SlotResult: ...


@dataclass(frozen=True)
class FactorySpec:
    """How a worker builds its factory: ``"module:callable"`` and keyword arguments."""

    target: str
    kwargs: Mapping[str, Any] = field(default_factory=dict)

    def build(self) -> DemoFactory:
        return load_target(self.target)(**dict(self.kwargs))


@dataclass
class RunSettings:
    suite: Suite
    tasks: tuple[Task, ...]
    demos: int
    out: Path
    factory: FactorySpec
    workers: int = 2
    seed: int = 0
    max_attempts: int = 30
    valid_fraction: float = 0.0
    scene_set_version: str = "generation-v1"
    #: settings a resumed run must share with the parts already on disk
    identity: Mapping[str, Any] = field(default_factory=dict)
    fresh: bool = False

    @property
    def parts(self) -> Path:
        return parts_dir(self.out)

    def slots(self) -> list[Slot]:
        return [Slot(t, k) for t in self.tasks for k in range(self.demos)]

    def plan(self) -> dict[str, Any]:
        return {"suite": self.suite.value, "seed": self.seed,
                "scene_set_version": self.scene_set_version, **dict(self.identity)}


class GenerationError(CoManiError, RuntimeError):
    """The run cannot start or could not finish; the message says what to do."""


def parts_dir(out: Path) -> Path:
    return out.with_name(out.name + ".parts")


def demos_dir(out: Path) -> Path:
    return parts_dir(out) / "demos"


# ------------------------------------------------------------------------------------------
# The parts folder: lock, plan, validation of what a previous run left
# ------------------------------------------------------------------------------------------


#: How a refused resume is fixed (ends the message naming the settings that differ).
PLAN_FIX = ("rerun with the original settings to resume, pass --fresh to discard them, or "
            "choose another --out")


def generation_lock(parts: Path) -> AbstractContextManager[None]:
    """One generator per output: a second one would race on the same slots
    (:func:`comani.run_dir.run_lock` on ``<out>.parts/LOCK``, dropped by the kernel when its
    owner dies)."""
    parts.mkdir(parents=True, exist_ok=True)
    return run_lock(parts, tool="comani generate", error=GenerationError)


def check_plan(settings: RunSettings) -> None:
    """Refuse to resume parts made with different settings (they would mix two datasets)."""
    path = settings.parts / "plan.json"
    plan = settings.plan()
    old = read_identity(path, error=GenerationError, fix=PLAN_FIX)
    if old is not None:
        check_same_run(settings.parts, old, plan, fix=PLAN_FIX, error=GenerationError)
    write_atomically(path, json.dumps(plan, indent=2, sort_keys=True) + "\n")


def scan_parts(out: Path, log: Callable[[str], None] = print) -> dict[str, Path]:
    """Finished part files by name; removes temporaries and anything unreadable.

    A part is only ever renamed into place when complete, but a disk filling up or a foreign
    copy could still leave a damaged one: re-validating it here means such a demo is redone,
    never counted.
    """
    folder = demos_dir(out)
    folder.mkdir(parents=True, exist_ok=True)
    done: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        if path.name.endswith(".tmp"):
            path.unlink(missing_ok=True)
            continue
        if path.suffix != ".hdf5":
            continue
        try:
            with Dataset(path) as part:
                problems = part.check()
                if len(part.names) != 1:
                    problems.append(f"holds {len(part.names)} demos, expected 1")
        except DatasetError as exc:
            problems = [str(exc)]
        if problems:
            log(f"discarding damaged part {path.name}: {problems[0]}")
            path.unlink(missing_ok=True)
            continue
        done[path.name] = path
    return done


def write_part(out: Path, slot: Slot, result: SlotResult, scene_set_version: str) -> Path:
    """One finished slot, atomically (temporary file + rename inside DatasetWriter)."""
    assert result.demo is not None
    demo = result.demo
    demo.meta["slot"] = slot.index
    demo.meta["generation"] = {"attempts": result.attempts, "seconds": round(result.seconds, 3),
                               "timing": {k: round(v, 4) for k, v in result.timing.items()},
                               "failures": result.failures}
    path = demos_dir(out) / slot.file_name
    with DatasetWriter(path, env_args=result.env_args, suite=slot.task.suite.value,
                       scene_set_version=scene_set_version) as writer:
        writer.add(demo)
    return path


# ------------------------------------------------------------------------------------------
# Workers
# ------------------------------------------------------------------------------------------


def _worker_main(spec: FactorySpec, settings_out: str, max_attempts: int, base_seed: int,
                 scene_set_version: str, jobs: Any, results: Any) -> None:
    """A worker process: build the factory (and its env) once, then take slots until told."""
    parent = os.getppid()
    factory = None
    try:
        factory = spec.build()
        while True:
            try:
                slot = jobs.get(timeout=1.0)
            except queue.Empty:
                slot = False
            if os.getppid() != parent:  # the driver was killed: stop, a rerun resumes
                return
            if slot is None:
                return
            if slot is False:
                continue
            _run_slot(factory, slot, Path(settings_out), max_attempts, base_seed,
                      scene_set_version, _orphan_aware(results.put, parent))
    except _DriverGone:
        return
    except BaseException:  # reported to the parent, which stops the run with it
        results.put(("error", traceback.format_exc()))
    finally:
        close_factory(factory)


class _DriverGone(Exception):
    """The driver process died: stop this worker after the current attempt."""


def _orphan_aware(emit: Callable[[tuple], None], parent: int) -> Callable[[tuple], None]:
    def checked(message: tuple) -> None:
        if os.getppid() != parent:
            raise _DriverGone
        emit(message)

    return checked


def close_factory(factory: DemoFactory | None) -> None:
    """Release the factory's env (renderers left open make EGL complain at exit)."""
    close = getattr(factory, "close", None)
    if callable(close):
        close()


def _run_slot(factory: DemoFactory, slot: Slot, out: Path, max_attempts: int, base_seed: int,
              scene_set_version: str, emit: Callable[[tuple], None]) -> None:
    label = slot.task.label
    result = factory.generate(slot, slot.seed(base_seed), max_attempts,
                              lambda ok: emit(("attempt", label, bool(ok))))
    if result.demo is not None:
        write_part(out, slot, result, scene_set_version)
    emit(("slot", label, slot.index, result.demo is not None, result.attempts, result.seconds,
          result.timing, result.failures))


# ------------------------------------------------------------------------------------------
# The run
# ------------------------------------------------------------------------------------------


@dataclass
class Tally:
    """Live per-task counts for the progress display (this run only)."""

    attempts: int = 0
    successes: int = 0
    done_before: int = 0
    finished: int = 0
    failed_slots: int = 0

    @property
    def rate(self) -> str:
        return f"{self.successes / self.attempts:.0%}" if self.attempts else "-"


@dataclass
class RunReport:
    out: Path
    stats_path: Path | None
    demos: int
    new_demos: int
    failed_slots: dict[str, int]
    wall_seconds: float


def run_generation(settings: RunSettings, console: Any | None = None,
                   progress: ProgressFactory | None = None) -> RunReport:
    """Generate every missing slot, merge, and write stats. Safe to rerun after a crash.

    ``console`` (rich) prints the resume and damaged-part notes; ``progress`` draws one bar
    per task (None: the installed renderer, comani.progress).
    """
    from rich.console import Console

    console = console or Console()
    if settings.fresh and settings.parts.exists():
        shutil.rmtree(settings.parts)
    with generation_lock(settings.parts):
        check_plan(settings)
        done = scan_parts(settings.out, lambda m: console.print(f"[yellow]{m}"))
        pending = remaining(settings.slots(), lambda s: s.file_name in done)
        tallies = {t.label: Tally() for t in settings.tasks}
        for slot in settings.slots():
            if slot.file_name in done:
                tallies[slot.task.label].done_before += 1
        if done and pending:
            console.print(f"resuming: {len(settings.slots()) - len(pending)} demos already done, "
                          f"{len(pending)} to go")
        start = time.perf_counter()
        if pending:
            _execute(settings, pending, tallies, progress)
        wall = time.perf_counter() - start
        new = sum(t.finished for t in tallies.values())
        failed = {k: t.failed_slots for k, t in tallies.items() if t.failed_slots}
        total, stats_file = merge_parts(settings, wall_seconds=wall, new_demos=new)
        return RunReport(settings.out, stats_file, total, new, failed, wall)


def _execute(settings: RunSettings, pending: list[Slot], tallies: dict[str, Tally],
             progress: ProgressFactory | None) -> None:
    """Run the pending slots in-process (workers=0) or in worker processes, one progress bar
    per task (demos done, generation success rate, attempts)."""
    by_label = {t.label: t for t in settings.tasks}
    with ExitStack() as bars:
        rows = {}
        for label, tally in tallies.items():
            task = by_label[label]
            rows[label] = bars.enter_context(progress_bar(
                progress, settings.demos,
                f"{label} (code:{task.code_id.value}) {task.instruction[:44]}",
                completed=tally.done_before, rate="-", tries=0))

        def handle(message: tuple) -> None:
            kind, label = message[0], message[1]
            tally = tallies[label]
            finished = 0
            if kind == "attempt":
                tally.attempts += 1
                tally.successes += bool(message[2])
            elif kind == "slot":
                if message[3]:
                    tally.finished += 1
                    finished = 1
                else:
                    tally.failed_slots += 1
                    log_gave_up(settings.out, label, message)
            rows[label].advance(finished, rate=tally.rate, tries=tally.attempts)

        if settings.workers <= 0:
            factory = settings.factory.build()
            try:
                for slot in pending:
                    _run_slot(factory, slot, settings.out, settings.max_attempts, settings.seed,
                              settings.scene_set_version, handle)
            finally:
                close_factory(factory)
            return
        _execute_parallel(settings, pending, handle)


def _execute_parallel(settings: RunSettings, pending: list[Slot],
                      handle: Callable[[tuple], None]) -> None:
    # spawn, not fork: MuJoCo/EGL contexts and torch threads do not survive a fork
    ctx = mp.get_context("spawn")
    jobs, results = ctx.Queue(), ctx.Queue()
    # interleave tasks so that every row moves and per-task ETAs appear early
    order = sorted(pending, key=lambda s: (s.index, s.task.paper_index.value))
    for slot in order:
        jobs.put(slot)
    workers = [ctx.Process(target=_worker_main, daemon=True,
                           args=(settings.factory, str(settings.out), settings.max_attempts,
                                 settings.seed, settings.scene_set_version, jobs, results))
               for _ in range(min(settings.workers, len(order)))]
    for _ in workers:
        jobs.put(None)
    for worker in workers:
        worker.start()
    remaining = len(order)
    try:
        while remaining:
            try:
                message = results.get(timeout=1.0)
            except queue.Empty:
                if not any(w.is_alive() for w in workers):
                    raise GenerationError(
                        "all generation workers exited early (killed, or out of memory?); "
                        "rerun the same command to resume") from None
                continue
            if message[0] == "error":
                raise GenerationError(f"a generation worker failed:\n{message[1]}")
            handle(message)
            remaining -= message[0] == "slot"
    finally:
        for worker in workers:
            if worker.is_alive() and remaining:
                worker.terminate()
            worker.join(timeout=10)


def log_gave_up(out: Path, label: str, message: tuple) -> None:
    """Remember the attempts of a slot that gave up, so the stats count them too."""
    _, _, index, _, attempts, seconds, timing, failures = message
    record = {"task": label, "slot": index, "attempts": attempts, "seconds": seconds,
              "timing": timing, "failures": failures}
    with (parts_dir(out) / "gave_up.jsonl").open("a") as handle:
        handle.write(json.dumps(record) + "\n")


def read_gave_up(out: Path) -> list[dict[str, Any]]:
    path = parts_dir(out) / "gave_up.jsonl"
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut by a crash
            continue
    return records


# ------------------------------------------------------------------------------------------
# Merge
# ------------------------------------------------------------------------------------------


def merge_parts(settings: RunSettings, *, wall_seconds: float = 0.0,
                new_demos: int = 0) -> tuple[int, Path | None]:
    """All finished parts of the planned slots -> ``settings.out`` and its stats file."""
    done = scan_parts(settings.out, lambda _m: None)
    n_valid = round(settings.valid_fraction * settings.demos)
    stats = {t.label: TaskStats(t.suite.value, t.paper_index.value, t.code_id.value,
                                t.instruction) for t in settings.tasks}
    writer: DatasetWriter | None = None
    count = 0
    try:
        for slot in settings.slots():
            path = done.get(slot.file_name)
            if path is None:
                continue
            with Dataset(path) as part:
                demo = part.demo(part.names[0])
                if writer is None:
                    writer = DatasetWriter(
                        settings.out, env_args=part.env_args, suite=settings.suite.value,
                        scene_set_version=settings.scene_set_version,
                        extra_meta={"generator": "mimicgen", "plan": settings.plan(),
                                    "tasks": [t.label for t in settings.tasks]})
            writer.add(demo, valid=slot.index >= settings.demos - n_valid)
            gen = demo.meta.get("generation", {})
            stats[slot.task.label].add(int(gen.get("attempts", 1)), 1,
                                       float(gen.get("seconds", 0.0)), gen.get("timing"),
                                       gen.get("failures"))
            count += 1
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    if writer is None:
        return 0, None
    writer.close()
    for record in read_gave_up(settings.out):
        if record["task"] in stats:
            stats[record["task"]].add(int(record["attempts"]), 0, float(record["seconds"]),
                                      record.get("timing"), record.get("failures"))
    doc = build_stats(stats.values(), wall_seconds=wall_seconds, workers=settings.workers,
                      run_successes=new_demos,
                      extra={"dataset": str(settings.out), "demos_per_task": settings.demos})
    return count, write_stats(settings.out, doc)
