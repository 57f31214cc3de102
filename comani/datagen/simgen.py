"""MimicGen on the CoMani simulator: fresh scenes, source recording, attempts, observation replay.

One :class:`MimicGenFactory` lives in each worker process and owns one env. For a slot it:

1. loads (or records, once per task, shared by all workers through a file lock) the task's
   source demos: scripted-expert episodes on *source* scenes, or demos from ``--source PATH``;
2. draws a fresh initial scene from the *generation* seed stream (never an evaluation scene);
3. runs a MimicGen attempt (:func:`comani.datagen.mimicgen.run_attempt`) with proprioception
   only, recording the MuJoCo state before every action and the world state after it;
4. judges the attempt with the ACSR checker; on success, replays the recorded states to compute
   the requested observations (entity points, images), so the expensive perception is paid only
   for demos that are kept.

Executed actions are rounded to float32 before they are stepped: the dataset stores float32
actions, and replaying exactly what was executed is what makes ``comani dataset verify`` exact.
"""

from __future__ import annotations

import fcntl
import time
from collections import Counter
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from comani.datagen.generate import Slot, SlotResult
from comani.datagen.hdf5 import (
    OBJECT_NAMES,
    OPTIONAL_OBS,
    REQUIRED_OBS,
    Dataset,
    DatasetError,
    DatasetWriter,
    Demo,
    demo_meta,
    progress_labels,
)
from comani.datagen.mimicgen import (
    GenerationConfig,
    MotionLimits,
    NoiseConfig,
    Segment,
    Selection,
    SourceDemo,
    detect_boundaries,
    run_attempt,
    segments_from_boundaries,
)
from comani.datagen.observations import perceive_states
from comani.datagen.poses import make_pose
from comani.sim.rotations import quat_to_matrix
from comani.sim.state import WorldState
from comani.tasks import Entity, Suite, Task

#: Observation keys computed by perception (on top of proprioception) for every demo.
POINT_KEYS = ("actor_points", "patient_points", "target_points", "cam_extrinsics")
#: Proprioceptive keys a demo stores (``object_names`` orders ``object_poses``'s rows).
REQUIRED_OBS_KEYS = ("eef_pos", "eef_quat", "gripper_opening", "joint_pos", "object_poses",
                     "object_names", "knob_angle")
#: Seed streams: evaluation scenes are drawn by ``comani scenes`` from small seeds (0 by
#: default); scene seeds here are hashed from these stream ids, so they never coincide.
GENERATION_STREAM = 7_000_001
SOURCE_STREAM = 7_000_002


def env_suite(suite: Suite) -> Suite:
    """The scene a suite's demos are made in: Seq trains on CoMani-Mod subtasks."""
    return Suite.MOD if suite is Suite.SEQ else suite


def env_args(suite: Suite, image_size: int, perception: str | None = None,
             points_every: int = 1) -> dict[str, Any]:
    """robomimic's ``env_args``: enough to rebuild the env with ``comani.sim.make_env``, and
    the perception that made the points (its version marks datasets of an older perception;
    its ``spec`` the ``--perception`` setting, which the evaluator then perceives with)."""
    return {"env_name": f"CoMani-{suite.value}", "type": 1,
            "env_kwargs": {"suite": env_suite(suite).value, "control": "absolute",
                           "image_size": int(image_size), "camera": False},
            "perception": perception_provenance(perception, points_every)}


def perception_provenance(perception: str | None = None, points_every: int = 1
                          ) -> dict[str, Any]:
    """How the dataset's points were perceived (``perception``: a ``--perception`` spec, the
    default when None); datasets without it predate perception v2 (shoulder camera only,
    per-step sampling with replacement) and are superseded. ``perceived_every`` (present only
    when above 1: ``comani generate --points-every K``) says the points were perceived at every
    K-th step and carried with their objects in between, so they are not all the evaluator's."""
    from comani.sim.perception import (
        DEFAULT_VIEWS,
        MIN_VISIBLE_PIXELS,
        PERCEPTION_VERSION,
        POLICY_CALL_STRIDE,
    )
    from comani.sim.perception_spec import parse_perception

    spec = parse_perception(perception)
    return {"version": PERCEPTION_VERSION, "spec": spec.name,
            "views": list(spec.views or DEFAULT_VIEWS),
            "min_visible_pixels": MIN_VISIBLE_PIXELS, "cadence_stride": POLICY_CALL_STRIDE,
            **({"perceived_every": int(points_every)} if int(points_every) > 1 else {})}


