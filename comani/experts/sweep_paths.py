"""Sweep path planning: where a "right of" push should end, and the straight legs that get the
pushed object there without touching anything else (a shortest path on a table grid)."""

from __future__ import annotations

import heapq
import itertools

import numpy as np

from comani.checkers.predicates import box_center, box_corners
from comani.checkers.thresholds import THRESHOLDS
from comani.experts.grasps import ENTITY_BOXES, footprint_clearance
from comani.sim.state import Pose
from comani.tasks.vocabulary import Entity

#: A "right of" sweep pushes to the nearest spot the checker accepts with this much to spare on
#: every bound (pushing stops within PUSH_TOLERANCE and the object slides on a little), searched
#: on a grid of this step: the shortest push, where a put's spot (deep in the lane) would make it
#: detour round the front-row objects and the knob.
SWEEP_GOAL_MARGIN = 0.03
SWEEP_GOAL_GRID = 0.01
#: ... and trades push length for up to this much more margin, metre for metre (a pushed box
#: turns and drifts sideways by a few centimetres).
SWEEP_GOAL_EXTRA_MARGIN = 0.04
#: Table area the push planner may use (x range, y range), its grid step, and the clearance
#: it keeps between the pushed object and every other object.
PUSH_AREA = ((-0.33, 0.30), (-0.52, 0.52))
#: Footprint radius of each pushable patient (the bowl is round, the cheese a box).
PUSH_RADIUS: dict[Entity, float] = {Entity.BOWL: 0.056, Entity.CREAM_CHEESE: 0.046}
#: Objects a push must never touch even when the movable ones wall the patient in.
PUSH_FIXTURES = (Entity.STOVE, Entity.STOVE_KNOB, Entity.WOODEN_CABINET, Entity.PLATE)
PUSH_GRID = 0.015
PUSH_MARGIN = 0.012
#: ... and the clearance a push path (and the straight push a goal is picked for) keeps where
#: it can: a pushed box drifts sideways by a few centimetres, and one that grazes an object is
#: deflected along it (the plate steered the cheese away from the stove).
PUSH_PATH_MARGIN = 0.035
#: ... unless that makes the path longer than this (a detour costs its own turns and drift).
PUSH_ROOMY_DETOUR = 0.10
#: ... except within this distance of the path's start and goal.
PUSH_END_ZONE = 0.04


def nearest_right_of_spot(poses: dict[Entity, Pose], patient: Entity, target: Entity
                           ) -> np.ndarray:
    """The table spot nearest the patient where "patient right of target" holds with
    ``SWEEP_GOAL_MARGIN`` to spare and the patient touches nothing else (push clearance)."""
    corners = box_corners(poses[target], ENTITY_BOXES[target])
    edge, x_lo, x_hi = corners[:, 1].min(), corners[:, 0].min(), corners[:, 0].max()
    margin, step = SWEEP_GOAL_MARGIN, SWEEP_GOAL_GRID
    ys = np.arange(edge - THRESHOLDS.right_min_margin - margin,
                   edge - THRESHOLDS.right_max_distance + margin, -step)
    xs = np.arange(x_lo - THRESHOLDS.right_x_slack + margin,
                   x_hi + THRESHOLDS.right_x_slack - margin + 1e-9, step)
    grid = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    here = box_center(poses[patient], ENTITY_BOXES[patient])[:2]
    cost = np.linalg.norm(grid - here, axis=1) - sum(
        np.minimum(spare - margin, SWEEP_GOAL_EXTRA_MARGIN)
        for spare in right_of_spares(grid, poses, target))
    others = [e for e in ENTITY_BOXES if e is not patient]
    spots = [spot for spot in grid[np.argsort(cost)] if is_free(spot, poses, patient, others)]
    if not spots:
        raise RuntimeError(f"no free table spot right of the {target.phrase} for the "
                           f"{patient.phrase}: every candidate touches another object")
    # Prefer one straight push (a detour's turn costs a re-approach and drifts the object),
    # roomy if one is.
    straight = (spot for margin in (PUSH_PATH_MARGIN, PUSH_MARGIN) for spot in spots
                if is_clear_line(here, spot, poses, patient, others, ends=(here, spot),
                                  margin=margin))
    return next(straight, spots[0])


def right_of_spares(points: np.ndarray, poses: dict[Entity, Pose], target: Entity
                     ) -> tuple[np.ndarray, np.ndarray]:
    """How far inside the "right of target" checker's x (depth) and y bounds each centre of
    ``points`` (N, 2) lies; negative: outside."""
    corners = box_corners(poses[target], ENTITY_BOXES[target])
    edge, x_lo, x_hi = corners[:, 1].min(), corners[:, 0].min(), corners[:, 0].max()
    beyond = edge - points[:, 1]
    spare_y = np.minimum(beyond - THRESHOLDS.right_min_margin,
                         THRESHOLDS.right_max_distance - beyond)
    spare_x = np.minimum(points[:, 0] - (x_lo - THRESHOLDS.right_x_slack),
                         x_hi + THRESHOLDS.right_x_slack - points[:, 0])
    return spare_x, spare_y


