"""Observations of stored states: the dataset perception cadence, and ``comani dataset add-obs``.

:func:`perceive_states` is how every dataset gets its entity points: **as the evaluator perceives
them**. The evaluator perceives once per policy call (every ``POLICY_CALL_STRIDE`` steps) and the
tracked points of a hidden entity depend on which earlier frames were perceived, so frame ``t`` is
perceived with the tracker state of the frames ``t - stride, t - 2 stride, ...`` only (one tracker
per phase ``t mod stride``), and with the per-step random draws of step ``t``. A training window
(frames ``t, t - stride, ...``: GraphPoint's ``obs_stride``) is then exactly what an evaluator
calling at those frames would have seen; the evaluator's own calls are phase 0.

``add-obs`` renders extra observations for demos that were stored without them, and with
``point_mode="track"`` (``--point-mode track``) re-perceives the entity points as tracks: the
same surface points on each entity all episode (``comani.sim.perception`` ``mode="track"``), at
the same cadence, as the evaluator gives a policy that declares ``point_mode = "track"`` (Point
Policy). The copy records the mode in ``env_args["perception"]["point_mode"]``
(:func:`dataset_point_mode`), which such a policy's trainer checks.

Images and scene point clouds dominate a dataset's size and its generation time, and only the
image / point-cloud baselines need them. Because every demo stores its MuJoCo states, they can be
added afterwards (as robomimic's ``dataset_states_to_obs`` does): restore each state, render,
and write a copy of the dataset with the new ``obs/<key>`` arrays. ``per_task`` keeps the first N
demos of each task, for a small training set on a CPU.

Every added array is what the evaluator's ``env.observe`` returns for that state at step ``t``
of an episode whose perception is seeded with the demo's seed (the seeding of
:func:`perceive_states`; ``scene_points`` are a random draw per step). Rendering is the cost
(about 30 ms of CPU for RGB and 20 ms for depth at 128 px, software GL), so add-obs draws as
little as gives the same arrays (``Cameras.render(fewest_draws=True)``: depth read from the RGB
draw, no segmentation) and spreads demos over ``workers`` processes; ``tests/test_add_obs.py``
checks both against ``env.observe``. ``every=N`` (``--every N``) renders the steps 0, N, 2N, ...
only and stores those rows (``frame_every``, :mod:`comani.datagen.hdf5`): N times less drawing,
and each stored frame is exactly the every-step copy's (the per-step draws are keyed by the
step). The trainers then cut windows at those steps, which needs N to divide their ``obs_stride``
(10: N = 2 or 5 keep every window's frames; the evaluator's calls are steps 0, 10, 20, ...).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from comani.datagen.hdf5 import (
    OPTIONAL_OBS,
    Dataset,
    DatasetWriter,
    open_dataset,
    recorded_perception,
)
from comani.datagen.verify import dataset_env, demo_task
from comani.errors import CoManiValueError
from comani.processes import exit_with_parent
from comani.protocol import DEFAULT_POINT_MODE, POINT_MODES
from comani.sim.camera import FrameSource, RenderedFrame
from comani.sim.perception import (
    POINTS_PER_ENTITY,
    POLICY_CALL_STRIDE,
    perception_from_spec,
    world_from_body,
)
from comani.sim.perception_spec import parse_perception
from comani.sim.robosuite_model import DEFAULT_CAMERA

#: Observation keys whose value depends on earlier observations (the entity tracks).
ENTITY_POINT_KEYS = frozenset({"patient_points", "target_points"})

#: Top-level dataset metadata the writer sets itself.
_WRITER_META = frozenset({"version", "suite", "scene_set_version", "object_names"})


@dataclass
class AddObsReport:
    out: Path
    demos: int
    steps: int
    keys: tuple[str, ...]


def dataset_point_mode(path: str | Path) -> str:
    """How a dataset's entity points were perceived ("sample" unless it records "track")."""
    return str(recorded_perception(path).get("point_mode", DEFAULT_POINT_MODE))


