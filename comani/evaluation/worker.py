"""One evaluation worker: builds its policy and env once, then plays episodes on request.

The same class runs in-process (``--workers 1``), in each spawned process of the local pool and
inside each Ray actor, so every backend plays an episode through exactly the same code. The env
(and its renderer) is created lazily inside the worker, never in the parent: MuJoCo/EGL contexts
do not survive pickling or forking. With ``--envs-per-worker N`` a batched worker
(comani.evaluation.batch) holds N of these, one per env, and plays their episodes through
:meth:`EpisodeWorker.play`, the stepwise form of :meth:`EpisodeWorker.run`.
"""

from __future__ import annotations

import errno
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from comani.errors import CoManiError
from comani.evaluation.errors import InfrastructureError, PolicyTimeoutError
from comani.evaluation.records import ERROR_STATUS, REPLAYS_DIR, DiskFullError, sha256_of
from comani.evaluation.seeding import seed_everything
from comani.evaluation.stepwise import Stepwise, is_stepwise, plain, relay
from comani.importing import load_target
from comani.protocol import STATE_KEYS, Policy, declarations
from comani.tasks import CodeId, Suite, Task, get_task

DEFAULT_ENV_FACTORY = "comani.sim:make_env"
DEFAULT_EPISODE_FN = "comani.evaluation.rollout:run_episode"
#: The same loop written stepwise, which ``--envs-per-worker`` > 1 needs (comani.evaluation.batch).
DEFAULT_STEPWISE_EPISODE_FN = "comani.evaluation.rollout:play_episode"
#: Observation keys a recorded episode adds to the policy's own (frames, entity points, and the
#: camera pose that puts the points in the world frame). Points cost a depth + segmentation
#: render per step, which only recorded runs pay.
REPLAY_KEYS = frozenset({"rgb", "cam_extrinsics", "actor_points", "patient_points",
                         "target_points"})


