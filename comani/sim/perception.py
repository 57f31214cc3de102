"""Oracle perception: entity points from depth + segmentation, gripper keypoints from the robot.

At each observation the perception cameras (:attr:`Perception.views`, short names in
``comani.sim.camera.CAMERA_ALIASES``) render depth and segmentation; an :class:`EntityLocator`
turns "the bowl" into a pixel mask per view, the masked pixels of all views are back-projected to
the world (fusion), and 32 of them are drawn **without replacement** per entity, uniformly over
the visible surface *area* (one pixel per 5 mm cube first: a close view's dense pixels do not
outvote the others; ``sampling`` selects "uniform" per pixel or farthest-point "spread"). Every
``*_points`` key is expressed in the reference camera's frame (``shoulder``, OpenCV axes, see
``comani.sim.camera``), whichever views saw the points, so the frame convention never changes.
The actor is the six gripper keypoints of ``comani.sim.gripper_keypoints``, from the TCP pose
and finger opening. Perception reads no env: each call gets the cameras to render with and the
world state, geometry and subtask it perceives (:meth:`Perception.observe`).

Which case each entity was in is in :attr:`Perception.status` (keyed by entity name):

* ``seen (n px)``: at least :data:`MIN_VISIBLE_PIXELS` pixels visible; points drawn from them
  (all of them, some twice, when fewer than 32 are visible). This set becomes the entity's track.
* ``tracked (k steps; n px)``: fewer pixels visible (the arm hides it, or it is out of view;
  with :attr:`Perception.refresh_share`, also fewer than that share of its best view so far):
  the last well-seen set, moved **rigidly with the entity's simulator pose**. This is an oracle
  tracker standing in for a point tracker (the paper's SAM 2, or TAPNext++); a carried object's
  points therefore stay on it. It is refreshed as soon as the entity is well seen again.
* ``box (n px)``: never well seen in this episode: points on its collision box from the
  simulator pose (privileged).
* ``track (m/32 visible)``: ``mode="track"`` (point-tracking policies such as Point Policy):
  the same surface points for the whole episode (persistent correspondences, drawn at the first
  well-seen frame), moved rigidly with the entity; :attr:`Perception.visibility` marks which of
  them a view sees right now (occlusion).

Randomness is drawn from a generator seeded by (episode seed, step), so the points at a state
do not depend on how often perception ran before; only the track does, which is why datasets
are perceived at the evaluator's cadence (``comani.datagen.observations.perceive_states``).
The locator is pluggable (a learned segmenter); :class:`NoisyOracleLocator`,
:class:`PointNoise` and ``delay_steps`` degrade the oracle for stress tests
(``comani.sim.perception_spec``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from comani.protocol import VIEW_RGB_KEYS
from comani.sim.camera import CAMERA_ALIASES, CameraModel, FrameSource, RenderedFrame
from comani.sim.gripper_keypoints import gripper_keypoints
from comani.sim.model_index import OWNER_ID
from comani.sim.perception_spec import PERCEPTION_VERSION as PERCEPTION_VERSION
from comani.sim.perception_spec import PerceptionSpec
from comani.sim.robosuite_model import DEFAULT_CAMERA, TABLE_TOP_Z
from comani.sim.rotations import quat_to_matrix
from comani.sim.state import EntityGeometry, Pose, WorldState
from comani.tasks.registry import Subtask
from comani.tasks.vocabulary import Entity

POINTS_PER_ENTITY = 32
SCENE_POINTS = 1024
#: Fewest visible pixels an entity's points are drawn from; with fewer, its track is used.
MIN_VISIBLE_PIXELS = 16
#: Control steps between two policy calls: the evaluator asks for a 10-action chunk and runs it.
POLICY_CALL_STRIDE = 10
#: The views fused by default (chosen with ``comani perception``; see docs/sim.md).
DEFAULT_VIEWS: tuple[str, ...] = ("front", "wrist")
#: A tracked point counts as visible when the view's depth there is within this of its own (m).
VISIBILITY_DEPTH_TOLERANCE = 0.01
POINT_MODES = ("sample", "track")
SAMPLINGS = ("area", "uniform", "spread")
#: World box that ``scene_points`` are cropped to (the table workspace, table surface excluded).
WORKSPACE_LOW = np.array([-0.45, -0.62, TABLE_TOP_Z + 0.005])
WORKSPACE_HIGH = np.array([0.45, 0.62, TABLE_TOP_Z + 0.60])
_IMAGE_KEYS = frozenset({"rgb", "depth", "segmentation"})
_ENTITY_KEYS = frozenset({"patient_points", "target_points"})
_POINT_KEYS = frozenset({"patient_points", "target_points", "scene_points"})


@runtime_checkable
class EntityLocator(Protocol):
    """Finds an instruction entity in a camera frame (oracle today, a learned model tomorrow)."""

    #: Images the locator needs rendered, a subset of {"rgb", "depth", "segmentation"}.
    needs: frozenset[str]

    def reset(self) -> None:
        """A new episode starts (drop any tracking state)."""

    def locate(self, entity: Entity, frame: RenderedFrame) -> np.ndarray:
        """(H, W) boolean mask of ``entity``'s visible pixels (may be all False)."""