def select_demos(dataset: Dataset, per_task: int | None) -> list[str]:
    """Demo names in file order, at most ``per_task`` of each (suite, paper index)."""
    taken: dict[tuple[str, int], int] = {}
    chosen = []
    for name in dataset.names:
        meta = dataset.demo_meta(name)
        key = (str(meta.get("suite")), int(meta.get("paper_index", -1)))
        if per_task is not None and taken.get(key, 0) >= per_task:
            continue
        taken[key] = taken.get(key, 0) + 1
        chosen.append(name)
    return chosen


def perceive_states(env: Any, states: Sequence[np.ndarray], keys: Sequence[str], *,
                    perception_seed: Sequence[int] | int, stride: int = POLICY_CALL_STRIDE,
                    perceive_every: int = 1) -> dict[str, np.ndarray]:
    """``keys`` at every state, entity points perceived at the evaluator's cadence (see above).

    ``perception_seed`` seeds the episode's draws as ``env.reset`` does (``[env.seed, k]`` for
    matched initial state k). ``perceive_every`` K > 1 is a speed option: only every K-th frame
    is perceived and the others carry the previous frame's points rigidly with their entities
    (no longer exactly the evaluator's view).
    """
    keys = tuple(dict.fromkeys(keys))
    entity_keys = tuple(k for k in keys if k in ENTITY_POINT_KEYS)
    cheap = tuple(k for k in keys if k not in ENTITY_POINT_KEYS)
    perception = env.perception
    perception.reset()
    perception.rng = np.random.default_rng(perception_seed)
    roles = _roles(env) if entity_keys else {}
    trackers: dict[int, dict[str, Any]] = {}
    carried: dict[str, np.ndarray] = {}  # key -> last perceived points, entity body frame
    frames: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for t, state in enumerate(states):
        env.set_state(np.asarray(state, dtype=float))
        env.step_count = t  # the step the evaluator would be at (track ages, per-step draws)
        perceive = bool(entity_keys) and t % max(1, perceive_every) == 0
        if perceive:
            perception.restore_tracker(trackers.get(t % stride))
            obs = env.observe((*cheap, *entity_keys))
            trackers[t % stride] = perception.tracker_state()
        else:
            obs = env.observe(cheap)
        for key in entity_keys:
            entity = roles[key]
            if entity is None:
                obs[key] = np.asarray(obs.get(key, np.zeros((POINTS_PER_ENTITY, 3))))
            elif perceive:
                carried[key] = to_body(env, entity, obs[key])
            else:
                obs[key] = from_body(env, entity, carried[key])
        for key in keys:
            frames[key].append(np.asarray(obs[key]))
    return {k: np.stack(v) for k, v in frames.items() if v}


def _roles(env: Any) -> dict[str, Any]:
    subtask = env.subtask
    if subtask is None:
        raise RuntimeError("perceive_states needs env.set_subtask(subtask) first")
    return {"patient_points": subtask.patient, "target_points": subtask.target}


def to_body(env: Any, entity: Any, points: np.ndarray) -> np.ndarray:
    """Reference-camera points -> the entity's body frame (to carry them with the entity)."""
    camera = reference_camera(env)
    rot, trans = world_from_body(env.entity_pose(entity))
    return (camera.camera_to_world(points) - trans) @ rot


def from_body(env: Any, entity: Any, body_points: np.ndarray) -> np.ndarray:
    rot, trans = world_from_body(env.entity_pose(entity))
    return reference_camera(env).world_to_camera(body_points @ rot.T + trans)


def reference_camera(env: Any) -> Any:
    return env.cameras.camera_model()


class FewestDraws:
    """The env's cameras rendering with ``fewest_draws``: the same frames, fewer GL draws."""

    def __init__(self, cameras: Any) -> None:
        self.cameras = cameras

    def render(self, images: frozenset[str], width: int | None = None,
               height: int | None = None, camera: str = DEFAULT_CAMERA, *,
               mesh_tolerance: float = 0.0) -> RenderedFrame:
        return self.cameras.render(images, width, height, camera, fewest_draws=True,
                                   mesh_tolerance=mesh_tolerance)


