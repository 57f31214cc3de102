"""Generating and validating scene sets: draw placements, settle them in the simulator, check.

``comani scenes --suite S`` draws the suite's matched initial states with a seeded generator and
stores them (:mod:`comani.sim.scene_sets` owns the file format and loading). Validation of a
candidate scene (all must pass, else the candidate is redrawn):

* footprints (collision boxes, rotated by yaw) do not overlap, with ``FOOTPRINT_MARGIN``;
* after settling for ``SETTLE_STEPS`` control steps with the robot holding its home pose,
  nothing penetrates, no object touches another, everything is at rest, upright and within
  ``MAX_SETTLE_SHIFT`` of where it was placed;
* the lane to the right (-y) of every target is free of other objects (room for the patient);
* no goal of any task of the suite is already true (``comani.checkers.predicates``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from comani.sim.layout import LANE_WIDTH, LAYOUTS, sample_placements
from comani.sim.model_index import POSED_ENTITIES
from comani.sim.rotations import matrix_to_rotvec, quat_to_matrix
from comani.sim.scene_sets import SCENE_VERSION, SceneFileError, SceneSet, SceneState
from comani.sim.state import EntityGeometry, Pose, WorldState
from comani.tasks.registry import suite_tasks
from comani.tasks.vocabulary import SCENE_OBJECTS, Entity, Suite

if TYPE_CHECKING:
    from comani.sim.env import CoManiEnv

DEFAULT_COUNT = 50
SETTLE_STEPS = 20  # 1 s at 20 Hz
FOOTPRINT_MARGIN = 0.015  # metres between collision boxes at placement
MAX_SETTLE_SHIFT = 0.01  # metres an object may move while settling
MAX_REST_SPEED = 0.01  # m/s (and rad/s) after settling
MAX_TILT = np.deg2rad(5.0)
MAX_PENETRATION = 0.003  # metres
#: The entities that "on"/"right of" refer to; each keeps a free lane on its right.
TARGETS = (Entity.WOODEN_CABINET, Entity.STOVE, Entity.PLATE)


def _footprint_corners(placement: np.ndarray, geometry: EntityGeometry) -> np.ndarray:
    """(4, 2) xy corners of an upright object's collision box at ``placement``."""
    rot = quat_to_matrix(placement[3:7])[:2, :2]
    half = geometry.half_extents[:2]
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half + geometry.center[:2]
    return local @ rot.T + placement[:2]


def _separated(a: np.ndarray, b: np.ndarray, margin: float) -> bool:
    """Separating-axis test for two convex quads (with a margin)."""
    for quad in (a, b):
        for i in range(4):
            edge = quad[(i + 1) % 4] - quad[i]
            axis = np.array([-edge[1], edge[0]]) / (np.linalg.norm(edge) + 1e-12)
            pa, pb = a @ axis, b @ axis
            if pa.max() + margin <= pb.min() or pb.max() + margin <= pa.min():
                return True
    return False


def placement_geometry(geometry: dict[Entity, EntityGeometry]) -> dict[Entity, EntityGeometry]:
    """Boxes for placement: the stove's box grown to include its knob (a separate entity)."""
    stove, knob = geometry[Entity.STOVE], geometry[Entity.STOVE_KNOB]
    low = np.minimum(stove.center - stove.half_extents, knob.center - knob.half_extents)
    high = np.maximum(stove.center + stove.half_extents, knob.center + knob.half_extents)
    out = dict(geometry)
    out[Entity.STOVE] = EntityGeometry((low + high) / 2, (high - low) / 2)
    return out


def footprint_overlaps(
    placements: dict[Entity, np.ndarray], geometry: dict[Entity, EntityGeometry],
    margin: float = FOOTPRINT_MARGIN,
) -> list[tuple[Entity, Entity]]:
    """Pairs of objects whose upright footprints (the stove's including its knob) overlap."""
    geometry = placement_geometry(geometry)
    corners = {e: _footprint_corners(p, geometry[e]) for e, p in placements.items()}
    names = list(corners)
    return [
        (a, b) for i, a in enumerate(names) for b in names[i + 1 :]
        if not _separated(corners[a], corners[b], margin)
    ]


def _world_box(pose: Pose, geometry: EntityGeometry) -> tuple[np.ndarray, np.ndarray]:
    """World-frame axis-aligned (min, max) of an entity's collision box."""
    rot = quat_to_matrix(pose.quat)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    points = (geometry.center + corners * geometry.half_extents) @ rot.T + pose.pos
    return points.min(0), points.max(0)


def right_lane_blockers(world: WorldState, geometry: dict[Entity, EntityGeometry]) -> list[str]:
    """Objects standing in the free lane (``LANE_WIDTH`` along -y) right of each target."""
    problems = []
    for target in TARGETS:
        low, high = _world_box(world.poses[target], geometry[target])
        lane_low = np.array([low[0], low[1] - LANE_WIDTH])
        lane_high = np.array([high[0], low[1]])
        for other in SCENE_OBJECTS:
            if other is target:
                continue
            o_low, o_high = _world_box(world.poses[other], geometry[other])
            if np.all(o_low[:2] < lane_high) and np.all(o_high[:2] > lane_low):
                problems.append(f"{other.value} blocks the lane right of {target.value}")
    return problems


def _goal_checker() -> Callable | None:
    """``comani.checkers.predicates.goal_satisfied`` once it exists, else None."""
    try:
        from comani.checkers.predicates import goal_satisfied
    except ImportError:
        return None
    return goal_satisfied