@dataclass
class Timer:
    """Seconds by phase, wall clock and process CPU (``<phase>_cpu``: all threads, renderer
    included), so the benchmark can say where the time goes on a shared machine."""

    seconds: dict[str, float] = field(default_factory=dict)

    @contextmanager
    def phase(self, name: str):
        wall, cpu = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            for key, value in ((name, time.perf_counter() - wall),
                               (f"{name}_cpu", time.process_time() - cpu)):
                self.seconds[key] = self.seconds.get(key, 0.0) + value


# ------------------------------------------------------------------------------------------
# Scenes
# ------------------------------------------------------------------------------------------


def scene_seed(stream: int, *parts: int) -> int:
    """A 63-bit seed for one scene draw, from a stream and the draw's coordinates."""
    return int(np.random.SeedSequence([stream, *parts]).generate_state(1, np.uint64)[0]) >> 1


def sample_fresh_scene(env: Any, seed: int) -> Any:
    """Put ``env`` into a new valid initial scene drawn with ``seed``; returns the SceneState.

    This is the sampler and validation of ``comani scenes`` (settled, at rest, no overlaps, free
    lanes, no goal already true), run with a seed from the generation or source stream instead
    of the evaluation seed, so no generated demo starts from an evaluation state.
    """
    from comani.sim.scene_generation import generate_scene_set

    (state,) = generate_scene_set(env, count=1, seed=seed).states
    env.apply_placements(state.placements(), state.knob_angle)
    return state


def _pose7(pose: Any) -> np.ndarray:
    return np.concatenate([pose.pos, pose.quat])


# ------------------------------------------------------------------------------------------
# The env seen by an attempt
# ------------------------------------------------------------------------------------------


class EnvScene:
    """Adapter from the CoMani env to :class:`comani.datagen.mimicgen.Scene`, recording."""

    def __init__(self, env: Any, timer: Timer) -> None:
        self.env = env
        self.timer = timer
        self.states: list[np.ndarray] = [env.get_state()]
        self.trajectory: list[WorldState] = [env.world_state()]
        self.actions: list[np.ndarray] = []
        self.last_gripper = -1.0

    def entity_poses(self) -> dict[Entity, np.ndarray]:
        return {e: _pose7(p) for e, p in self.trajectory[-1].poses.items()}

    def tcp(self) -> tuple[np.ndarray, float]:
        eef = self.trajectory[-1].eef
        return make_pose(eef.pos, quat_to_matrix(eef.quat)), self.last_gripper

    def step(self, action: np.ndarray) -> bool:
        action = np.asarray(action, dtype=np.float32).astype(np.float64)
        with self.timer.phase("physics"):
            _, info = self.env.step(action)
        self.actions.append(action)
        self.last_gripper = float(action[6])
        world: WorldState = info["world"]
        self.trajectory.append(world)
        if not np.all(np.isfinite(world.eef.pos)):
            return True
        self.states.append(self.env.get_state())
        return False


# ------------------------------------------------------------------------------------------
# Sources
# ------------------------------------------------------------------------------------------