class EvaluationError(CoManiError, ValueError):
    """The run cannot go on (bad options, a policy or env that cannot be built)."""


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode to play: plain values only, so it pickles to any worker."""

    suite: str
    paper_index: int
    code_id: int
    init_index: int
    switch: str
    seed: int

    @property
    def task(self) -> Task:
        return get_task(self.suite, CodeId(Suite.parse(self.suite), self.code_id))


@dataclass(frozen=True)
class WorkerConfig:
    """How a worker builds its policy and env (sent to each worker process or actor)."""

    policy: str
    suite: str
    out_dir: str
    checkpoint: str | None = None
    #: The checkpoint's content hash when the run began (its records name it): a policy built
    #: later (a worker's first episode, a rebuild after a timeout) must load the same weights.
    checkpoint_sha256: str | None = None
    variant: str | None = None
    policy_kwargs: Mapping[str, Any] = field(default_factory=dict)
    record: str = "none"
    max_steps: int | None = None
    seed: int = 0
    image_size: int = 128
    #: ``make_env``-compatible callable or ``"module:function"``; tests inject fakes here.
    env_factory: Callable[..., Any] | str = DEFAULT_ENV_FACTORY
    #: ``run_episode``-compatible callable or ``"module:function"``.
    episode_fn: Callable[..., Any] | str = DEFAULT_EPISODE_FN
    #: Seconds a single ``reset``/``infer`` may take before the episode ends as an error.
    policy_timeout_s: float | None = None
    #: ``--perception`` spec; the default leaves the env's own perception (and the episode
    #: function's signature) alone.
    perception: str = "oracle"
    #: The policy's ``point_mode`` (its factory's declaration, in the run's identity); only
    #: "track" is passed to the episode function, so fakes without the argument keep working.
    point_mode: str = "sample"
    #: The privileged keys the policy's factory declared (in the run's identity); the built
    #: policy must declare the same, or the run's mark would not say what it was handed.
    privileged: tuple[str, ...] = ()
    #: Build and run the policy in a process of its own (``--isolate``, decided by the request):
    #: it then cannot reach the simulator, the checkers or the records (isolation.py).
    isolated: bool = False
    #: ``--envs-per-worker``: environments one worker steps, asking the policy once per batch
    #: (comani.evaluation.batch); 1 is the plain :class:`EpisodeWorker`.
    envs_per_worker: int = 1


def build_policy(config: WorkerConfig) -> Any:
    """The policy ``config`` names, built and checked (in a child process when isolated); a
    policy that cannot be built, or is no policy, is an :class:`EvaluationError`."""
    from comani.policy_registry import make_policy

    if config.checkpoint is not None and config.checkpoint_sha256 is not None:
        now = sha256_of(config.checkpoint)
        if now != config.checkpoint_sha256:
            raise EvaluationError(
                f"checkpoint {config.checkpoint} changed during the run (sha256 "
                f"{config.checkpoint_sha256[:12]} when it began, {str(now)[:12]} now): the "
                "records name the first weights; restore them, or evaluate the new ones into "
                "another --out")
    try:
        if config.isolated:
            from comani.evaluation.isolation import start_isolated_policy

            policy = start_isolated_policy(config.policy, checkpoint=config.checkpoint,
                                           variant=config.variant,
                                           policy_kwargs=config.policy_kwargs)
        else:
            policy = make_policy(config.policy, checkpoint=config.checkpoint,
                                 variant=config.variant, **dict(config.policy_kwargs))
    except (Exception, SystemExit) as exc:
        raise EvaluationError(f"could not build policy {config.policy!r}: "
                              f"{type(exc).__name__}: {exc}") from None
    if not isinstance(policy, Policy):
        raise EvaluationError(
            f"policy {config.policy!r} built a {type(policy).__name__}, which is not a "
            "policy: it needs observation_keys, reset(instruction, graph) and infer(obs)")
    built = declarations(policy)
    if built.point_mode != config.point_mode:
        raise EvaluationError(f"policy {config.policy!r} declares point_mode {built.point_mode!r} "
                              f"but its factory {config.point_mode!r}; declare the same "
                              "on both (comani.protocol)")
    if built.privileged != tuple(config.privileged):
        raise EvaluationError(
            f"policy {config.policy!r} lists privileged observation keys "
            f"{list(built.privileged)} but its factory {list(config.privileged)}; give the "
            "factory the same observation_keys attribute (comani.protocol)")
    return policy


@dataclass
class _Started:
    """An episode under way in a worker: what its outcome is assembled from."""

    spec: EpisodeSpec
    task: Task
    replay: Any
    start: float


class EpisodeWorker:
    """Holds one policy and one env, reused across all the episodes this worker plays.

    ``policy_source`` (default: build the policy ``config`` names) gives the policy whenever one
    is needed, at the start and again after a hung call abandoned the previous one; a batched
    worker hands each of its envs a view of one shared batched policy this way.
    """

    def __init__(self, config: WorkerConfig,
                 policy_source: Callable[[], Any] | None = None) -> None:
        self.config = config
        self._policy_source = policy_source
        self._policy: GuardedPolicy | None = None
        self._player: Any = None  # the guarded policy, observing extra keys when recording
        self._env: Any = None
        self._episode_fn: Callable[..., Any] | None = None
        self._play_fn: Callable[..., Any] | None = None  # the same, when written stepwise

    @property
    def has_policy(self) -> bool:
        """False after a hung call made this worker abandon its policy (until the next setup)."""
        return self._policy is not None

    @property
    def player(self) -> Any:
        """The policy as episodes see it: guarded (timeouts, faults), observing replay keys."""
        self.setup()
        return self._player

    def note_fault(self, fault: BaseException | None) -> None:
        """A call made for this worker's episode elsewhere (a batch) failed with the policy's
        own ``fault``: the episode fails rather than being counted an error."""
        assert self._policy is not None
        self._policy.last_fault = fault

    def setup(self) -> None:
        """Build the policy and the env now: a bad option fails here, before any episode."""
        if self._policy is None:
            self._build_policy()
        if self._env is None:
            self._build_env()

    def _build_policy(self) -> None:
        config = self.config
        policy = self._policy_source() if self._policy_source else build_policy(config)
        self._policy = GuardedPolicy(policy, config.policy_timeout_s)
        self._player = (_Observing(self._policy, REPLAY_KEYS) if config.record != "none"
                        else self._policy)

    def _build_env(self) -> None:
        config = self.config
        keys = frozenset(getattr(self._player, "observation_keys", ()))
        try:
            # which observations each step carries is the rollout's to decide (run_episode)
            self._env = resolve_callable(config.env_factory)(
                config.suite, image_size=config.image_size,
                control=getattr(self._player, "control", "absolute"), seed=config.seed)
        except Exception as exc:
            raise EvaluationError(f"could not build the {config.suite} environment: "
                                  f"{type(exc).__name__}: {exc}") from None
        try:  # a misspelt key would otherwise be silently absent from every observation
            self._env.set_observation_keys(keys | STATE_KEYS)
        except ValueError as exc:
            raise EvaluationError(f"policy {config.policy!r} asks for observations the env "
                                  f"cannot give: {exc}") from None
        episode_fn = resolve_callable(config.episode_fn)
        self._episode_fn = plain(episode_fn)
        self._play_fn = episode_fn if is_stepwise(episode_fn) else None

    def run(self, spec: EpisodeSpec) -> dict[str, Any]:
        """Play one episode. A policy fault fails the episode (a result); anything that keeps
        it from being evaluated makes an error outcome, which a rerun plays again."""
        started = self._begin(spec)
        assert self._policy is not None and self._episode_fn is not None
        try:
            if self.config.isolated:  # the child's RNGs and set_seed, as ours are seeded here
                self._policy.call("set_seed", self._policy.seed_process, spec.seed)
            result = _as_dict(self._episode_fn(self._env, self._player, started.task,
                                               spec.init_index, **self._episode_kwargs(started)))
        except Exception as exc:
            return self._finish(started, None, exc)
        return self._finish(started, result, None)

    def play(self, spec: EpisodeSpec) -> Stepwise[dict[str, Any]]:
        """:meth:`run`, stepwise: the episode's ``infer`` calls are yielded to the caller (a
        batched worker, which answers those of all its envs at once), its other calls are
        answered by this worker's policy. Needs a stepwise episode function, in-process."""
        started = self._begin(spec)
        assert self._play_fn is not None and not self.config.isolated
        try:
            episode = self._play_fn(self._env, self._player, started.task, spec.init_index,
                                    **self._episode_kwargs(started))
            result = _as_dict((yield from relay(episode, self._player)))
        except Exception as exc:
            return self._finish(started, None, exc)
        return self._finish(started, result, None)

    def _begin(self, spec: EpisodeSpec) -> _Started:
        """Set up for ``spec``: its replay, the global RNGs seeded, the fault memory cleared."""
        self.setup()
        assert self._policy is not None
        task = spec.task
        replay = self._replay_for(spec, task)
        seed_everything(spec.seed)
        self._policy.last_fault = None
        return _Started(spec, task, replay, time.perf_counter())

    def _episode_kwargs(self, started: _Started) -> dict[str, Any]:
        """The episode function's keywords (only the settings it must know are passed)."""
        config, spec = self.config, started.spec
        return dict(switch=spec.switch, seed=spec.seed, max_steps=config.max_steps,
                    recorder=started.replay.recorder if started.replay else None,
                    **({} if config.perception == "oracle"
                       else {"perception": config.perception}),
                    **({} if config.point_mode == "sample"
                       else {"point_mode": config.point_mode}))

    def _finish(self, started: _Started, result: dict[str, Any] | None,
                exc: Exception | None) -> dict[str, Any]:
        """The outcome of an episode that returned ``result`` or raised ``exc`` (call it in the
        ``except`` block, where ``exc`` still has its traceback)."""
        assert self._policy is not None
        error: str | None = None
        failure: BaseException | None = None
        if exc is not None:
            if self._policy.is_fault(exc):  # the policy's own: a failed episode, a result
                result = failed_result(started.task, exc, time.perf_counter() - started.start)
            elif isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
                raise DiskFullError(f"no space left on {self.config.out_dir} ({exc}); the "
                                    "episodes recorded before are kept, free some space and "
                                    "rerun the same command to resume") from None
            else:
                what = ("could not be evaluated" if isinstance(exc, InfrastructureError)
                        else "the simulator or renderer raised")
                result, error, failure = None, _reason(what, exc), exc
        # a hung call may still change the policy, a lost process serves no more: a fresh one
        if self._policy.timed_out or (self.config.isolated and self._policy.process_lost):
            self._close_policy()
        wall_time = time.perf_counter() - started.start
        replay = started.replay
        kept = replay.finish(bool(result and result.get("success"))) if replay else None
        outcome = {
            "result": result,
            "wall_time": wall_time,
            "replay": str(kept.relative_to(self.config.out_dir)) if kept else None,
        }
        if self.config.isolated:
            outcome["policy_isolated"] = True
        if failure is not None:
            outcome.update(status=ERROR_STATUS, error=error, error_type=type(failure).__name__)
        return outcome

    def _replay_for(self, spec: EpisodeSpec, task: Task) -> Any:
        if self.config.record == "none":
            return None
        from comani.replay import EpisodeReplay, GoalPredicates, replay_name

        path = Path(self.config.out_dir, REPLAYS_DIR,
                    replay_name(spec.suite, spec.paper_index, spec.init_index, spec.switch))
        title = (f"# {task.suite.title} task {task.paper_index.value} "
                 f"(code:{task.code_id.value}), init {spec.init_index}, {spec.switch.upper()}\n\n"
                 f"{task.instruction}\n\npolicy: {self.config.policy}")
        geometry = getattr(self._env, "geometry", None)
        return EpisodeReplay(path, keep=self.config.record, title=title,
                             predicates=GoalPredicates(task, geometry) if geometry else None,
                             absolute_actions=getattr(self._policy, "control", "absolute")
                             == "absolute")

    def _close_policy(self) -> None:
        if self._policy is not None:
            self._policy.close()
        self._policy = self._player = None

    def drop_policy(self) -> None:
        """Let go of the policy (a batched worker gave up its shared one); the next episode
        gets a fresh one from the policy source."""
        self._close_policy()

    def close(self) -> None:
        """Close the env (EGL renderers complain at exit otherwise) and the policy's
        connections, if it has any (a remote policy's websocket)."""
        if self._env is not None and callable(getattr(self._env, "close", None)):
            self._env.close()
        self._env = None
        self._close_policy()


