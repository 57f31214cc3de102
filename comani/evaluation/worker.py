"""One evaluation worker: builds its policy and env once, then plays episodes on request.

The same class runs in-process (``--workers 1``), in each spawned process of the local pool and
inside each Ray actor, so every backend plays an episode through exactly the same code. The env
(and its renderer) is created lazily inside the worker, never in the parent: MuJoCo/EGL contexts
do not survive pickling or forking.
"""

from __future__ import annotations

import random
import sys
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from comani.evaluation.records import REPLAYS_DIR
from comani.importing import load_target
from comani.protocol import PROPRIO_KEYS
from comani.tasks import CodeId, Suite, Task, get_task

DEFAULT_ENV_FACTORY = "comani.sim:make_env"
DEFAULT_EPISODE_FN = "comani.evaluation.rollout:run_episode"
#: Observation keys a recorded episode adds to the policy's own (frames, entity points, and the
#: camera pose that puts the points in the world frame). Points cost a depth + segmentation
#: render per step, which only recorded runs pay.
REPLAY_KEYS = frozenset({"rgb", "cam_extrinsics", "actor_points", "patient_points",
                         "target_points"})


class EvaluationError(ValueError):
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


class EpisodeWorker:
    """Holds one policy and one env, reused across all the episodes this worker plays."""

    def __init__(self, config: WorkerConfig) -> None:
        self.config = config
        self._policy: Any = None
        self._env: Any = None
        self._episode_fn: Callable[..., Any] | None = None

    def _setup(self) -> None:
        from policies.registry import make_policy

        config = self.config
        try:
            self._policy = make_policy(config.policy, checkpoint=config.checkpoint,
                                       variant=config.variant, **dict(config.policy_kwargs))
        except Exception as exc:
            raise EvaluationError(f"could not build policy {config.policy!r}: "
                                  f"{type(exc).__name__}: {exc}") from exc
        if config.record != "none":
            self._policy = _Observing(self._policy, REPLAY_KEYS)
        wants_camera = bool(frozenset(getattr(self._policy, "observation_keys", ())) - PROPRIO_KEYS)
        try:
            self._env = _callable(config.env_factory)(
                config.suite, camera=wants_camera, image_size=config.image_size,
                control=getattr(self._policy, "control", "absolute"), seed=config.seed)
        except Exception as exc:
            raise EvaluationError(f"could not build the {config.suite} environment: "
                                  f"{type(exc).__name__}: {exc}") from exc
        self._episode_fn = _callable(config.episode_fn)

    def run(self, spec: EpisodeSpec) -> dict[str, Any]:
        """Play one episode; a policy or rollout error fails the episode, never the run."""
        if self._env is None:
            self._setup()
        task = spec.task
        replay = self._replay_for(spec, task)
        seed_everything(spec.seed)
        start = time.perf_counter()
        try:
            result = self._episode_fn(
                self._env, self._policy, task, spec.init_index, switch=spec.switch,
                seed=spec.seed, max_steps=self.config.max_steps,
                recorder=replay.recorder if replay else None)
            result = result.to_dict() if hasattr(result, "to_dict") else dict(result)
        except Exception as exc:
            result = failed_result(task, exc, time.perf_counter() - start)
        wall_time = time.perf_counter() - start
        kept = replay.finish(bool(result.get("success"))) if replay else None
        return {
            "result": result,
            "wall_time": wall_time,
            "replay": str(kept.relative_to(self.config.out_dir)) if kept else None,
        }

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

    def close(self) -> None:
        """Close the env (EGL renderers complain at exit otherwise) and the policy's
        connections, if it has any (a remote policy's websocket)."""
        for resource in (self._env, self._policy):
            if resource is not None and callable(getattr(resource, "close", None)):
                resource.close()
        self._env = self._policy = None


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


def seed_everything(seed: int) -> None:
    """Seed every global RNG a policy might draw from, so any worker replays an episode alike."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(seed)


def _callable(target: Callable[..., Any] | str) -> Callable[..., Any]:
    if callable(target):
        return target
    return load_target(target)