def source_from_recording(name: str, task: Task, actions: np.ndarray,
                          trajectory: Sequence[WorldState],
                          segments: Sequence[Segment] | None = None) -> SourceDemo:
    """A SourceDemo from executed actions and the world states (``trajectory[t]`` is the state
    *before* action ``t``); segments are detected from the signals when not given."""
    (subtask,) = task.subtasks
    n = len(actions)
    poses = {e: np.stack([_pose7(w.poses[e]) for w in trajectory[:n]])
             for e in trajectory[0].poses if e.value in OBJECT_NAMES}
    if segments is None:
        contact = next((t for t, w in enumerate(trajectory[:n])
                        if w.touching("gripper", subtask.patient)), None)
        boundaries = detect_boundaries(subtask, np.asarray(actions)[:, 6], contact)
        segments = segments_from_boundaries(subtask, boundaries, n)
    return SourceDemo(name, np.asarray(actions, dtype=float), poses, tuple(segments))


def source_from_demo(demo: Demo, task: Task) -> SourceDemo:
    """A SourceDemo from a stored demo (generated, recorded, or teleoperated in this layout)."""
    (subtask,) = task.subtasks
    object_poses = np.asarray(demo.obs["object_poses"], dtype=float)
    poses = {Entity(name): object_poses[:, i] for i, name in enumerate(OBJECT_NAMES)}
    stored = demo.meta.get("mimicgen", {}).get("segments")
    if stored:
        segments = tuple(Segment.from_dict(s) for s in stored)
    else:
        boundaries = detect_boundaries(subtask, demo.actions[:, 6])
        segments = segments_from_boundaries(subtask, boundaries, demo.num_samples)
    return SourceDemo(demo.name or "source", np.asarray(demo.actions, dtype=float), poses,
                      segments)


