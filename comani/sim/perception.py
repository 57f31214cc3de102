"""Oracle perception: entity points from depth + segmentation, gripper keypoints from the robot.

For each step the default camera renders depth and (for the oracle) segmentation; an
:class:`EntityLocator` turns "the bowl" into a pixel mask, the masked pixels are back-projected to
3D in the camera frame (OpenCV axes, see ``comani.sim.camera``) and 32 of them are sampled per
entity. The actor is the six gripper keypoints of ``comani.sim.keypoints``, instantiated from the
TCP pose and finger opening and expressed in the same camera frame.

The locator is pluggable so a learned segmenter/tracker (SAM-style) can replace the oracle;
:class:`NoisyOracleLocator` plus :class:`PointNoise` degrade the oracle for robustness studies.

Occlusion: when an entity has no visible pixel (hidden by the arm, or out of view), the points
of its last visible frame are reused (:attr:`Perception.status` says so, with the age in steps).
If it has never been seen in this episode, points are sampled on its collision box from the
simulator pose (privileged; reported as ``"box"``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from comani.sim.camera import CameraModel, RenderedFrame, render_frame
from comani.sim.keypoints import gripper_keypoints
from comani.sim.model_index import OWNER_ID
from comani.sim.rotations import quat_to_matrix
from comani.sim.scene import TABLE_TOP_Z
from comani.tasks.registry import Subtask
from comani.tasks.vocabulary import Entity

if TYPE_CHECKING:
    from comani.sim.env import CoManiEnv

POINTS_PER_ENTITY = 32
SCENE_POINTS = 1024
#: World box that ``scene_points`` are cropped to (the table workspace, table surface excluded).
WORKSPACE_LOW = np.array([-0.45, -0.62, TABLE_TOP_Z + 0.005])
WORKSPACE_HIGH = np.array([0.45, 0.62, TABLE_TOP_Z + 0.60])
_IMAGE_KEYS = frozenset({"rgb", "depth", "segmentation"})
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
    """The last points seen of an entity, to fill in while it is occluded."""

    points: np.ndarray
    step: int


@dataclass
class Perception:
    """Turns renders into the protocol's point observations for the current subtask."""

    locator: EntityLocator = field(default_factory=OracleLocator)
    noise: PointNoise = field(default_factory=PointNoise)
    points_per_entity: int = POINTS_PER_ENTITY
    scene_points: int = SCENE_POINTS
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    subtask: Subtask | None = None
    #: Where each role's points came from last time: "seen", "reused (k steps)", or "box".
    status: dict[str, str] = field(default_factory=dict)
    _tracks: dict[Entity, EntityTrack] = field(default_factory=dict)

    def reset(self) -> None:
        self._tracks.clear()
        self.status.clear()
        self.locator.reset()

    def set_subtask(self, subtask: Subtask) -> None:
        self.subtask = subtask

    def entity_points(self, env: CoManiEnv, entity: Entity, frame: RenderedFrame) -> np.ndarray:
        """(N, 3) camera-frame points on ``entity``; reuses the last ones while it is hidden."""
        mask = self.locator.locate(entity, frame)
        pixels = np.argwhere(mask & np.isfinite(frame.depth))
        if len(pixels):
            chosen = self.rng.choice(len(pixels), self.points_per_entity,
                                     replace=len(pixels) < self.points_per_entity)
            points = frame.camera.back_project(frame.depth, pixels[chosen])
            points = self.noise.apply(points, self.rng)
            self._tracks[entity] = EntityTrack(points, env.step_count)
            self.status[entity.value] = "seen"
            return points
        track = self._tracks.get(entity)
        if track is not None:
            self.status[entity.value] = f"reused ({env.step_count - track.step} steps)"
            return track.points.copy()
        self.status[entity.value] = "box"
        return self._box_points(env, entity, frame.camera)

    def _box_points(self, env: CoManiEnv, entity: Entity, camera: CameraModel) -> np.ndarray:
        """Points on the entity's collision box from the simulator pose (never-seen fallback)."""
        geometry = env.geometry[entity]
        pose = env.entity_pose(entity)
        local = self.rng.uniform(-1.0, 1.0, (self.points_per_entity, 3))
        face = self.rng.integers(0, 3, self.points_per_entity)
        local[np.arange(len(local)), face] = np.sign(local[np.arange(len(local)), face])
        body = geometry.center + local * geometry.half_extents
        world = body @ quat_to_matrix(pose.quat).T + pose.pos
        return camera.world_to_camera(world)

    def actor_points(self, env: CoManiEnv, camera: CameraModel) -> np.ndarray:
        pos, rot = env.tcp_pose()
        return camera.world_to_camera(gripper_keypoints(pos, rot, env.gripper_opening()))

    def scene_cloud(self, frame: RenderedFrame) -> np.ndarray:
        """(scene_points, 3) camera-frame points of everything inside the workspace box."""
        cam_points = frame.camera.back_project(frame.depth)
        finite = np.isfinite(cam_points[:, 2])
        cam_points = cam_points[finite]
        world = frame.camera.camera_to_world(cam_points)
        inside = np.all((world >= WORKSPACE_LOW) & (world <= WORKSPACE_HIGH), axis=1)
        cam_points = cam_points[inside]
        if len(cam_points) == 0:
            return np.zeros((self.scene_points, 3))
        chosen = self.rng.choice(len(cam_points), self.scene_points,
                                 replace=len(cam_points) < self.scene_points)
        return cam_points[chosen]

    def observe(self, env: CoManiEnv, keys: frozenset[str]) -> dict[str, Any]:
        """The requested camera/perception keys for the env's current state."""
        images = set(keys & _IMAGE_KEYS)
        if keys & _POINT_KEYS:
            images |= {"depth"} | set(self.locator.needs)
        frame = render_frame(env, frozenset(images))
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
            out["actor_points"] = self.actor_points(env, frame.camera)
        subtask = self.subtask or env.subtask
        if keys & {"patient_points", "target_points"} and subtask is None:
            raise RuntimeError("patient/target points need a subtask: call env.reset(task, k) "
                               "or env.set_subtask(subtask) first")
        if "patient_points" in keys:
            out["patient_points"] = self.entity_points(env, subtask.patient, frame)
        if "target_points" in keys:
            if subtask.target is None:  # rotate: no target (the protocol's zeros)
                out["target_points"] = np.zeros((self.points_per_entity, 3))
                self.status["target"] = "none (rotate)"
            else:
                out["target_points"] = self.entity_points(env, subtask.target, frame)
        if "scene_points" in keys:
            out["scene_points"] = self.scene_cloud(frame)
        return out


def perceive(env: CoManiEnv, keys: frozenset[str]) -> dict[str, Any]:
    """Entry point used by :meth:`CoManiEnv.observe`."""
    return env.perception.observe(env, frozenset(keys))
