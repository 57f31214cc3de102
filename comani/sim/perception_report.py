"""``comani perception --suite S``: what each camera setting lets the policy see, and how well.

For every camera setting (one view or several fused) and each instruction entity, at the
matched initial states and during the scripted experts' episodes (perceived at the evaluator's
cadence, one observation per ``POLICY_CALL_STRIDE`` steps, phase by phase):

* ``visible``: the entity's visible pixels over those it would cover without the robot (the
  share the arm does not hide), and the pixel count itself;
* the case perception was in (seen / tracked / box), the distinct points per set;
* ``centroid``/``extent`` error: the points' centroid and axis-aligned extent against the
  simulator's collision box (the centroid of a visible surface sits off the box centre by
  construction; what matters is that it stays put relative to the object);
* ``grasp std``: at the gripper's close, the spread over a task's episodes of the TCP's offset
  from the patient's perceived centroid (pooled within-task std, the largest axis), i.e. how
  precisely the points locate the demonstrated grasp; the same with the true object position is
  printed beside it, and both per patient.

Renders are shared: each view is drawn once per frame (plus once without the robot) and every
setting is computed from those frames.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from comani.errors import CoManiValueError
from comani.sim.camera import CAMERA_ALIASES, RenderedFrame
from comani.sim.model_index import OWNER_ID
from comani.sim.perception import MIN_VISIBLE_PIXELS, POLICY_CALL_STRIDE, Perception
from comani.sim.rotations import quat_to_matrix
from comani.tasks import Entity, Task

#: Camera settings compared by default (``+`` fuses views).
DEFAULT_SETTINGS = ("shoulder", "front", "wrist", "shoulder+front", "front+wrist",
                    "shoulder+front+wrist")
#: Target of the issue: the patient's points locate the grasp to this (std, metres) ...
GRASP_STD_TARGET = 0.005
#: ... and no stored set has fewer distinct points than this.
DISTINCT_TARGET = MIN_VISIBLE_PIXELS
PHASES = ("reset", "approach", "grasp", "carry", "place")


@dataclass
class FrameStats:
    """One entity in one frame under one setting."""

    visible_fraction: float
    pixels: int
    case: str  # seen, tracked, box
    distinct: int
    centroid_error: float
    extent_error: float


@dataclass
class PerceptionReport:
    """Everything ``comani perception`` prints (and writes as JSON)."""

    suite: str
    settings: tuple[str, ...]
    #: Perception's ``mode``: "sample" (fresh visible points, GraphPoint's) or "track".
    point_mode: str = "sample"
    #: Perception's ``refresh_share`` (0: redraw from any well-seen frame).
    refresh_share: float = 0.0
    #: Perception's ``mesh_tolerance`` in metres (0: the full meshes are drawn).
    mesh_tolerance: float = 0.0
    episodes: int = 0
    #: (setting, role, phase) -> frames
    frames: dict[tuple[str, str, str], list[FrameStats]] = field(
        default_factory=lambda: defaultdict(list))
    #: setting -> task label -> offsets (TCP - perceived patient centroid) at the close
    grasp: dict[str, dict[str, list[np.ndarray]]] = field(
        default_factory=lambda: defaultdict(lambda: defaultdict(list)))
    #: task label -> offsets from the patient's true position at the close
    grasp_truth: dict[str, list[np.ndarray]] = field(default_factory=lambda: defaultdict(list))
    #: task label -> its patient's name
    patients: dict[str, str] = field(default_factory=dict)

    def grasp_std(self, setting: str, patient: str | None = None) -> float | None:
        """Pooled within-task std of the grasp offset (largest axis; None: no repeated grasp)."""
        return _pooled_std(self.grasp[setting], self._tasks_of(patient))

    def truth_std(self, patient: str | None = None) -> float | None:
        return _pooled_std(self.grasp_truth, self._tasks_of(patient))

    def _tasks_of(self, patient: str | None) -> set[str]:
        return {t for t, p in self.patients.items() if patient is None or p == patient}

    def min_distinct(self, setting: str) -> int | None:
        counts = [f.distinct for (s, _, _), frames in self.frames.items() if s == setting
                  for f in frames]
        return min(counts) if counts else None

    def rows(self) -> list[dict[str, Any]]:
        out = []
        for (setting, role, phase), frames in sorted(self.frames.items(),
                                                      key=lambda kv: _row_order(kv[0])):
            cases = [f.case for f in frames]
            out.append({
                "setting": setting, "role": role, "phase": phase, "frames": len(frames),
                "visible": float(np.mean([f.visible_fraction for f in frames])),
                "pixels": float(np.median([f.pixels for f in frames])),
                "zero_px": float(np.mean([f.pixels == 0 for f in frames])),
                "seen": cases.count("seen") / len(cases),
                "tracked": cases.count("tracked") / len(cases),
                "box": cases.count("box") / len(cases),
                "track": cases.count("track") / len(cases),
                "distinct_min": min(f.distinct for f in frames),
                "distinct_median": float(np.median([f.distinct for f in frames])),
                "centroid_mm": 1000 * float(np.median([f.centroid_error for f in frames])),
                "extent_mm": 1000 * float(np.median([f.extent_error for f in frames])),
            })
        return out

    def summary(self) -> list[dict[str, Any]]:
        out = []
        truth = self.truth_std()
        patients = sorted(set(self.patients.values()))
        for setting in self.settings:
            std = self.grasp_std(setting)
            distinct = self.min_distinct(setting)
            out.append({"setting": setting,
                        "grasp_std_mm": _mm(std), "truth_std_mm": _mm(truth),
                        "by_patient_mm": {p: _mm(self.grasp_std(setting, p)) for p in patients},
                        "truth_by_patient_mm": {p: _mm(self.truth_std(p)) for p in patients},
                        "min_distinct": distinct,
                        "meets_targets": std is not None and std <= GRASP_STD_TARGET
                        and distinct is not None and distinct >= DISTINCT_TARGET})
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"suite": self.suite, "settings": list(self.settings),
                "point_mode": self.point_mode, "refresh_share": self.refresh_share,
                "mesh_tolerance_mm": 1000 * self.mesh_tolerance,
                "episodes": self.episodes, "rows": self.rows(), "summary": self.summary(),
                "targets": {"grasp_std_mm": 1000 * GRASP_STD_TARGET,
                            "min_distinct": DISTINCT_TARGET}}


def _mm(value: float | None) -> float | None:
    return None if value is None else 1000 * value


def _pooled_std(offsets: dict[str, list[np.ndarray]], tasks: set[str]) -> float | None:
    """sqrt of the mean within-task variance per axis (ddof 1), the largest axis: the spread of
    one task's grasp over its scenes, not the difference between tasks' grasp strategies."""
    groups = [np.stack(v) for t, v in offsets.items() if t in tasks and len(v) >= 2]
    if not groups:
        return None
    dof = sum(len(g) - 1 for g in groups)
    variance = sum(((g - g.mean(0)) ** 2).sum(0) for g in groups) / dof
    return float(np.sqrt(variance).max())


def _row_order(key: tuple[str, str, str]) -> tuple[str, str, int]:
    setting, role, phase = key
    return setting, role, PHASES.index(phase)


def _robot_geoms(env: Any) -> np.ndarray:
    owners = env.index.geom_owner
    return np.flatnonzero(np.isin(owners, [OWNER_ID["gripper"], OWNER_ID.get("robot", -1)]))


def render_views(env: Any, views: Sequence[str], mesh_tolerance: float = 0.0
                 ) -> tuple[dict[str, RenderedFrame], dict[str, RenderedFrame]]:
    """Each view's depth + segmentation, with the robot and without it (for the visible share;
    always from the full meshes, whose model the robot is hidden in)."""
    images = frozenset({"depth", "segmentation"})
    frames = {v: env.cameras.render(images, camera=v, mesh_tolerance=mesh_tolerance)
              for v in views}
    robot = _robot_geoms(env)
    groups = env.model.geom_group[robot].copy()
    env.model.geom_group[robot] = 0  # group 0 is hidden in renders
    try:
        bare = {v: env.cameras.render(frozenset({"segmentation"}), camera=v) for v in views}
    finally:
        env.model.geom_group[robot] = groups
    return frames, bare


def _box_truth(env: Any, entity: Entity) -> tuple[np.ndarray, np.ndarray]:
    """World centre and axis-aligned full extent of the entity's collision box."""
    pose = env.entity_pose(entity)
    rot = quat_to_matrix(pose.quat)
    box = env.geometry[entity]
    centre = rot @ box.center + pose.pos
    return centre, 2 * np.abs(rot) @ box.half_extents