@contextmanager
def file_lock(path: Path):
    """An exclusive lock across worker processes (the first records, the others wait)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


class MimicGenFactory:
    """Generates one slot's demo per call (see the module docstring)."""

    def __init__(self, suite: str, parts: str, obs_keys: Sequence[str] = (),
                 source_path: str | None = None, num_sources: int = 10,
                 config: dict[str, Any] | None = None, image_size: int = 128,
                 points_every: int = 1, env_factory: Callable[..., Any] | None = None,
                 perception: str | None = None) -> None:
        from comani.sim.env import make_env
        from comani.sim.perception import perception_from_spec
        from comani.sim.perception_spec import parse_perception

        self.suite = Suite.parse(suite)
        self.parts = Path(parts)
        self.optional_obs = tuple(k for k in obs_keys if k in OPTIONAL_OBS)
        self.source_path = Path(source_path) if source_path else None
        self.num_sources = int(num_sources)
        self.config = config_from_dict(config or {})
        self.image_size = int(image_size)
        self.points_every = max(1, int(points_every))
        self.timer = Timer()
        self.env = (env_factory or make_env)(env_suite(self.suite),
                                             image_size=image_size, control="absolute", seed=0)
        spec = parse_perception(perception)
        self.perception = spec.name  # what env_args records, so the evaluator perceives alike
        if not spec.is_default:
            self.env.set_perception(perception_from_spec(spec))
        self.env.set_observation_keys(())
        self._sources: dict[str, list[SourceDemo]] = {}
        self._model_xml: str | None = None

    def close(self) -> None:
        self.env.close()

    def env_args(self) -> dict[str, Any]:
        """The ``env_args`` every file this factory writes carries."""
        return env_args(self.suite, self.image_size, self.perception, self.points_every)

    # ---------------------------------------------------------------- sources
    def sources(self, task: Task) -> list[SourceDemo]:
        """The task's sources that share the most common segment structure.

        An expert that re-grasped, or swept in two legs, has more segments than the rest; the
        segment-wise transform needs one structure, so the minority is set aside.
        """
        if task.label not in self._sources:
            loaded = self._load_sources(task)
            shapes = Counter(_structure(s) for s in loaded)
            common = shapes.most_common(1)[0][0]
            self._sources[task.label] = [s for s in loaded if _structure(s) == common]
        return self._sources[task.label]

    def _load_sources(self, task: Task) -> list[SourceDemo]:
        if self.source_path is not None:
            with Dataset(self.source_path) as ds:
                names = [n for n in ds.names if _same_task(ds.demo_meta(n), task)]
                demos = [ds.demo(n, ["object_poses"]) for n in names]
            if not demos:
                raise DatasetError(f"{self.source_path} has no demos of {task.label} "
                                   f"(code:{task.code_id.value}); record some, or drop --source "
                                   "to use the scripted experts")
            return [source_from_demo(d, task) for d in demos]
        path = self.parts / "sources" / f"{task.label}.hdf5"
        with file_lock(path.with_suffix(".lock")):
            if not path.exists():
                self._record_sources(task, path)
        with Dataset(path) as ds:
            return [source_from_demo(d, task) for d in ds.demos(["object_poses"])]

    def _record_sources(self, task: Task, path: Path) -> None:
        """Scripted-expert episodes on source scenes, written in the dataset layout."""
        from comani.datagen.source_demos import run_expert

        with DatasetWriter(path, env_args=self.env_args(),
                           suite=task.suite.value, scene_set_version="sources") as writer:
            kept, tries = 0, 0
            while kept < self.num_sources:
                tries += 1
                if tries > 5 * self.num_sources:
                    raise RuntimeError(
                        f"the scripted expert succeeded on only {kept} of {tries - 1} source "
                        f"scenes of {task.label}; fix the expert or pass --source PATH")
                seed = scene_seed(SOURCE_STREAM, list(Suite).index(task.suite),
                                  task.paper_index.value, tries)
                sample_fresh_scene(self.env, seed)
                episode = run_expert(self.env, task)
                if not episode.success:
                    continue
                source = source_from_recording(f"expert_{kept}", task, episode.actions,
                                               episode.trajectory, episode.segments)
                demo = self._demo(task, episode.states, episode.actions, episode.trajectory,
                                  source.segments, [f"expert_{kept}"], seed=seed,
                                  observe=False)
                writer.add(demo)
                kept += 1

    # ---------------------------------------------------------------- generation
    def generate(self, slot: Slot, seed: int, max_attempts: int,
                 on_attempt: Callable[[bool], None]) -> SlotResult:
        task = slot.task
        timer = Timer()
        started = time.perf_counter()
        failures: dict[str, int] = {}
        with timer.phase("sources"):
            sources = self.sources(task)
        (subtask,) = task.subtasks
        from comani.checkers import judge

        for attempt in range(max_attempts):
            rng = np.random.default_rng([GENERATION_STREAM, seed, attempt])
            attempt_scene = scene_seed(GENERATION_STREAM, seed, attempt)
            with timer.phase("scene"):
                sample_fresh_scene(self.env, attempt_scene)
                self.env.set_subtask(subtask)
            scene = EnvScene(self.env, timer)
            plan = run_attempt(sources, scene, self.config, rng)
            with timer.phase("checker"):
                verdict = judge(subtask, scene.trajectory, self.env.geometry)
            ok = verdict.success and not plan.truncated
            on_attempt(ok)
            if not ok:
                reason = "step budget" if plan.truncated else _short_reason(verdict)
                failures[reason] = failures.get(reason, 0) + 1
                continue
            segments = _generated_segments(sources[0].segments, plan.boundaries,
                                           plan.blend_steps, len(scene.actions))
            demo = self._demo(task, scene.states, np.asarray(scene.actions), scene.trajectory,
                              segments, plan.source_names, seed=attempt_scene, timer=timer)
            return SlotResult(demo, attempt + 1, time.perf_counter() - started,
                              self.env_args(), timer.seconds, failures)
        return SlotResult(None, max_attempts, time.perf_counter() - started,
                          self.env_args(), timer.seconds, failures)

    def _demo(self, task: Task, states: Sequence[np.ndarray], actions: np.ndarray,
              trajectory: Sequence[WorldState], segments: Sequence[Segment],
              source_names: Sequence[str], seed: int, timer: Timer | None = None,
              observe: bool = True) -> Demo:
        n = len(actions)
        self.timer = timer or Timer()
        obs = self.replay_observations(states[:n], observe, perception_seed=seed)
        if self._model_xml is None:
            self._model_xml = self.env.model_xml()
        # init_index -1: not an evaluation scene; ``seed`` redraws it with
        # comani.sim.scene_generation.generate_scene_set(env, count=1, seed=seed)
        meta = demo_meta(task, init_index=-1, source_demo=",".join(source_names),
                         subtask_boundaries=[0], seed=seed,
                         generation_suite=self.suite.value,
                         scene_stream="generation" if observe else "source",
                         mimicgen={"segments": [s.to_dict() for s in segments],
                                   "sources": list(source_names),
                                   "config": self.config.to_dict()})
        return Demo(actions=np.asarray(actions, dtype=np.float32), states=np.stack(states[:n]),
                    obs=obs, meta=meta, model_file=self._model_xml)

    def replay_observations(self, states: Sequence[np.ndarray], points: bool = True,
                            perception_seed: Sequence[int] | int = 0) -> dict[str, np.ndarray]:
        """Observations at each recorded state (restored with ``set_state``).

        Entity points are perceived exactly as the evaluator perceives them (its cadence, its
        per-step draws: :func:`comani.datagen.observations.perceive_states`); ``points_every``
        K > 1 perceives every K-th step only and carries the points rigidly in between, which
        trades that fidelity for speed.
        """
        keys = (*POINT_KEYS, *self.optional_obs) if points else ()
        with self.timer.phase("points" if points else "observation"):
            obs = perceive_states(self.env, states, (*REQUIRED_OBS_KEYS, *keys),
                                  perception_seed=perception_seed,
                                  perceive_every=self.points_every)
        obs = scene_object_rows(obs)
        n = len(states)
        out = {k: v for k, v in obs.items() if k in REQUIRED_OBS or k in self.optional_obs}
        for key, shape in REQUIRED_OBS.items():  # a source without perception: zeros
            if key not in out and key != "progress":
                out[key] = np.zeros((n, *shape), dtype=np.float32)
        out["progress"] = progress_labels(n)
        return out