class PolicyFault(RuntimeError):
    """A policy call ended the interpreter's way (``SystemExit``): a fault of the policy."""


class GuardedPolicy:
    """The policy, with each call timed (``--policy-timeout``) and its faults remembered.

    Remembering the exception a call raised is what tells a policy's own fault (an episode
    failure) from an error of the simulator, the renderer or the connection when an exception
    escapes the rollout.
    """

    def __init__(self, policy: Any, timeout_s: float | None) -> None:
        self._policy = policy
        self.timeout_s = timeout_s
        self.observation_keys = frozenset(getattr(policy, "observation_keys", ()))
        self.last_fault: BaseException | None = None
        self.timed_out = False

    def reset(self, instruction: str, graph: Any) -> None:
        self.call("reset", self._policy.reset, instruction, graph)

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        return self.call("infer", self._policy.infer, obs)

    def is_fault(self, exc: BaseException) -> bool:
        fault = self.last_fault
        return fault is not None and fault in (exc, exc.__cause__, exc.__context__)

    def call(self, name: str, method: Callable[..., Any], *args: Any) -> Any:
        """``method(*args)``, timed and with its faults remembered as ``policy.<name>``'s."""
        try:
            if self.timeout_s is None:
                return method(*args)
            return self._call_with_timeout(name, method, *args)
        except InfrastructureError:
            raise
        except SystemExit as exc:
            self.last_fault = PolicyFault(f"policy.{name} called sys.exit({exc.code!r})")
            raise self.last_fault from None
        except Exception as exc:
            self.last_fault = exc
            raise

    def _call_with_timeout(self, name: str, method: Callable[..., Any], *args: Any) -> Any:
        """Run the call on a daemon thread: a hung policy cannot be stopped, only left behind."""
        box: dict[str, Any] = {}
        done = threading.Event()

        def target() -> None:
            try:
                box["value"] = method(*args)
            except BaseException as exc:  # handed to the caller's thread below
                box["error"] = exc
            finally:
                done.set()

        threading.Thread(target=target, daemon=True, name=f"comani-policy-{name}").start()
        if not done.wait(self.timeout_s):
            self.timed_out = True
            raise PolicyTimeoutError(f"policy.{name} took longer than {self.timeout_s:g} s "
                                     "(--policy-timeout)")
        if "error" in box:
            raise box["error"]
        return box["value"]

    def close(self) -> None:
        if callable(getattr(self._policy, "close", None)):
            self._policy.close()

    def __getattr__(self, name: str) -> Any:  # control, set_seed, ... of the wrapped policy
        value = getattr(self._policy, name)
        if name == "set_seed" and callable(value):
            return lambda seed: self.call("set_seed", value, seed)
        return value


