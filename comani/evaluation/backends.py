"""Where episodes run: in this process, in a local pool of worker processes, or on Ray.

Every backend takes :class:`EpisodeSpec` s and yields ``(spec, outcome)`` pairs as episodes
finish (in completion order, not plan order); the runner turns them into records. Each worker
owns one :class:`EpisodeWorker` (one policy, one env) for its whole life, or with
``--envs-per-worker N`` one :class:`~comani.evaluation.batch.BatchedWorker` (N envs, one
policy call per batch), which hands each outcome on as its episode ends.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import queue
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import util
from typing import Any, Protocol

from comani.evaluation.batch import BatchedWorker
from comani.evaluation.worker import EpisodeSpec, EpisodeWorker, EvaluationError, WorkerConfig
from comani.processes import PARENT_POLL_S, exit_with_parent

BACKENDS = ("local", "ray")
#: Start method of local workers: a fresh interpreter, so no MuJoCo/EGL/torch state is inherited.
START_METHOD = "spawn"

Outcome = dict[str, Any]


class Backend(Protocol):
    def start(self) -> None:
        """Build what can be built before the first episode (bad options fail here)."""

    def run(self, specs: Sequence[EpisodeSpec]) -> Iterator[tuple[EpisodeSpec, Outcome]]: ...

    def close(self) -> None: ...


class InProcessBackend:
    """``--workers 1``: no subprocess, so tracebacks and debuggers work as usual."""

    def __init__(self, config: WorkerConfig) -> None:
        self.worker = EpisodeWorker(config)

    def start(self) -> None:
        self.worker.setup()

    def run(self, specs: Sequence[EpisodeSpec]) -> Iterator[tuple[EpisodeSpec, Outcome]]:
        for spec in specs:
            yield spec, self.worker.run(spec)

    def close(self) -> None:
        self.worker.close()


# One worker per pool process, built on that process's first episode.
_PROCESS_WORKER: EpisodeWorker | None = None


def _run_in_process(config: WorkerConfig, spec: EpisodeSpec) -> Outcome:
    global _PROCESS_WORKER
    if _PROCESS_WORKER is None:
        _PROCESS_WORKER = EpisodeWorker(config)
        # pool processes leave through os._exit, which skips atexit; Finalize still runs
        util.Finalize(_PROCESS_WORKER, _PROCESS_WORKER.close, exitpriority=10)
    return _PROCESS_WORKER.run(spec)


class ProcessPoolBackend:
    """``--workers N`` on one machine: N spawned processes, episodes handed out as they free up."""

    def __init__(self, config: WorkerConfig, workers: int) -> None:
        self.config = config
        self.pool = ProcessPoolExecutor(max_workers=workers,
                                        mp_context=multiprocessing.get_context(START_METHOD),
                                        initializer=exit_with_parent, initargs=(os.getpid(),))

    def start(self) -> None:
        """Workers build their policy and env on their first episode (a failure there stops
        the run before its record is written)."""

    def run(self, specs: Sequence[EpisodeSpec]) -> Iterator[tuple[EpisodeSpec, Outcome]]:
        futures: dict[Future[Outcome], EpisodeSpec] = {
            self.pool.submit(_run_in_process, self.config, spec): spec for spec in specs
        }
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                try:
                    outcome = future.result()
                except BrokenProcessPool as exc:
                    raise EvaluationError(
                        f"a worker process died ({exc}); the finished episodes are saved: "
                        "rerun the same command to resume") from exc
                yield futures[future], outcome

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class BatchedInProcessBackend:
    """``--workers 1 --envs-per-worker N``: the N envs in this process."""

    def __init__(self, config: WorkerConfig) -> None:
        self.worker = BatchedWorker(config)

    def start(self) -> None:
        self.worker.setup()

    def run(self, specs: Sequence[EpisodeSpec]) -> Iterator[tuple[EpisodeSpec, Outcome]]:
        yield from self.worker.run_many(specs)

    def close(self) -> None:
        self.worker.close()


#: Messages of a batched worker process to the evaluator.
_OUTCOME, _FAILED = "outcome", "failed"


def _serve_batches(config: WorkerConfig, tasks: Any, results: Any, parent_pid: int) -> None:
    """A batched worker process: takes episodes off ``tasks`` as its envs free up (None: no
    more) and puts each outcome on ``results`` the moment its episode ends."""
    exit_with_parent(parent_pid)
    worker = BatchedWorker(config)
    try:
        for spec, outcome in worker.run_many(iter(tasks.get, None)):
            results.put((_OUTCOME, spec, outcome))
    except BaseException as exc:  # a bad option, a full disk: the evaluator raises it
        try:
            pickle.dumps(exc)
        except Exception:
            exc = EvaluationError(f"{type(exc).__name__}: {exc}")
        results.put((_FAILED, exc, None))
    finally:
        worker.close()


class BatchedProcessBackend:
    """``--workers M --envs-per-worker N``: M spawned processes of N envs each, sharing one
    queue of episodes and sending each outcome back as its episode ends (a process pool would
    return a worker's outcomes only with its last)."""

    def __init__(self, config: WorkerConfig, workers: int) -> None:
        context = multiprocessing.get_context(START_METHOD)
        self._tasks = context.Queue()
        self._results = context.Queue()
        self._processes = [
            context.Process(target=_serve_batches, name=f"comani-batched-worker-{k}",
                            args=(config, self._tasks, self._results, os.getpid()))
            for k in range(workers)]
        self._finished = False

    def start(self) -> None:
        """Start the processes; each builds its policy and envs at once (a failure there stops
        the run before any record is written)."""
        for process in self._processes:
            process.start()

    def run(self, specs: Sequence[EpisodeSpec]) -> Iterator[tuple[EpisodeSpec, Outcome]]:
        for spec in specs:
            self._tasks.put(spec)
        for _ in self._processes:
            self._tasks.put(None)
        for _ in specs:
            kind, first, second = self._next_message()
            if kind == _FAILED:
                raise first
            yield first, second
        self._finished = True

    def _next_message(self) -> tuple[str, Any, Any]:
        while True:
            try:
                return self._results.get(timeout=PARENT_POLL_S)
            except queue.Empty:
                dead = [p for p in self._processes if p.exitcode not in (None, 0)]
                if dead:
                    raise EvaluationError(
                        f"a worker process died (exit code {dead[0].exitcode}); the finished "
                        "episodes are saved: rerun the same command to resume") from None

    def close(self) -> None:
        """Let the processes close their envs and leave after a finished run; stop them
        otherwise (an error, an interrupt: what they were playing is not wanted any more)."""
        self._tasks.cancel_join_thread()  # episodes nobody will take must not block our exit
        for process in self._processes:
            if process.pid is None:  # never started
                continue
            process.join(timeout=10 if self._finished else 0)
            if process.is_alive():
                process.terminate()
                process.join(timeout=5)


class RayBackend:
    """``--backend ray``: one actor per worker on a Ray cluster (or a local Ray instance).

    Records come back to this process; replays are written by the actors, so on a multi-node
    cluster ``--out`` must be on a filesystem every node sees.
    """

    def __init__(self, config: WorkerConfig, workers: int, address: str | None = None) -> None:
        ray = import_ray()
        self.ray = ray
        self._owns_ray = not ray.is_initialized()
        if self._owns_ray:
            ray.init(address=address, ignore_reinit_error=True, include_dashboard=False)
        actor_class = ray.remote(EpisodeWorker)
        self.actors = [actor_class.remote(config) for _ in range(workers)]

    def start(self) -> None:
        """Build every actor's policy and env now, so a bad option fails before any episode."""
        self.ray.get([actor.setup.remote() for actor in self.actors])

    def run(self, specs: Sequence[EpisodeSpec]) -> Iterator[tuple[EpisodeSpec, Outcome]]:
        queue = list(reversed(specs))
        in_flight: dict[Any, tuple[Any, EpisodeSpec]] = {}

        def hand_out(actor: Any) -> None:
            if queue:
                spec = queue.pop()
                in_flight[actor.run.remote(spec)] = (actor, spec)

        for actor in self.actors:
            hand_out(actor)
        while in_flight:
            (ref,), _ = self.ray.wait(list(in_flight), num_returns=1)
            actor, spec = in_flight.pop(ref)
            outcome = self.ray.get(ref)
            hand_out(actor)
            yield spec, outcome

    def close(self) -> None:
        for actor in self.actors:
            self.ray.get(actor.close.remote())
            self.ray.kill(actor)
        if self._owns_ray:
            self.ray.shutdown()


def import_ray() -> Any:
    """Ray is an optional extra: import it only when asked for, with the install line if absent."""
    try:
        import ray
    except ImportError:
        ray = None
    if not callable(getattr(ray, "init", None)):  # absent, or a stray ray/ folder on sys.path
        raise EvaluationError(
            "--backend ray needs Ray, which is not installed: pip install 'comani[ray]' "
            "(or use --backend local)"
        )
    return ray


def check_backend_options(name: str, workers: int, ray_address: str | None,
                          envs_per_worker: int = 1) -> None:
    """Refuse bad backend options before a run directory is touched."""
    if name not in BACKENDS:
        raise EvaluationError(f"unknown backend {name!r}; choose one of: {', '.join(BACKENDS)}")
    if workers < 1:
        raise EvaluationError(f"--workers must be at least 1, got {workers}")
    if ray_address is not None and name != "ray":
        raise EvaluationError("--ray-address needs --backend ray")
    if envs_per_worker > 1 and name == "ray":
        raise EvaluationError(f"--envs-per-worker {envs_per_worker} needs --backend local (a "
                              "Ray actor plays one episode per call); drop --backend ray, or "
                              "use --envs-per-worker 1")
    if name == "ray":
        import_ray()


def make_backend(name: str, config: WorkerConfig, workers: int = 1,
                 ray_address: str | None = None) -> Backend:
    check_backend_options(name, workers, ray_address, config.envs_per_worker)
    if name == "ray":
        return RayBackend(config, workers, ray_address)
    if config.envs_per_worker > 1:
        return (BatchedInProcessBackend(config) if workers == 1
                else BatchedProcessBackend(config, workers))
    return InProcessBackend(config) if workers == 1 else ProcessPoolBackend(config, workers)