def scene_object_rows(obs: dict[str, Any]) -> dict[str, Any]:
    """``object_poses`` reduced to the six scene objects in the dataset's row order (one
    observation, or a stack of them with ``object_names`` per frame)."""
    if "object_names" in obs:
        names = [str(n) for n in np.asarray(obs["object_names"]).reshape(
            -1, np.shape(obs["object_poses"])[-2])[0]]
        rows = [names.index(n) for n in OBJECT_NAMES]
        obs["object_poses"] = np.asarray(obs["object_poses"])[..., rows, :]
    return obs


def _structure(source: SourceDemo) -> tuple[Entity | None, ...]:
    return tuple(seg.reference for seg in source.segments)


def _generated_segments(template: Sequence[Segment], boundaries: Sequence[int],
                        blends: Sequence[int], length: int) -> list[Segment]:
    """The new demo's own segments (same references, its own boundaries): it can be a source."""
    starts, ends = [0, *boundaries], [*boundaries, length]
    return [Segment(a, b, s.reference, s.frame, s.origin if blend else None,
                    min(blend, b - a) if blend else 0)
            for s, a, b, blend in zip(template, starts, ends, blends, strict=True) if b > a]


def _short_reason(verdict: Any) -> str:
    if not verdict.goal.ok:
        return "goal not met"
    return "wrong action"


def _same_task(meta: dict[str, Any], task: Task) -> bool:
    return (meta.get("suite"), meta.get("paper_index")) == (task.suite.value,
                                                            task.paper_index.value)


def config_from_dict(data: dict[str, Any]) -> GenerationConfig:
    """A GenerationConfig from its ``to_dict`` form (missing keys keep their defaults)."""
    base = GenerationConfig()
    return GenerationConfig(
        selection=Selection(data.get("selection", base.selection.value)),
        top_k=int(data.get("top_k", base.top_k)),
        boundary_offset=tuple(data.get("boundary_offset", base.boundary_offset)),
        noise=NoiseConfig(**data.get("noise", {})),
        limits=MotionLimits(**data.get("limits", {})),
        max_steps=int(data.get("max_steps", base.max_steps)),
    )