def render_observations(env: Any, states: Sequence[np.ndarray], keys: Sequence[str], *,
                        perception_seed: Sequence[int] | int = 0, fewest_draws: bool = True,
                        every: int = 1) -> dict[str, np.ndarray]:
    """``keys`` at every ``every``-th state (restored with ``set_state``, nothing simulated), as
    ``env.observe`` gives them at step ``t`` of an episode seeded with ``perception_seed``.

    ``fewest_draws=False`` calls ``env.observe`` itself (the evaluator's path, and add-obs's
    before it drew less): the reference the tests and ``benchmarks/add_obs_speed.py`` compare.
    """
    keys = tuple(dict.fromkeys(keys))
    perception = env.perception
    perception.reset()
    perception.rng = np.random.default_rng(perception_seed)
    cameras: FrameSource = FewestDraws(env.cameras) if fewest_draws else env.cameras
    wanted = frozenset(keys)
    frames: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for t in range(0, len(states), max(1, int(every))):
        env.set_state(np.asarray(states[t], dtype=float))
        env.step_count = t  # the step the evaluator would be at (its per-step draws)
        if fewest_draws:  # env.observe's camera keys, without the proprioception
            obs = perception.observe(cameras, env.world_state(), env.geometry, env.subtask,
                                     wanted)
        else:
            obs = env.observe(keys)
        for key in keys:
            frames[key].append(np.asarray(obs[key]))
    return {k: np.stack(v) for k, v in frames.items()}


@dataclass(frozen=True)
class RenderJob:
    """What every demo of one add-obs run gets (a worker process rebuilds its env from it)."""

    src: str
    keys: tuple[str, ...]
    image_size: int
    point_mode: str | None = None
    fewest_draws: bool = True
    #: The ``--perception`` setting the source's points were perceived with (its env_args):
    #: re-perceived points (``point_mode``) are perceived alike.
    perception: str | None = None
    #: Render every N-th step only (``keys``; re-perceived entity points cover every step).
    every: int = 1

    def make_env(self, dataset: Dataset) -> Any:
        env = dataset_env(dataset, image_size=self.image_size)
        if self.point_mode is not None:
            env.set_perception(perception_from_spec(parse_perception(self.perception),
                                                    mode=self.point_mode))
        return env

    def observations(self, env: Any, demo: Any) -> dict[str, np.ndarray]:
        """The new ``obs`` arrays of one demo."""
        env.set_subtask(demo_task(demo).subtasks[0])
        seed = int(demo.meta.get("seed", 0))
        obs = render_observations(env, demo.states, self.keys, perception_seed=seed,
                                  fewest_draws=self.fewest_draws,
                                  every=self.every) if self.keys else {}
        if self.point_mode is not None:  # as the evaluator perceives them (its cadence, draws)
            obs.update(perceive_states(env, demo.states, tuple(sorted(ENTITY_POINT_KEYS)),
                                       perception_seed=seed))
        return obs


_WORKER: dict[str, Any] = {}


def _start_worker(job: RenderJob, parent_pid: int) -> None:
    """Pool initializer: one env per worker, one software-GL thread (the workers are the
    parallelism on a 2-core machine), and an exit when the parent dies."""
    os.environ.setdefault("LP_NUM_THREADS", "1")
    exit_with_parent(parent_pid)
    dataset = open_dataset(job.src)
    _WORKER.update(job=job, dataset=dataset, env=job.make_env(dataset))


def _render_in_worker(name: str) -> dict[str, np.ndarray]:
    return _WORKER["job"].observations(_WORKER["env"], _WORKER["dataset"].demo(name))


