"""Episode replays as rerun recordings (``.rrd``): write during a rollout, open or export later.

A :class:`ReplayRecorder` is the ``recorder`` that ``run_episode`` calls once per control step
with ``log_step(step, obs, world, policy_out)``. It logs, on the ``step`` timeline:

* ``camera/rgb``: the camera frame (JPEG-encoded, so a 1500-step episode stays a few MB);
* ``world/objects``, ``world/eef``: object and TCP positions from the world state;
* ``world/points/{actor,patient,target}``: the entity points the policy saw, moved to the world
  frame with ``cam_extrinsics`` when the observation has it;
* ``world/predicted``: the predicted trajectory (positions of the last action chunk);
* ``plots/progress``: the policy's predicted subtask progress;
* ``predicates/<name>``: goal-predicate states (0/1) when a ``predicates`` function is given.

Written with rerun-sdk 0.22 (the last release that allows numpy<2): ``rr.new_recording`` +
``rr.save(path, recording=...)``, ``rr.set_time_sequence``, ``rr.Scalar``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from comani.errors import CoManiError
from comani.sim.state import EntityGeometry, WorldState
from comani.tasks import Entity, Task

TIMELINE = "step"
RGB_ENTITY = "camera/rgb"
POINT_COLORS = {"actor": (230, 60, 60), "patient": (60, 120, 230), "target": (60, 200, 90)}
#: What a predicate function returns for one world state: name -> holds?
PredicateFn = Callable[[WorldState], Mapping[str, bool]]


class ReplayError(CoManiError, ValueError):
    """A replay cannot be found, read or exported."""


class ReplayRecorder:
    """Streams one episode to an ``.rrd`` file (the rollout's ``recorder``)."""

    def __init__(self, path: Path, *, title: str = "", predicates: PredicateFn | None = None,
                 absolute_actions: bool = True) -> None:
        import rerun as rr

        self._rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._predicates = predicates
        self._absolute_actions = absolute_actions
        self._closed = False
        self._rec = rr.new_recording("comani", recording_id=self.path.stem)
        rr.save(self.path, recording=self._rec)
        if title:
            rr.log("episode", rr.TextDocument(title), static=True, recording=self._rec)

    def log_step(self, step: int, obs: Mapping[str, Any], world: WorldState | None,
                 policy_out: Mapping[str, Any] | None) -> None:
        rr, rec = self._rr, self._rec
        rr.set_time_sequence(TIMELINE, int(step), recording=rec)
        if "rgb" in obs:
            rr.log(RGB_ENTITY, rr.EncodedImage(contents=_jpeg(np.asarray(obs["rgb"])),
                                               media_type="image/jpeg"), recording=rec)
        to_world = np.asarray(obs["cam_extrinsics"], float) if "cam_extrinsics" in obs else None
        for role, color in POINT_COLORS.items():
            points = obs.get(f"{role}_points")
            if points is not None:
                points = _transform(np.asarray(points, float).reshape(-1, 3), to_world)
                rr.log(f"world/points/{role}", rr.Points3D(points, colors=color, radii=0.004),
                       recording=rec)
        if world is not None:
            self._log_world(world)
        if policy_out is not None:
            self._log_policy(obs, world, policy_out)

    def _log_world(self, world: WorldState) -> None:
        rr, rec = self._rr, self._rec
        names = [entity.value for entity in world.poses]
        positions = np.array([pose.pos for pose in world.poses.values()], float).reshape(-1, 3)
        rr.log("world/objects", rr.Points3D(positions, labels=names, radii=0.01), recording=rec)
        rr.log("world/eef", rr.Points3D([world.eef.pos], colors=(250, 200, 0), radii=0.012),
               recording=rec)
        rr.log("plots/knob_angle", rr.Scalar(float(world.knob_angle)), recording=rec)
        if self._predicates is not None:
            for name, holds in self._predicates(world).items():
                rr.log(f"predicates/{name}", rr.Scalar(float(bool(holds))), recording=rec)

    def _log_policy(self, obs: Mapping[str, Any], world: WorldState | None,
                    policy_out: Mapping[str, Any]) -> None:
        rr, rec = self._rr, self._rec
        actions = np.asarray(policy_out.get("actions", np.zeros((0, 7))), float)
        if (actions.ndim == 2 and len(actions) and actions.shape[1] >= 3
                and np.all(np.isfinite(actions[:, :3]))):
            positions = actions[:, :3]
            if not self._absolute_actions:  # deltas: chain them from the current TCP
                start = world.eef.pos if world is not None else np.asarray(obs["eef_pos"], float)
                positions = start + np.cumsum(positions, axis=0)
            rr.log("world/predicted", rr.LineStrips3D([positions], colors=(250, 120, 0)),
                   recording=rec)
        progress = policy_out.get("progress")
        if progress is not None and np.isfinite(float(np.asarray(progress).reshape(-1)[0])):
            rr.log("plots/progress", rr.Scalar(float(np.asarray(progress).reshape(-1)[0])),
                   recording=rec)

    def close(self) -> None:
        """Flush and detach the file; safe to call twice (the rollout and the runner both may)."""
        if self._closed:
            return
        self._closed = True
        self._rec.flush(blocking=True)
        self._rr.disconnect(recording=self._rec)


class GoalPredicates:
    """Each subtask's goal predicate (the checkers' ``goal_satisfied``) as a per-step signal.

    Named ``<k>_<action>_<patient>_<modifier>_<target>``; judged against the episode's first
    state and the previous step, as the completion tracker does.
    """

    def __init__(self, task: Task, geometry: Mapping[Entity, EntityGeometry]) -> None:
        self.task = task
        self.geometry = geometry
        self.names = [f"{k}_{s.action.value}_{s.patient.value}_{s.modifier.value}"
                      + (f"_{s.target.value}" if s.target else "")
                      for k, s in enumerate(task.subtasks)]
        self._initial: WorldState | None = None
        self._previous: WorldState | None = None

    def __call__(self, world: WorldState) -> dict[str, bool]:
        from comani.checkers import goal_satisfied

        self._initial = self._initial or world
        states = {
            name: goal_satisfied(subtask, world, self.geometry, initial=self._initial,
                                 previous=self._previous).ok
            for name, subtask in zip(self.names, self.task.subtasks, strict=True)
        }
        self._previous = world
        return states


class EpisodeReplay:
    """A recorder for one episode that decides at the end whether its file is kept.

    ``--record failures`` cannot know the outcome in advance, so the episode is written to a
    hidden partial file and renamed into place only if it is to be kept.
    """

    def __init__(self, final_path: Path, *, keep: str, **recorder_kwargs: Any) -> None:
        if keep not in ("all", "failures"):
            raise ReplayError(f"unknown record mode {keep!r}; choose one of: all, failures")
        self.final_path = Path(final_path)
        self.keep = keep
        partial = self.final_path.with_name(f".{self.final_path.stem}.partial.rrd")
        self.recorder = ReplayRecorder(partial, **recorder_kwargs)

    def finish(self, success: bool) -> Path | None:
        """Close the recording; return the kept file, or None when it was discarded."""
        self.recorder.close()
        if self.keep == "failures" and success:
            self.recorder.path.unlink(missing_ok=True)
            return None
        os.replace(self.recorder.path, self.final_path)
        return self.final_path


def replay_name(suite: str, paper_index: int, init_index: int, switch: str = "es") -> str:
    """``mod-03-init5.rrd`` (paper index, as everywhere a person reads a task number).

    Self-switching runs may share a directory with ES runs, so they get an ``-ss`` suffix.
    """
    suffix = "" if switch == "es" else f"-{switch}"
    return f"{suite}-{paper_index:02d}-init{init_index}{suffix}.rrd"


# ------------------------------------------------------------------------------------------
# Reading replays back
# ------------------------------------------------------------------------------------------

def read_frames(path: Path) -> list[tuple[int, np.ndarray]]:
    """(step, RGB uint8 image) for every camera frame in a replay, in step order."""
    import cv2
    import rerun as rr

    if not Path(path).exists():
        raise ReplayError(f"no replay file {path}")
    try:
        recording = rr.dataframe.load_recording(str(path))
        table = recording.view(index=TIMELINE, contents=f"/{RGB_ENTITY}").select().read_all()
    except Exception as exc:  # rerun raises bare RuntimeErrors for files it cannot decode
        raise ReplayError(f"{path} is not a readable rerun replay ({exc}); pass an .rrd written "
                          "by `comani evaluate --record`") from None
    blob_column = f"/{RGB_ENTITY}:Blob"
    if table.num_rows == 0 or blob_column not in table.column_names:
        raise ReplayError(f"{path} has no camera frames (was the episode run without a camera?)")
    frames = []
    steps = table.column(TIMELINE).to_pylist()
    for step, blobs in zip(steps, table.column(blob_column).to_pylist(), strict=True):
        if not blobs:
            continue
        image = cv2.imdecode(np.asarray(blobs[0], dtype=np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise ReplayError(f"{path}: the camera frame at step {step} is not a readable JPEG")
        frames.append((int(step), image[:, :, ::-1]))
    return frames


def export_frames(path: Path, out: Path, *, fps: int = 20, sheet_frames: int = 8) -> Path:
    """Write a replay's camera frames to ``out``: an ``.mp4`` video or a ``.png`` contact sheet
    of ``sheet_frames`` evenly spaced frames (for papers and issue reports)."""
    import cv2

    frames = [image for _, image in read_frames(path)]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    suffix = out.suffix.lower()
    if suffix == ".mp4":
        height, width = frames[0].shape[:2]
        writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
        try:
            for image in frames:
                writer.write(np.ascontiguousarray(image[:, :, ::-1]))
        finally:
            writer.release()
    elif suffix == ".png":
        picks = np.linspace(0, len(frames) - 1, num=min(sheet_frames, len(frames))).round()
        sheet = np.concatenate([frames[int(i)] for i in picks], axis=1)
        if not cv2.imwrite(str(out), np.ascontiguousarray(sheet[:, :, ::-1])):
            raise ReplayError(f"could not write {out}")
    else:
        raise ReplayError(f"cannot export to {out.name!r}; use a .mp4 or .png file name")
    return out


def open_viewer(path: Path) -> subprocess.Popen[bytes]:
    """Spawn the rerun viewer on a replay (returns at once; the viewer keeps running)."""
    if not Path(path).exists():
        raise ReplayError(f"no replay file {path}")
    beside_python = Path(sys.executable).with_name("rerun")
    viewer = str(beside_python) if beside_python.exists() else shutil.which("rerun")
    if viewer is None:
        raise ReplayError("the rerun viewer is not installed; pip install rerun-sdk==0.22.1")
    return subprocess.Popen([viewer, str(path)])


def _jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    import cv2

    ok, encoded = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]),
                               [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ReplayError(f"could not encode a camera frame of shape {rgb.shape}")
    return encoded.tobytes()


def _transform(points: np.ndarray, to_world: np.ndarray | None) -> np.ndarray:
    if to_world is None:
        return points
    return points @ to_world[:3, :3].T + to_world[:3, 3]