class OracleLocator:
    """Ground-truth masks from the simulator's segmentation render."""

    needs = frozenset({"segmentation"})

    def reset(self) -> None:
        pass

    def locate(self, entity: Entity, frame: RenderedFrame) -> np.ndarray:
        if frame.segmentation is None:
            raise ValueError("OracleLocator needs a segmentation render")
        return frame.segmentation == OWNER_ID[entity.value]


class NoisyOracleLocator(OracleLocator):
    """The oracle with eroded masks (imprecise boundaries, as a learned segmenter would give)."""

    def __init__(self, erode_px: int = 1) -> None:
        self.erode_px = int(erode_px)

    def locate(self, entity: Entity, frame: RenderedFrame) -> np.ndarray:
        mask = super().locate(entity, frame)
        if self.erode_px <= 0 or not mask.any():
            return mask
        import cv2

        kernel = np.ones((3, 3), np.uint8)
        eroded = cv2.erode(mask.astype(np.uint8), kernel, iterations=self.erode_px).astype(bool)
        return eroded if eroded.any() else mask  # a thin object keeps its pixels


@dataclass(frozen=True)
class PointNoise:
    """Point-level corruption applied after sampling (robustness studies)."""

    #: Fraction of an entity's points replaced by copies of its other points.
    dropout: float = 0.0
    #: Standard deviation of Gaussian jitter added to every point (metres).
    jitter_std: float = 0.0

    def apply(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        points = points.copy()
        n = len(points)
        if self.dropout > 0 and n > 1:
            dropped = rng.random(n) < self.dropout
            kept = np.flatnonzero(~dropped)
            if len(kept) and dropped.any():
                points[dropped] = points[rng.choice(kept, dropped.sum())]
        if self.jitter_std > 0:
            points += rng.normal(0.0, self.jitter_std, points.shape)
        return points


@dataclass
class EntityTrack:
    """The last well-seen points of an entity, in its body frame (they move with it)."""

    body_points: np.ndarray
    step: int
    #: The most pixels the entity showed in this episode (``Perception.refresh_share``).
    best_pixels: int = 0


@dataclass
class VisibleSurface:
    """What the views see of one entity: world points of its visible pixels, and the masks."""

    world_points: np.ndarray  # (n, 3)
    masks: list[np.ndarray]  # one (H, W) mask per view, aligned with the frames

    @property
    def pixels(self) -> int:
        return len(self.world_points)


def world_from_body(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """(rotation, translation) of a body in the world, from its (simulator truth) pose."""
    return quat_to_matrix(pose.quat), np.asarray(pose.pos, dtype=float)


def draw_without_replacement(count: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """``size`` indices into ``count`` items, each used once before any is used again."""
    return np.resize(rng.permutation(count), size)


def farthest_point_sample(points: np.ndarray, size: int, rng: np.random.Generator
                          ) -> np.ndarray:
    """``size`` indices spread over ``points`` (farthest-point sampling from a random start).

    Pixels are denser on what a camera sees up close (the wrist view of the patient), so
    uniform draws over pooled pixels follow the views, not the object; spreading the points in
    3D keeps their centroid on the object's visible surface. Fewer points than ``size``: all of
    them, then again, as :func:`draw_without_replacement`.
    """
    count = len(points)
    if count <= size:
        return draw_without_replacement(count, size, rng)
    chosen = np.empty(size, dtype=np.int64)
    chosen[0] = rng.integers(count)
    nearest = np.linalg.norm(points - points[chosen[0]], axis=1)
    for i in range(1, size):
        chosen[i] = int(np.argmax(nearest))
        nearest = np.minimum(nearest, np.linalg.norm(points - points[chosen[i]], axis=1))
    return chosen


#: Voxel edge of :func:`area_sample` (m): about a pixel of the front view at the table.
AREA_VOXEL = 0.005


def _cube_ids(cells: np.ndarray) -> np.ndarray:
    """One integer per voxel cube of (N, 3) integer cells: the same grouping as the rows, and
    ``np.unique`` over integers is 5x faster than over rows (``axis=0``)."""
    if not len(cells):
        return np.zeros(0, dtype=np.int64)
    cells = cells - cells.min(axis=0)
    span = cells.max(axis=0) + 1
    return (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]


def area_sample(points: np.ndarray, size: int, rng: np.random.Generator,
                voxel: float = AREA_VOXEL) -> np.ndarray:
    """``size`` indices drawn uniformly over the surface *area* the points cover: one random
    point per ``voxel`` cube first; when there are fewer cubes than ``size``, the other points
    fill in (still without replacement), so ``min(len(points), size)`` points are distinct."""
    order = rng.permutation(len(points))
    _, first = np.unique(_cube_ids(np.floor(points[order] / voxel).astype(np.int64)),
                         return_index=True)
    representatives = order[np.sort(first)]  # in random order, one per cube
    if len(representatives) >= size:
        return representatives[:size]
    others = np.setdiff1d(order, representatives, assume_unique=True)
    chosen = np.concatenate([representatives, others[: size - len(representatives)]])
    return chosen[draw_without_replacement(len(chosen), size, rng)]


@dataclass
class Perception:
    """Turns renders into the protocol's point observations of a subtask.

    Its inputs are passed in at each call: the cameras to render with, the world state the
    renders show (entity poses, the TCP), the entities' geometry and the subtask whose patient
    and target are perceived; what it keeps between calls is the episode's tracks and draws.
    """

    locator: EntityLocator = field(default_factory=OracleLocator)
    noise: PointNoise = field(default_factory=PointNoise)
    points_per_entity: int = POINTS_PER_ENTITY
    scene_points: int = SCENE_POINTS
    #: Seeds the episode (env.reset replaces it); per-step generators are derived from it.
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    #: Cameras whose pixels are fused into entity points (short or model names).
    views: tuple[str, ...] = DEFAULT_VIEWS
    #: "sample": fresh visible points each observation (GraphPoint); "track": persistent ones.
    mode: str = "sample"
    min_visible_pixels: int = MIN_VISIBLE_PIXELS
    #: Redraw a tracked entity only when it shows at least this share of the most pixels it
    #: showed this episode (0: whenever it shows ``min_visible_pixels``). The points of a
    #: half-hidden entity lie on its visible part, so their centroid slides with the occluder;
    #: the last fuller set, moved with the entity, does not (measured: docs/sim.md).
    refresh_share: float = 0.0
    #: "area": uniform over the visible surface area (default); "uniform": over the visible
    #: pixels; "spread": farthest-point sampling (see docs/sim.md for the measured choice).
    sampling: str = "area"
    #: Entity points reach the policy this many control steps late (see :meth:`capture`).
    delay_steps: int = 0
    #: > 0: depth and masks are drawn from meshes decimated within this many metres
    #: (:mod:`comani.sim.render_meshes`: faster, nearly the same points).
    mesh_tolerance: float = 0.0
    #: Which case each entity was in at its last observation (see the module docstring).
    status: dict[str, str] = field(default_factory=dict)
    #: mode "track": per entity, which of its persistent points a view sees now.
    visibility: dict[str, np.ndarray] = field(default_factory=dict)
    _tracks: dict[Entity, EntityTrack] = field(default_factory=dict)
    _surfaces: dict[Entity, np.ndarray] = field(default_factory=dict)
    _episode_seed: int | None = None
    _delayed: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        if self.mode not in POINT_MODES:
            raise ValueError(f"point mode {self.mode!r} is not one of {', '.join(POINT_MODES)}")
        if self.sampling not in SAMPLINGS:
            raise ValueError(f"sampling {self.sampling!r} is not one of {', '.join(SAMPLINGS)}")
        if not self.views:
            raise ValueError("perception needs at least one view")
        if not 0.0 <= self.refresh_share <= 1.0:
            raise ValueError(f"refresh_share {self.refresh_share} is not in [0, 1]")
        if self.mesh_tolerance < 0:
            raise ValueError(f"mesh_tolerance {self.mesh_tolerance} is negative")

    def reset(self) -> None:
        self._tracks.clear()
        self._surfaces.clear()
        self.status.clear()
        self.visibility.clear()
        self._episode_seed = None
        self._delayed = None
        self.locator.reset()

    # ---------------------------------------------------------------- tracker state
    def tracker_state(self) -> dict[str, Any]:
        """A copy of what carries over between observations (to perceive several cadences)."""
        return {"tracks": dict(self._tracks), "surfaces": dict(self._surfaces)}

    def restore_tracker(self, state: dict[str, Any] | None) -> None:
        state = state or {}
        self._tracks = dict(state.get("tracks", {}))
        self._surfaces = dict(state.get("surfaces", {}))

    def step_rng(self, step: int) -> np.random.Generator:
        """The generator of one step: the same state gives the same points at any cadence."""
        if self._episode_seed is None:
            self._episode_seed = int(self.rng.integers(2**62))
        return np.random.default_rng([self._episode_seed, int(step)])

    # ---------------------------------------------------------------- entity points
    def visible_surface(self, entity: Entity, frames: list[RenderedFrame]) -> VisibleSurface:
        masks, world = [], []
        for frame in frames:
            mask = self.locator.locate(entity, frame) & np.isfinite(frame.depth)
            masks.append(mask)
            pixels = np.argwhere(mask)
            if len(pixels):
                world.append(frame.camera.camera_to_world(
                    frame.camera.back_project(frame.depth, pixels)))
        points = np.concatenate(world) if world else np.zeros((0, 3))
        return VisibleSurface(points, masks)

    def entity_points(self, entity: Entity, frames: list[RenderedFrame], reference: CameraModel,
                      world_state: WorldState, geometry: EntityGeometry,
                      rng: np.random.Generator) -> np.ndarray:
        """(N, 3) reference-camera points on ``entity`` (see the module docstring's cases);
        ``geometry`` is the entity's collision box."""
        surface = self.visible_surface(entity, frames)
        pose = world_state.poses[entity]
        rot, trans = world_from_body(pose)
        n, step = surface.pixels, world_state.step
        track = self._tracks.get(entity)
        if self.mode == "track":
            world = self._persistent_points(entity, surface, frames, pose, geometry, rng)
        elif n >= self.min_visible_pixels and (
                track is None or n >= self.refresh_share * track.best_pixels):
            world = surface.world_points[self._draw(surface.world_points, rng)]
            best = max(n, track.best_pixels if track is not None else 0)
            self._tracks[entity] = EntityTrack((world - trans) @ rot, step, best)
            self.status[entity.value] = f"seen ({n} px)"
        elif track is not None:
            world = track.body_points @ rot.T + trans
            self.status[entity.value] = f"tracked ({step - track.step} steps; {n} px)"
        else:
            world = self._box_points(pose, geometry, rng)
            self.status[entity.value] = f"box ({n} px)"
        return self.noise.apply(reference.world_to_camera(world), rng)

    def _draw(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.sampling == "spread":
            return farthest_point_sample(points, self.points_per_entity, rng)
        if self.sampling == "area":
            return area_sample(points, self.points_per_entity, rng)
        return draw_without_replacement(len(points), self.points_per_entity, rng)

    def _persistent_points(self, entity: Entity, surface: VisibleSurface,
                           frames: list[RenderedFrame], pose: Pose, geometry: EntityGeometry,
                           rng: np.random.Generator) -> np.ndarray:
        """World positions of the entity's episode-long surface points; marks their visibility."""
        rot, trans = world_from_body(pose)
        if entity not in self._surfaces:
            if surface.pixels < self.min_visible_pixels:
                self.status[entity.value] = f"box ({surface.pixels} px)"
                self.visibility[entity.value] = np.zeros(self.points_per_entity, dtype=bool)
                return self._box_points(pose, geometry, rng)
            chosen = self._draw(surface.world_points, rng)
            self._surfaces[entity] = (surface.world_points[chosen] - trans) @ rot
        world = self._surfaces[entity] @ rot.T + trans
        seen = np.zeros(len(world), dtype=bool)
        for frame, mask in zip(frames, surface.masks, strict=True):
            seen |= _visible_in(frame, mask, world)
        self.visibility[entity.value] = seen
        self.status[entity.value] = f"track ({int(seen.sum())}/{len(world)} visible)"
        return world

    def _box_points(self, pose: Pose, geometry: EntityGeometry, rng: np.random.Generator
                    ) -> np.ndarray:
        """World points on an entity's collision box ``geometry`` at its simulator pose."""
        rot, trans = world_from_body(pose)
        local = rng.uniform(-1.0, 1.0, (self.points_per_entity, 3))
        face = rng.integers(0, 3, self.points_per_entity)
        local[np.arange(len(local)), face] = np.sign(local[np.arange(len(local)), face])
        body = geometry.center + local * geometry.half_extents
        return body @ rot.T + trans

    def actor_points(self, world_state: WorldState, camera: CameraModel) -> np.ndarray:
        """The six gripper keypoints at the state's TCP pose and opening, in ``camera``'s frame."""
        keypoints = gripper_keypoints(world_state.eef.pos, world_state.tcp_rotation(),
                                      world_state.gripper_opening)
        return camera.world_to_camera(keypoints)

    def scene_cloud(self, frames: Sequence[RenderedFrame], reference: CameraModel,
                    rng: np.random.Generator) -> np.ndarray:
        """(scene_points, 3) reference-camera points of everything inside the workspace box,
        fused from ``frames`` (the perception's views: the same cameras the entity points come
        from; the reference camera alone shows the patient in a few pixels, if at all, behind
        the arm at most grasps)."""
        clouds = [workspace_points(frame) for frame in frames]
        world = np.concatenate(clouds) if clouds else np.zeros((0, 3))
        if len(world) == 0:
            return np.zeros((self.scene_points, 3))
        chosen = rng.choice(len(world), self.scene_points,
                            replace=len(world) < self.scene_points)
        return reference.world_to_camera(world[chosen])

    # ---------------------------------------------------------------- observations
    def role_points(self, cameras: FrameSource, keys: frozenset[str], reference: RenderedFrame,
                    world: WorldState, geometry: Mapping[Entity, EntityGeometry],
                    subtask: Subtask | None, rng: np.random.Generator,
                    frames: list[RenderedFrame] | None = None) -> dict[str, np.ndarray]:
        """``patient_points`` / ``target_points`` among ``keys``, perceived now (``frames``:
        the views' renders when the caller has them)."""
        if subtask is None:
            raise RuntimeError("patient/target points need a subtask: call env.reset(task, k) "
                               "or env.set_subtask(subtask) first")
        if frames is None:
            frames = self._view_frames(cameras, reference)
        out: dict[str, np.ndarray] = {}
        if "patient_points" in keys:
            out["patient_points"] = self.entity_points(
                subtask.patient, frames, reference.camera, world, geometry[subtask.patient], rng)
        if "target_points" in keys:
            if subtask.target is None:  # rotate: no target (the protocol's zeros)
                out["target_points"] = np.zeros((self.points_per_entity, 3))
                self.status["target"] = "none (rotate)"
            else:
                out["target_points"] = self.entity_points(
                    subtask.target, frames, reference.camera, world, geometry[subtask.target],
                    rng)
        return out

    def _view_frames(self, cameras: FrameSource, reference: RenderedFrame,
                     masks: bool = True, rgb: frozenset[str] = frozenset()
                     ) -> list[RenderedFrame]:
        """One depth (+ mask, for the entities; + RGB for the model views in ``rgb``) render per
        view, in :meth:`_model_views` order (the reference render is reused when it has them)."""
        needs = frozenset({"depth"}) | (frozenset(self.locator.needs) if masks else frozenset())
        frames = []
        for view in self._model_views():
            wanted = needs | ({"rgb"} if view in rgb else frozenset())
            reusable = all(getattr(reference, image) is not None for image in wanted)
            frames.append(reference if reusable and view == DEFAULT_CAMERA else cameras.render(
                wanted, camera=view, mesh_tolerance=self.mesh_tolerance))
        return frames

    def capture(self, cameras: FrameSource, world: WorldState,
                geometry: Mapping[Entity, EntityGeometry], subtask: Subtask | None) -> None:
        """Perceive the entity points now and hand them to the next observation instead of
        fresh ones: ``delay_steps`` of latency (the evaluator has the env call this that many
        steps before each policy call)."""
        reference = cameras.render(frozenset(), camera=DEFAULT_CAMERA)
        self._delayed = self.role_points(cameras, _ENTITY_KEYS, reference, world, geometry,
                                         subtask, self.step_rng(world.step))

    def observe(self, cameras: FrameSource, world: WorldState,
                geometry: Mapping[Entity, EntityGeometry], subtask: Subtask | None,
                keys: frozenset[str]) -> dict[str, Any]:
        """The requested camera/perception keys at ``world``, the state ``cameras`` render
        (``geometry``: the entities' collision boxes; ``subtask``: whose patient and target)."""
        keys = frozenset(keys)
        images = set(keys & _IMAGE_KEYS)
        if keys & _POINT_KEYS and DEFAULT_CAMERA in self._model_views():
            images |= {"depth"} | set(self.locator.needs)
        frame = cameras.render(frozenset(images), camera=DEFAULT_CAMERA,
                               mesh_tolerance=self.mesh_tolerance)
        rng = self.step_rng(world.step)
        out: dict[str, Any] = {}
        for key in keys & _IMAGE_KEYS:
            out[key] = getattr(frame, key)
        if "depth" in out:  # no return (background) is 0 in the observation, inf internally
            out["depth"] = np.where(np.isfinite(out["depth"]), out["depth"], 0.0)
        if "cam_intrinsics" in keys:
            out["cam_intrinsics"] = frame.camera.intrinsics.copy()
        if "cam_extrinsics" in keys:
            out["cam_extrinsics"] = frame.camera.extrinsics.copy()
        if "actor_points" in keys:
            out["actor_points"] = self.actor_points(world, frame.camera)
        # each view rendered once for the entities, the scene and the image policies' cameras
        # (RGB joins the depth draw unless depth comes from decimated meshes, which RGB cannot)
        rgb_keys = {CAMERA_ALIASES[VIEW_RGB_KEYS[k]]: k for k in keys & VIEW_RGB_KEYS.keys()}
        merged = frozenset(rgb_keys) if not self.mesh_tolerance else frozenset()
        views: list[RenderedFrame] | None = None
        if keys & _ENTITY_KEYS:
            if self._delayed is not None:
                out.update({k: v for k, v in self._delayed.items() if k in keys})
                self._delayed = None
            else:
                views = self._view_frames(cameras, frame, rgb=merged)
                out.update(self.role_points(cameras, keys & _ENTITY_KEYS, frame, world,
                                            geometry, subtask, rng, views))
        if "scene_points" in keys:
            if views is None:
                views = self._view_frames(cameras, frame, masks=False, rgb=merged)
            out["scene_points"] = self.scene_cloud(views, frame.camera, rng)
        drawn = dict(zip(self._model_views(), views or (), strict=False))
        for camera, key in sorted(rgb_keys.items()):
            shot = drawn.get(camera)
            out[key] = (shot.rgb if shot is not None and shot.rgb is not None else
                        cameras.render(frozenset({"rgb"}), camera=camera).rgb)
        return out

    def _model_views(self) -> list[str]:
        return list(dict.fromkeys(CAMERA_ALIASES.get(view, view) for view in self.views))


def workspace_points(frame: RenderedFrame) -> np.ndarray:
    """(N, 3) world points of every pixel of ``frame``'s depth inside the workspace box."""
    cam_points = frame.camera.back_project(frame.depth)
    world = frame.camera.camera_to_world(cam_points[np.isfinite(cam_points[:, 2])])
    return world[np.all((world >= WORKSPACE_LOW) & (world <= WORKSPACE_HIGH), axis=1)]


def _visible_in(frame: RenderedFrame, mask: np.ndarray, world: np.ndarray) -> np.ndarray:
    """Which world points this view sees: in the image, on the entity's mask, not occluded."""
    cam = frame.camera.world_to_camera(world)
    seen = np.zeros(len(world), dtype=bool)
    ahead = cam[:, 2] > 1e-6
    if not ahead.any():
        return seen
    uv = frame.camera.project(cam[ahead])
    cols, rows = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside = (cols >= 0) & (cols < mask.shape[1]) & (rows >= 0) & (rows < mask.shape[0])
    index = np.flatnonzero(ahead)[inside]
    rows, cols = rows[inside], cols[inside]
    close = np.abs(frame.depth[rows, cols] - cam[index, 2]) < VISIBILITY_DEPTH_TOLERANCE
    seen[index] = mask[rows, cols] & close
    return seen


def perception_from_spec(spec: PerceptionSpec, **kwargs: Any) -> Perception:
    """The :class:`Perception` a ``--perception`` setting names (``kwargs``: further fields)."""
    return Perception(locator=NoisyOracleLocator(spec.erode_px),
                      noise=PointNoise(spec.dropout, spec.jitter_std),
                      views=spec.views or DEFAULT_VIEWS, delay_steps=spec.delay_steps,
                      refresh_share=spec.refresh_share,
                      mesh_tolerance=spec.mesh_tolerance_mm / 1000, **kwargs)