def _rendered(job: RenderJob, dataset: Dataset, names: Sequence[str], workers: int
              ) -> Iterator[dict[str, np.ndarray]]:
    """Each demo's new arrays, in ``names`` order (computed here, or by ``workers`` processes)."""
    if workers <= 1:
        env = job.make_env(dataset)
        try:
            for name in names:
                yield job.observations(env, dataset.demo(name))
        finally:
            env.close()
        return
    import multiprocessing

    # spawn, not fork: MuJoCo/EGL contexts do not survive a fork
    with ProcessPoolExecutor(max_workers=min(workers, len(names)),
                             mp_context=multiprocessing.get_context("spawn"),
                             initializer=_start_worker, initargs=(job, os.getpid())) as pool:
        results = pool.map(_render_in_worker, names)
        try:
            yield from results
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def add_observations(src: str | Path, out: str | Path, keys: Sequence[str],
                     per_task: int | None = None, image_size: int | None = None,
                     on_demo: Callable[[str], None] | None = None,
                     point_mode: str | None = None, workers: int = 1,
                     fewest_draws: bool = True, every: int = 1) -> AddObsReport:
    """Copy ``src`` to ``out`` with ``keys`` rendered for every kept demo; ``point_mode``
    re-perceives ``patient_points`` / ``target_points`` in that mode (see the module doc).

    ``workers`` > 1 renders demos in that many processes (the copy is the same, demo for demo);
    ``fewest_draws=False`` renders through ``env.observe`` itself (the reference path);
    ``every`` N > 1 renders and stores ``keys`` at steps 0, N, 2N, ... only.
    """
    keys = tuple(dict.fromkeys(keys))
    unknown = sorted(set(keys) - set(OPTIONAL_OBS))
    if point_mode is not None and point_mode not in POINT_MODES:
        raise CoManiValueError(f"--point-mode {point_mode!r}: choose one of "
                               f"{', '.join(POINT_MODES)}")
    if unknown or not (keys or point_mode):
        raise CoManiValueError(
            f"--obs must name some of {', '.join(OPTIONAL_OBS)} (got {list(keys)})"
        )
    if workers < 1:
        raise CoManiValueError(f"--workers {workers}: use 1 or more processes")
    if every < 1 or (every > 1 and not keys):
        raise CoManiValueError(f"--every {every}: give N >= 1, with --obs (it thins the rendered "
                               "observations; re-perceived points cover every step)")
    src, out = Path(src), Path(out)
    if src.resolve() == out.resolve():
        raise CoManiValueError(f"--out {out} is the input file; write the copy elsewhere")
    with open_dataset(src) as dataset:
        env_kwargs = dict(dataset.env_args.get("env_kwargs", {}))
        if image_size is not None:
            env_kwargs["image_size"] = int(image_size)
        job = RenderJob(str(src), keys, int(env_kwargs.get("image_size", 128)), point_mode,
                        fewest_draws, recorded_perception(src).get("spec"), every)
        env_args = {**dataset.env_args, "env_kwargs": env_kwargs}
        entity_keys: tuple[str, ...] = ()
        if point_mode is not None:
            entity_keys = tuple(sorted(ENTITY_POINT_KEYS))
            recorded = dict(env_args.get("perception") or {})
            recorded.pop("perceived_every", None)  # re-perceived here at every step
            env_args["perception"] = {**recorded, "point_mode": point_mode}
        meta = {k: v for k, v in dataset.meta.items() if k not in _WRITER_META}
        meta["obs_added"] = {"keys": [*keys, *entity_keys], "from": str(src),
                             **({"every": every} if every > 1 else {})}
        valid = set(dataset.mask("valid"))
        names = select_demos(dataset, per_task)
        steps = 0
        writer = DatasetWriter(out, env_args=env_args, suite=str(dataset.meta.get("suite")),
                               scene_set_version=str(dataset.meta.get("scene_set_version")),
                               extra_meta=meta)
        try:
            for name, obs in zip(names, _rendered(job, dataset, names, workers), strict=True):
                demo = dataset.demo(name)
                demo.obs.update(obs)
                for key in keys:  # re-rendered: the spacing is this run's, whatever it was
                    demo.obs_every.pop(key, None)
                    if every > 1:
                        demo.obs_every[key] = every
                writer.add(demo, valid=name in valid)
                steps += demo.num_samples
                if on_demo is not None:
                    on_demo(name)
        except BaseException:
            writer.abort()
            raise
        writer.close()
    return AddObsReport(out=out, demos=len(names), steps=steps, keys=(*keys, *entity_keys))