class ReportBuilder:
    """Accumulates frames of expert episodes into a :class:`PerceptionReport`."""

    def __init__(self, env: Any, suite: str, settings: Sequence[str],
                 sampling: str = "area", point_mode: str = "sample",
                 refresh_share: float = 0.0, mesh_tolerance: float = 0.0) -> None:
        self.env = env
        self.settings = tuple(settings)
        self.views = tuple(dict.fromkeys(v for s in self.settings for v in s.split("+")))
        unknown = [v for v in self.views if CAMERA_ALIASES.get(v, v) not in _camera_names(env)]
        if unknown:
            raise CoManiValueError(f"--cameras: unknown camera {unknown[0]!r}; choose from "
                                   f"{', '.join(sorted(CAMERA_ALIASES))} or a model camera name")
        self.report = PerceptionReport(suite, self.settings, point_mode, refresh_share,
                                       mesh_tolerance)
        self.perceptions = {s: Perception(views=tuple(s.split("+")), sampling=sampling,
                                          mode=point_mode, refresh_share=refresh_share,
                                          mesh_tolerance=mesh_tolerance)
                            for s in self.settings}

    def start_episode(self, task: Task, seed: Sequence[int]) -> None:
        for perception in self.perceptions.values():
            perception.reset()
            perception.rng = np.random.default_rng(list(seed))

    def frame(self, task: Task, phase: str) -> dict[str, np.ndarray]:
        """Perceive the env's current state under every setting; returns world centroids of
        the patient's points per setting."""
        env = self.env
        frames, bare = render_views(env, self.views, self.report.mesh_tolerance)
        reference = env.cameras.camera_model()
        world_state = env.world_state()
        subtask = task.subtasks[0]
        centroids = {}
        for setting, perception in self.perceptions.items():
            views = setting.split("+")
            chosen = [frames[v] for v in views]
            for role, entity in (("patient", subtask.patient), ("target", subtask.target)):
                if entity is None:
                    continue
                rng = perception.step_rng(world_state.step)
                cam_points = perception.entity_points(entity, chosen, reference, world_state,
                                                      env.geometry[entity], rng)
                world = reference.camera_to_world(cam_points)
                visible = sum(int(perception.locator.locate(entity, frames[v]).sum())
                              for v in views)
                unhidden = sum(int((bare[v].segmentation == OWNER_ID[entity.value]).sum())
                               for v in views)
                centre, extent = _box_truth(env, entity)
                stats = FrameStats(
                    visible_fraction=visible / unhidden if unhidden else 0.0, pixels=visible,
                    case=perception.status[entity.value].split()[0],
                    distinct=len(np.unique(cam_points, axis=0)),
                    centroid_error=float(np.linalg.norm(world.mean(0) - centre)),
                    extent_error=float(np.abs(np.ptp(world, axis=0) - extent).mean()))
                self.report.frames[(setting, role, phase)].append(stats)
                if role == "patient":
                    centroids[setting] = world.mean(0)
        return centroids