def satisfied_goals(suite: Suite, world: WorldState, geometry: dict[Entity, EntityGeometry],
                    checker: Callable) -> list[str]:
    """Labels of the suite's (sub)tasks whose goal already holds in ``world``."""
    out = []
    for task in suite_tasks(suite):
        for number, subtask in enumerate(task.subtasks):
            verdict = checker(subtask, world, geometry, initial=world)
            if getattr(verdict, "ok", verdict):  # a checkers Verdict, or a plain bool
                out.append(f"{task.label} subtask {number}: {subtask.instruction}")
    return out


def settle_problems(env: CoManiEnv, placed: dict[Entity, np.ndarray]) -> list[str]:
    """Physical checks on the env's current (settled) state against the placement."""
    problems = []
    data = env.data
    for entity in SCENE_OBJECTS:
        pose = env.entity_pose(entity)
        shift = float(np.linalg.norm(pose.pos - placed[entity][:3]))
        if shift > MAX_SETTLE_SHIFT:
            problems.append(f"{entity.value} moved {shift:.3f} m while settling")
        up = quat_to_matrix(pose.quat)[:, 2]
        if np.arccos(np.clip(up[2], -1.0, 1.0)) > MAX_TILT:
            problems.append(f"{entity.value} tilted")
        dof = env.index.free_dof[entity]
        if np.abs(data.qvel[dof : dof + 6]).max() > MAX_REST_SPEED:
            problems.append(f"{entity.value} is not at rest")
    for i in range(data.ncon):
        contact = data.contact[i]
        if contact.dist < -MAX_PENETRATION:
            problems.append(f"penetration {-contact.dist:.4f} m")
            break
    for a, b in env.contacts():
        if "table" not in (a, b) and {a, b} != {"stove", "stove_knob"}:
            problems.append(f"{a} touches {b}")
    return problems


def settle(env: CoManiEnv, placements: dict[Entity, np.ndarray], knob: float,
           steps: int = SETTLE_STEPS) -> None:
    """Place everything and let it come to rest while the robot holds its home pose."""
    env.apply_placements(placements, knob)
    pos, rot = env.tcp_pose()
    hold = np.concatenate([pos, matrix_to_rotvec(rot), [-1.0]])
    if env.control != "absolute":
        hold = np.array([0, 0, 0, 0, 0, 0, -1.0])
    for _ in range(steps):
        env.step(hold)


def generate_scene_set(
    env: CoManiEnv,
    count: int = DEFAULT_COUNT,
    seed: int = 0,
    *,
    goal_check: bool | None = None,
    max_tries: int = 50,
    progress: Callable[[int], None] | None = None,
) -> SceneSet:
    """Draw, settle and validate ``count`` initial states for ``env.suite``.

    ``goal_check=None`` uses the checkers' goal predicates when they are importable;
    ``True`` insists on them; ``False`` skips that validation (recorded in the file).
    """
    suite = env.suite
    layout = LAYOUTS[suite]
    checker = _goal_checker() if goal_check is not False else None
    if goal_check and checker is None:
        raise SceneFileError(
            "goal_check=True needs comani.checkers.predicates.goal_satisfied, which is not "
            "importable yet; pass goal_check=False (or --no-goal-check) to skip that validation"
        )
    rng = np.random.default_rng([seed, list(Suite).index(suite)])
    states: list[SceneState] = []
    rejected: dict[str, int] = {}
    while len(states) < count:
        for _ in range(max_tries):
            placements, knob = sample_placements(layout, env.geometry, rng)
            overlaps = footprint_overlaps(placements, env.geometry)
            if overlaps:
                rejected["footprint overlap"] = rejected.get("footprint overlap", 0) + 1
                continue
            settle(env, placements, knob)
            world = env.world_state()
            problems = settle_problems(env, placements)
            problems += right_lane_blockers(world, env.geometry)
            if checker is not None:
                problems += [f"goal already true: {g}" for g in
                             satisfied_goals(suite, world, env.geometry, checker)]
            if problems:
                for problem in problems:
                    key = problem.split(":")[0]
                    rejected[key] = rejected.get(key, 0) + 1
                continue
            poses = {e: world.poses[e] for e in SCENE_OBJECTS}
            states.append(SceneState(len(states), poses, float(world.knob_angle)))
            break
        else:
            raise SceneFileError(
                f"no valid scene in {max_tries} draws for state {len(states)} of {suite.title}; "
                f"rejections so far: {rejected}. Widen the regions in comani/sim/layout.py."
            )
        if progress is not None:
            progress(len(states))
    meta = {
        "generator": "comani.sim.scenes.generate_scene_set",
        "settle_steps": SETTLE_STEPS,
        "goal_check": checker is not None,
        "rejections": rejected,
        "layout": "comani.sim.layout.LAYOUTS",
        "entities": [e.value for e in POSED_ENTITIES],
    }
    return SceneSet(suite, seed, tuple(states), SCENE_VERSION, meta)


def validate_scene_set(env: CoManiEnv, scene_set: SceneSet, goal_check: bool | None = None,
                       progress: Callable[[int], None] | None = None) -> dict[int, list[str]]:
    """Re-check stored states: reset to each, step the hold action briefly, list problems."""
    checker = _goal_checker() if goal_check is not False else None
    failures: dict[int, list[str]] = {}
    for state in scene_set.states:
        placements = state.placements()
        settle(env, placements, state.knob_angle, steps=5)
        world = env.world_state()
        problems = settle_problems(env, placements) + right_lane_blockers(world, env.geometry)
        if checker is not None:
            problems += [f"goal already true: {g}" for g in
                         satisfied_goals(scene_set.suite, world, env.geometry, checker)]
        if problems:
            failures[state.index] = problems
        if progress is not None:
            progress(state.index + 1)
    return failures