def _reason(what: str, exc: BaseException) -> str:
    where = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
    at = f" (at {Path(where.filename).name}:{where.lineno})" if where else ""
    return f"{what}: {type(exc).__name__}: {exc}{at}"


class _Observing:
    """The policy, asking for extra observation keys: replays need the camera frame (and the
    camera pose, to put entity points in the world frame) even when the policy does not."""

    def __init__(self, policy: Any, extra_keys: frozenset[str]) -> None:
        self._policy = policy
        self.observation_keys = frozenset(getattr(policy, "observation_keys", ())) | extra_keys

    def reset(self, instruction: str, graph: Any) -> None:
        self._policy.reset(instruction, graph)

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        return self._policy.infer(obs)

    def __getattr__(self, name: str) -> Any:  # set_seed, control, ... of the wrapped policy
        return getattr(self._policy, name)


def failed_result(task: Task, exc: BaseException, wall_time: float) -> dict[str, Any]:
    """An EpisodeResult-shaped dict for an episode whose rollout raised."""
    where = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
    at = f" (at {Path(where.filename).name}:{where.lineno})" if where else ""
    reason = f"{type(exc).__name__}: {exc}{at}"
    return {
        "success": False,
        "acsr": False,
        "subtasks": [{"completed_step": None, "goal_at_end": False, "reason": reason}
                     for _ in task.subtasks],
        "switch_events": [],
        "steps": 0,
        "wall_time": wall_time,
        "error": reason,
    }


def _as_dict(result: Any) -> dict[str, Any]:
    """An episode function's result as a record holds it (``EpisodeResult.to_dict``)."""
    return result.to_dict() if hasattr(result, "to_dict") else dict(result)


def resolve_callable(target: Callable[..., Any] | str) -> Callable[..., Any]:
    """An env factory or episode function given as a callable or as ``"module:function"``."""
    if callable(target):
        return target
    return load_target(target)