def _camera_names(env: Any) -> set[str]:
    import mujoco

    return {mujoco.mj_id2name(env.model, mujoco.mjtObj.mjOBJ_CAMERA, i)
            for i in range(env.model.ncam)}


def phases_of(actions: np.ndarray) -> tuple[int | None, int | None]:
    """(close step, release step) of an expert episode from its gripper commands."""
    closed = np.asarray(actions)[:, 6] > 0
    close = int(np.argmax(closed)) if closed.any() else None
    if close is None:
        return None, None
    opened = np.flatnonzero(~closed[close:])
    return close, (close + int(opened[0]) if len(opened) else None)


def _phase(t: int, close: int | None, release: int | None) -> str:
    if close is None or t < close:
        return "approach"
    if release is None or t < release:
        return "carry"
    return "place"


def build_report(env: Any, tasks: Sequence[Task], scenes: int, settings: Sequence[str],
                 reset_scenes: int | None = None,
                 on_episode: Callable[[str], None] | None = None,
                 sampling: str = "area", point_mode: str = "sample",
                 refresh_share: float = 0.0, mesh_tolerance: float = 0.0
                 ) -> PerceptionReport:
    """Run the experts on ``scenes`` initial states of each task and perceive their episodes
    at the evaluator's cadence; the reset phase covers ``reset_scenes`` states (default all).
    ``point_mode`` "track" measures the persistent points point-tracking policies get."""
    from comani.datagen.source_demos import run_expert

    builder = ReportBuilder(env, tasks[0].suite.value, settings, sampling, point_mode,
                            refresh_share, mesh_tolerance)
    report = builder.report
    available = len(env.scene_set)
    for task in tasks:
        for k in range(min(reset_scenes or available, available)):
            env.reset(task, k)
            builder.start_episode(task, [env.seed, k])
            builder.frame(task, "reset")
        for k in range(min(scenes, available)):
            env.reset(task, k)
            episode = run_expert(env, task)
            close, release = phases_of(episode.actions)
            builder.start_episode(task, [env.seed, k])
            calls = list(range(0, len(episode.actions), POLICY_CALL_STRIDE))
            for t in calls:
                env.set_state(episode.states[t])
                env.step_count = t
                phase = _phase(t, close, release)
                at_close = close is not None and t <= close < t + POLICY_CALL_STRIDE
                at_release = release is not None and t <= release < t + POLICY_CALL_STRIDE
                centroids = builder.frame(task, "grasp" if at_close else
                                          "place" if at_release else phase)
                if at_close:
                    tcp = episode.trajectory[close].eef.pos
                    patient = task.subtasks[0].patient
                    report.patients[task.label] = patient.value
                    for setting, centroid in centroids.items():
                        report.grasp[setting][task.label].append(tcp - centroid)
                    truth = episode.trajectory[close].poses[patient].pos
                    report.grasp_truth[task.label].append(tcp - truth)
            report.episodes += 1
            if on_episode is not None:
                on_episode(f"{task.label} init {k}: {'ok' if episode.success else 'failed'}")
    return report