def is_free(point: np.ndarray, poses: dict[Entity, Pose], patient: Entity,
             others: list[Entity], ends: tuple[np.ndarray, ...] = (),
             margin: float = PUSH_MARGIN) -> bool:
    """The pushed patient centred at ``point`` keeps ``margin`` from every one of ``others``
    (anywhere within ``PUSH_END_ZONE`` of ``ends`` it may come closer)."""
    if any(np.linalg.norm(point - end) < PUSH_END_ZONE for end in ends):
        return True
    room = PUSH_RADIUS[patient] + margin
    return all(footprint_clearance(point, poses[e], ENTITY_BOXES[e]) >= room for e in others)


def is_clear_line(a: np.ndarray, b: np.ndarray, poses: dict[Entity, Pose], patient: Entity,
                   others: list[Entity], ends: tuple[np.ndarray, ...],
                   margin: float = PUSH_MARGIN) -> bool:
    """Pushing the patient straight from ``a`` to ``b`` keeps ``margin`` from ``others``."""
    n = max(int(np.linalg.norm(b - a) / (PUSH_GRID / 2)), 2)
    return all(is_free(p, poses, patient, others, ends, margin)
               for p in np.linspace(a, b, n)[1:-1])


def push_path(start: np.ndarray, goal: np.ndarray, poses: dict[Entity, Pose],
               patient: Entity) -> list[np.ndarray]:
    """Waypoints (after ``start``) for pushing the patient to ``goal``: a shortest path on a
    table grid that keeps ``PUSH_MARGIN`` from every other object, shortcut to the fewest
    straight legs; one keeping ``PUSH_PATH_MARGIN`` if that is at most ``PUSH_ROOMY_DETOUR``
    longer. When the movable objects wall the patient in, it may nudge them (only fixtures are
    then avoided)."""
    everything = [e for e in ENTITY_BOXES if e is not patient]
    tight = _grid_path(start, goal, poses, patient, everything, PUSH_MARGIN)
    if tight is None:
        fixtures = [e for e in PUSH_FIXTURES if e is not patient]
        tight = _grid_path(start, goal, poses, patient, fixtures, PUSH_MARGIN)
        return [goal] if tight is None else tight  # walled in: push straight, let it be judged
    roomy = _grid_path(start, goal, poses, patient, everything, PUSH_PATH_MARGIN)
    if roomy is not None and (_path_length(start, roomy)
                              <= _path_length(start, tight) + PUSH_ROOMY_DETOUR):
        return roomy
    return tight


def _path_length(start: np.ndarray, waypoints: list[np.ndarray]) -> float:
    """Length of the push path from ``start`` through ``waypoints``."""
    points = np.array([start, *waypoints])
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def _grid_path(start: np.ndarray, goal: np.ndarray, poses: dict[Entity, Pose],
               patient: Entity, others: list[Entity], margin: float
               ) -> list[np.ndarray] | None:
    xs = np.arange(PUSH_AREA[0][0], PUSH_AREA[0][1] + 1e-9, PUSH_GRID)
    ys = np.arange(PUSH_AREA[1][0], PUSH_AREA[1][1] + 1e-9, PUSH_GRID)
    ends = (start, goal)  # the ends may sit closer to a neighbour (the goal hugs its target)

    def free(point: np.ndarray) -> bool:
        return is_free(point, poses, patient, others, ends, margin)

    def visible(a: np.ndarray, b: np.ndarray) -> bool:
        return is_clear_line(a, b, poses, patient, others, ends, margin)

    if visible(start, goal):
        return [goal]
    grid = np.array([[free(np.array([x, y])) for y in ys] for x in xs])
    def cell(p: np.ndarray) -> tuple[int, int]:
        return (int(np.clip(round((p[0] - xs[0]) / PUSH_GRID), 0, len(xs) - 1)),
                int(np.clip(round((p[1] - ys[0]) / PUSH_GRID), 0, len(ys) - 1)))

    source, sink = cell(start), cell(goal)
    grid[source] = grid[sink] = True
    # Dijkstra over the 8-connected grid.
    best = {source: 0.0}
    parent: dict[tuple[int, int], tuple[int, int]] = {}
    frontier = [(0.0, source)]
    while frontier:
        cost, node = heapq.heappop(frontier)
        if node == sink:
            break
        if cost > best[node]:
            continue
        for dx, dy in itertools.product((-1, 0, 1), repeat=2):
            nxt = (node[0] + dx, node[1] + dy)
            if (dx, dy) == (0, 0) or not (0 <= nxt[0] < len(xs) and 0 <= nxt[1] < len(ys)):
                continue
            if not grid[nxt]:
                continue
            new = cost + float(np.hypot(dx, dy))
            if new < best.get(nxt, np.inf):
                best[nxt], parent[nxt] = new, node
                heapq.heappush(frontier, (new, nxt))
    if sink not in best:
        return None
    cells = [sink]
    while cells[-1] != source:
        cells.append(parent[cells[-1]])
    points = [start, *[np.array([xs[i], ys[j]]) for i, j in reversed(cells[1:-1])], goal]
    # Shortcut: from each kept point jump to the farthest visible one.
    legs, here = [], 0
    while here < len(points) - 1:
        jump = next(k for k in range(len(points) - 1, here, -1)
                    if k == here + 1 or visible(points[here], points[k]))
        legs.append(points[jump])
        here = jump
    return legs
