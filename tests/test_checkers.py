"""Goal predicates and action-consistency checkers on hand-made world-state trajectories.

Each shortcut a policy could take is rejected with the reason naming the failing condition; the
honest executions are accepted. The scene is a toy one (table top at z = 0); the builders here
are shared with ``test_completion.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from comani.checkers import THRESHOLDS, goal_satisfied, judge
from comani.checkers.predicates import signed_yaw, tilt
from comani.sim.state import TABLE, EntityGeometry, Pose, WorldState
from comani.tasks import Entity, parse_instruction

UPRIGHT = np.array([1.0, 0.0, 0.0, 0.0])


def box(hx: float, hy: float, hz: float) -> EntityGeometry:
    return EntityGeometry(np.zeros(3), np.array([hx, hy, hz]))


#: Toy collision boxes (body origin at the box centre).
GEOMETRY = {
    Entity.BOWL: box(0.06, 0.06, 0.03),
    Entity.PLATE: box(0.10, 0.10, 0.01),
    Entity.STOVE: box(0.10, 0.10, 0.05),
    Entity.WOODEN_CABINET: box(0.10, 0.15, 0.20),
    Entity.CREAM_CHEESE: box(0.03, 0.05, 0.02),
    Entity.WINE_BOTTLE: box(0.04, 0.04, 0.15),
    Entity.STOVE_KNOB: box(0.02, 0.02, 0.01),
}
START = {
    Entity.BOWL: np.array([-0.15, 0.30, 0.03]),
    Entity.PLATE: np.array([0.0, 0.10, 0.01]),
    Entity.STOVE: np.array([0.10, -0.20, 0.05]),
    Entity.WOODEN_CABINET: np.array([0.25, 0.40, 0.20]),
    Entity.CREAM_CHEESE: np.array([-0.20, 0.0, 0.02]),
    Entity.WINE_BOTTLE: np.array([-0.25, 0.15, 0.15]),
    Entity.STOVE_KNOB: np.array([0.18, -0.20, 0.11]),
}
#: A bowl position resting on the plate, and one right of the plate (plate right edge y = 0).
BOWL_ON_PLATE = np.array([0.0, 0.10, 0.05])
BOWL_RIGHT_OF_PLATE = np.array([0.0, -0.10, 0.03])


def yaw_quat(angle: float) -> np.ndarray:
    return np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])


def state(step: int, moved: dict[Entity, np.ndarray] | None = None,
          quats: dict[Entity, np.ndarray] | None = None, contacts: set[tuple[str, str]] = (),
          knob: float = 0.0) -> WorldState:
    """A world state: every object at START unless ``moved``; contacts as given, plus every
    object resting on the table that is at its start height."""
    positions = {**START, **(moved or {})}
    quats = quats or {}
    poses = {e: Pose(p.astype(float), quats.get(e, UPRIGHT)) for e, p in positions.items()}
    pairs = set(contacts)
    for e, p in positions.items():
        if e is not Entity.STOVE_KNOB and abs(p[2] - GEOMETRY[e].half_extents[2]) < 1e-6:
            pairs.add((e.value, TABLE))
    return WorldState(step, poses, knob, Pose(np.zeros(3), UPRIGHT), 0.08, frozenset(pairs))


def put_trajectory(patient: Entity, end: np.ndarray, support: str = TABLE,
                   height: float = 0.15, steps: int = 10) -> list[WorldState]:
    """Grasp, lift ``height``, carry, lower onto ``end`` (touching ``support``), release, rest."""
    start = START[patient]
    held = {(patient.value, "gripper")}
    traj = [state(0), state(1, contacts=held)]
    lift = np.array([0.0, 0.0, height])
    up = start + lift
    above_end = end + lift
    for k, pos in enumerate([*np.linspace(start, up, steps), *np.linspace(up, above_end, steps),
                             *np.linspace(above_end, end, steps)[:-1]]):
        traj.append(state(2 + k, {patient: pos}, contacts=held))
    n = len(traj)
    placed = {(patient.value, support)}
    traj.append(state(n, {patient: end}, contacts=held | placed))
    traj += [state(n + 1 + k, {patient: end}, contacts=placed) for k in range(3)]
    return traj


def sweep_trajectory(patient: Entity, end: np.ndarray, steps: int = 20) -> list[WorldState]:
    """Push along the table from START to ``end`` (same height), then let go."""
    start = START[patient]
    pushing = {(patient.value, "gripper")}
    traj = [state(0)]
    traj += [state(1 + k, {patient: p}, contacts=pushing)
             for k, p in enumerate(np.linspace(start, end, steps))]
    n = len(traj)
    return traj + [state(n + k, {patient: end}) for k in range(3)]


def subtask(text: str):
    (graph,) = parse_instruction(text)
    return graph


# ------------------------------------------------------------------------------------------------
# True positives
# ------------------------------------------------------------------------------------------------

def test_put_on_accepted() -> None:
    traj = put_trajectory(Entity.BOWL, BOWL_ON_PLATE, support=Entity.PLATE.value)
    verdict = judge(subtask("Put the bowl on the plate."), traj, GEOMETRY)
    assert verdict.success, verdict.reason
    assert verdict.goal.values["gap"] == pytest.approx(0.0, abs=1e-9)
    assert verdict.action.values["max_rise_off_support"] > THRESHOLDS.put_min_lift


def test_put_right_of_accepted() -> None:
    verdict = judge(subtask("Put the bowl to the right of the plate."),
                    put_trajectory(Entity.BOWL, BOWL_RIGHT_OF_PLATE), GEOMETRY)
    assert verdict.success, verdict.reason
    assert verdict.goal.values["beyond_right_edge"] == pytest.approx(0.10)


def test_sweep_right_of_accepted() -> None:
    verdict = judge(subtask("Sweep the bowl to the right of the plate."),
                    sweep_trajectory(Entity.BOWL, BOWL_RIGHT_OF_PLATE), GEOMETRY)
    assert verdict.success, verdict.reason


def test_knob_turned_right_accepted() -> None:
    traj = [state(0), state(1, knob=0.3), state(2, knob=0.7)]
    verdict = judge(subtask("Rotate the stove knob right."), traj, GEOMETRY)
    assert verdict.success, verdict.reason


def test_cream_cheese_turned_right_accepted() -> None:
    cheese = Entity.CREAM_CHEESE
    traj = [state(k, quats={cheese: yaw_quat(a)}) for k, a in enumerate(np.linspace(0, 0.8, 9))]
    verdict = judge(subtask("Rotate the cream cheese right."), traj, GEOMETRY)
    assert verdict.success, verdict.reason
    assert verdict.goal.values["yaw"] == pytest.approx(0.8)


# ------------------------------------------------------------------------------------------------
# Shortcuts, each rejected for the right reason
# ------------------------------------------------------------------------------------------------

def test_sweeping_when_told_to_put_is_rejected() -> None:
    verdict = judge(subtask("Put the bowl to the right of the plate."),
                    sweep_trajectory(Entity.BOWL, BOWL_RIGHT_OF_PLATE), GEOMETRY)
    assert verdict.goal.ok and not verdict.action.ok and not verdict.success
    assert verdict.sr  # SR counts it, ACSR does not
    assert "never lifted" in verdict.reason


def test_carrying_for_a_sweep_is_rejected() -> None:
    verdict = judge(subtask("Sweep the bowl to the right of the plate."),
                    put_trajectory(Entity.BOWL, BOWL_RIGHT_OF_PLATE), GEOMETRY)
    assert verdict.goal.ok and not verdict.success
    assert "carried, not swept" in verdict.reason
    assert verdict.action.values["max_rise"] == pytest.approx(0.15)


def test_putting_it_left_of_the_target_is_rejected() -> None:
    left_of_plate = np.array([0.0, 0.30, 0.03])  # +y is left; the plate spans y 0.0 .. 0.2
    verdict = judge(subtask("Put the bowl to the right of the plate."),
                    put_trajectory(Entity.BOWL, left_of_plate), GEOMETRY)
    assert not verdict.success
    assert "left of the plate's right edge" in verdict.reason
    assert verdict.goal.values["beyond_right_edge"] == pytest.approx(-0.30)


def test_placing_on_the_wrong_target_is_rejected() -> None:
    on_stove = np.array([0.10, -0.20, 0.13])
    traj = put_trajectory(Entity.BOWL, on_stove, support=Entity.STOVE.value)
    assert judge(subtask("Put the bowl on the stove."), traj, GEOMETRY).success
    verdict = judge(subtask("Put the bowl on the plate."), traj, GEOMETRY)
    assert not verdict.success
    assert "above the plate top" in verdict.reason


def test_beside_the_target_is_not_on_it() -> None:
    beside = np.array([0.0, 0.10 + 0.25, 0.03])  # table height, next to the plate
    verdict = judge(subtask("Put the bowl on the plate."), put_trajectory(Entity.BOWL, beside),
                    GEOMETRY)
    assert not verdict.success and "outside the plate top footprint" in verdict.reason


def test_turning_the_wrong_way_is_rejected() -> None:
    knob = judge(subtask("Rotate the stove knob right."), [state(0), state(1, knob=-0.8)],
                 GEOMETRY)
    assert not knob.success and "wrong way" in knob.reason
    cheese = Entity.CREAM_CHEESE
    traj = [state(k, quats={cheese: yaw_quat(a)}) for k, a in enumerate(np.linspace(0, -0.8, 9))]
    verdict = judge(subtask("Rotate the cream cheese right."), traj, GEOMETRY)
    assert not verdict.success and "wrong way" in verdict.reason


def test_tipping_the_cheese_over_is_rejected() -> None:
    cheese = Entity.CREAM_CHEESE
    tipped = np.array([math.cos(0.2), math.sin(0.2), 0.0, 0.0])  # 23 deg about x
    traj = [state(0), state(1, quats={cheese: yaw_quat(0.8)}), state(2, quats={cheese: tipped})]
    verdict = goal_satisfied(subtask("Rotate the cream cheese right."), traj[-1], GEOMETRY,
                             initial=traj[0])
    assert not verdict.ok and "tilted" in verdict.reason
    assert math.degrees(verdict.values["tilt"]) == pytest.approx(22.9, abs=0.1)


def test_still_held_or_moving_is_not_placed() -> None:
    graph = subtask("Put the bowl on the plate.")
    held = state(5, {Entity.BOWL: BOWL_ON_PLATE},
                 contacts={("bowl", "plate"), ("bowl", "gripper")})
    assert "still held" in goal_satisfied(graph, held, GEOMETRY).reason
    before = state(4, {Entity.BOWL: BOWL_ON_PLATE + np.array([0.02, 0, 0])})
    after = state(5, {Entity.BOWL: BOWL_ON_PLATE}, contacts={("bowl", "plate")})
    moving = goal_satisfied(graph, after, GEOMETRY, previous=before)
    assert not moving.ok and "still moving" in moving.reason
    assert moving.values["speed"] == pytest.approx(0.4)


def test_no_goal_holds_in_the_toy_reset_scene() -> None:
    from comani.tasks import all_tasks

    for task in all_tasks():
        for graph in task.subtasks:
            verdict = goal_satisfied(graph, state(0), GEOMETRY, initial=state(0))
            assert not verdict.ok, f"{task.label}: {verdict.reason}"


def test_rotation_helpers_match_known_angles() -> None:
    start = Pose(np.zeros(3), UPRIGHT)
    assert signed_yaw(start, Pose(np.zeros(3), yaw_quat(0.6))) == pytest.approx(0.6)
    assert signed_yaw(start, Pose(np.zeros(3), yaw_quat(-2.0))) == pytest.approx(-2.0)
    assert tilt(start, Pose(np.zeros(3), yaw_quat(1.0))) == pytest.approx(0.0, abs=1e-9)


def test_missing_inputs_give_actionable_errors() -> None:
    with pytest.raises(ValueError, match="pass initial="):
        goal_satisfied(subtask("Rotate the cream cheese right."), state(0), GEOMETRY)
    with pytest.raises(KeyError, match=r"pass env\.geometry"):
        goal_satisfied(subtask("Put the bowl on the plate."), state(0), {})
