"""Goal predicates and action-consistency checkers on hand-made world-state trajectories.

Each shortcut a policy could take is rejected with the reason naming the failing condition; the
honest executions are accepted. The scene is a toy one (table top at z = 0); the builders here
are shared with ``test_completion.py``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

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
          knob: float = 0.0, pinched: set[str] = (), opening: float = 0.08) -> WorldState:
    """A world state: every object at START unless ``moved``; contacts as given, plus every
    object resting on the table that is at its start height; ``pinched``: the entities between
    the fingers, ``opening`` the finger gap."""
    positions = {**START, **(moved or {})}
    quats = quats or {}
    poses = {e: Pose(p.astype(float), quats.get(e, UPRIGHT)) for e, p in positions.items()}
    pairs = set(contacts)
    for e, p in positions.items():
        if e is not Entity.STOVE_KNOB and abs(p[2] - GEOMETRY[e].half_extents[2]) < 1e-6:
            pairs.add((e.value, TABLE))
    return WorldState(step, poses, knob, Pose(np.zeros(3), UPRIGHT), opening, frozenset(pairs),
                      frozenset(pinched))


def put_trajectory(patient: Entity, end: np.ndarray, support: str = TABLE,
                   height: float = 0.15, steps: int = 10) -> list[WorldState]:
    """Grasp, lift ``height``, carry, lower onto ``end`` (touching ``support``), release, rest."""
    start = START[patient]
    held = {(patient.value, "gripper")}
    grip = {"pinched": {patient.value}, "opening": 0.04}
    traj = [state(0), state(1, contacts=held, **grip)]
    lift = np.array([0.0, 0.0, height])
    up = start + lift
    above_end = end + lift
    for k, pos in enumerate([*np.linspace(start, up, steps), *np.linspace(up, above_end, steps),
                             *np.linspace(above_end, end, steps)[:-1]]):
        traj.append(state(2 + k, {patient: pos}, contacts=held, **grip))
    n = len(traj)
    placed = {(patient.value, support)}
    traj.append(state(n, {patient: end}, contacts=held | placed, **grip))
    traj += [state(n + 1 + k, {patient: end}, contacts=placed) for k in range(3)]
    return traj


def sweep_trajectory(patient: Entity, end: np.ndarray, steps: int = 20) -> list[WorldState]:
    """Push along the table from START to ``end`` (same height), then let go."""
    start = START[patient]
    pushing = {(patient.value, "gripper")}
    traj = [state(0)]
    traj += [state(1 + k, {patient: p}, contacts=pushing, opening=0.001)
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


def at_rest(last: WorldState, steps: int = 2) -> list[WorldState]:
    """``last`` held still for ``steps`` more steps (nothing touching the robot)."""
    return [replace(last, step=last.step + 1 + k) for k in range(steps)]


def test_cream_cheese_turned_right_accepted() -> None:
    cheese = Entity.CREAM_CHEESE
    traj = [state(k, quats={cheese: yaw_quat(a)}) for k, a in enumerate(np.linspace(0, 0.8, 9))]
    traj += at_rest(traj[-1])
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
    assert "off its support" in verdict.reason and "not a sweep" in verdict.reason
    assert verdict.action.values["max_rise"] == pytest.approx(0.15)
    assert verdict.action.values["support_share"] < 0.2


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


# ------------------------------------------------------------------------------------------------
# Checkers version 2: each shortcut class, on hand-made states (issue 14)
# ------------------------------------------------------------------------------------------------

CHEESE = Entity.CREAM_CHEESE
#: Cream cheese right of the plate (plate right edge y = 0), on the table.
CHEESE_RIGHT_OF_PLATE = np.array([0.0, -0.06, 0.02])


def held_path(patient: Entity, points: list[np.ndarray], first_step: int = 1,
              table_below: float = 0.005) -> list[WorldState]:
    """The patient held between the fingers along ``points``; touching the table wherever it is
    within ``table_below`` of its start height."""
    z0 = START[patient][2]
    out = []
    for k, pos in enumerate(points):
        contacts = {(patient.value, "gripper")}
        if abs(pos[2] - z0) < table_below:
            contacts.add((patient.value, TABLE))
        out.append(state(first_step + k, {patient: pos}, contacts=contacts,
                         pinched={patient.value}, opening=0.04))
    return out


def released_at(patient: Entity, end: np.ndarray, first_step: int) -> list[WorldState]:
    return [state(first_step + k, {patient: end}, contacts={(patient.value, TABLE)})
            for k in range(3)]


def test_sweep_by_carrying_just_above_the_table_is_rejected() -> None:
    """Grasp, lift 1 cm (below the old 1.5 cm lift bound), carry to the goal: not a sweep."""
    lift = np.array([0.0, 0.0, 0.01])
    start, end = START[CHEESE], CHEESE_RIGHT_OF_PLATE
    path = held_path(CHEESE, [*np.linspace(start, start + lift, 3),
                              *np.linspace(start + lift, end + lift, 20)[1:],
                              *np.linspace(end + lift, end, 3)[1:]])
    traj = [state(0), *path, *released_at(CHEESE, end, len(path) + 1)]
    verdict = judge(subtask("Sweep the cream cheese to the right of the plate."), traj, GEOMETRY)
    assert verdict.goal.ok and not verdict.success
    assert "off its support" in verdict.reason and "not a sweep" in verdict.reason
    assert verdict.action.values["max_rise"] < THRESHOLDS.sweep_max_lift  # the old rule passed it


def test_sweep_by_dragging_in_a_grasp_is_rejected() -> None:
    """Held between the fingers and dragged along the table: in contact, but not pushed."""
    path = held_path(CHEESE, list(np.linspace(START[CHEESE], CHEESE_RIGHT_OF_PLATE, 20)))
    traj = [state(0), *path, *released_at(CHEESE, CHEESE_RIGHT_OF_PLATE, len(path) + 1)]
    verdict = judge(subtask("Sweep the cream cheese to the right of the plate."), traj, GEOMETRY)
    assert not verdict.success and "held between the fingers" in verdict.reason
    assert verdict.action.values["held_share"] == pytest.approx(1.0)


def test_sweep_without_touching_the_patient_is_rejected() -> None:
    """Moved along the table but never by the gripper (knocked with another object)."""
    traj = [state(0), *[state(1 + k, {CHEESE: p}) for k, p in
                        enumerate(np.linspace(START[CHEESE], CHEESE_RIGHT_OF_PLATE, 20))]]
    traj += released_at(CHEESE, CHEESE_RIGHT_OF_PLATE, len(traj))
    verdict = judge(subtask("Sweep the cream cheese to the right of the plate."), traj, GEOMETRY)
    assert not verdict.success and "not pushed by it" in verdict.reason


def test_closed_fingers_pushing_with_both_tips_hold_nothing() -> None:
    """Both fingertips on the patient with the gripper closed is a push, not a grasp."""
    traj = [state(0), *[state(1 + k, {CHEESE: p}, contacts={("cream_cheese", "gripper")},
                              pinched={"cream_cheese"}, opening=0.001)
                        for k, p in enumerate(np.linspace(START[CHEESE],
                                                          CHEESE_RIGHT_OF_PLATE, 20))]]
    traj += released_at(CHEESE, CHEESE_RIGHT_OF_PLATE, len(traj))
    verdict = judge(subtask("Sweep the cream cheese to the right of the plate."), traj, GEOMETRY)
    assert verdict.success, verdict.reason


def test_put_by_a_token_lift_is_rejected() -> None:
    """Lift 7 cm for a short way, put it down and push the rest: a push, not a put."""
    start, end = START[CHEESE], CHEESE_RIGHT_OF_PLATE
    lift = np.array([0.0, 0.0, 0.07])
    turn = start + np.array([0.0, -0.06, 0.0])
    carried = held_path(CHEESE, [*np.linspace(start, start + lift, 5),
                                 *np.linspace(start + lift, turn + lift, 5)[1:],
                                 *np.linspace(turn + lift, turn, 5)[1:]])
    n = len(carried) + 1
    pushed = [state(n + k, {CHEESE: p}, contacts={("cream_cheese", "gripper")}, opening=0.001)
              for k, p in enumerate(np.linspace(turn, end, 20))]
    traj = [state(0), *carried, *pushed, *released_at(CHEESE, end, n + len(pushed))]
    verdict = judge(subtask("Put the cream cheese to the right of the plate."), traj, GEOMETRY)
    assert verdict.goal.ok and not verdict.success
    assert "off its support" in verdict.reason and "pushed, not carried" in verdict.reason
    assert verdict.action.values["carried"] >= THRESHOLDS.put_min_carry  # the old rule passed it


def test_put_that_slides_the_last_stretch_is_rejected() -> None:
    """Carried most of the way, then slid 8 cm along the table: sliding is bounded."""
    cheese_end = CHEESE_RIGHT_OF_PLATE
    set_down = cheese_end + np.array([0.0, 0.08, 0.0])  # left of the goal, on the table
    start = START[CHEESE]
    lift = np.array([0.0, 0.0, 0.10])
    far_start = start + np.array([0.0, 0.70, 0.0])  # a long carry first: the share stays high
    traj = [state(0, {CHEESE: far_start})]
    carried = held_path(CHEESE, [*np.linspace(far_start, far_start + lift, 5),
                                 *np.linspace(far_start + lift, set_down + lift, 20)[1:],
                                 *np.linspace(set_down + lift, set_down, 5)[1:]])
    n = len(carried) + 1
    slid = held_path(CHEESE, list(np.linspace(set_down, cheese_end, 20)), first_step=n)
    traj += [*carried, *slid, *released_at(CHEESE, cheese_end, n + len(slid))]
    verdict = judge(subtask("Put the cream cheese to the right of the plate."), traj, GEOMETRY)
    assert verdict.goal.ok and not verdict.success
    assert "slid 0.080 m along its support" in verdict.reason


def test_thrown_put_is_rejected() -> None:
    """Off the support for the whole way but not in the gripper: thrown, not carried."""
    start, end = START[CHEESE], CHEESE_RIGHT_OF_PLATE
    arc = [p + np.array([0.0, 0.0, 0.1 * math.sin(math.pi * t)])
           for p, t in zip(np.linspace(start, end, 20), np.linspace(0, 1, 20), strict=True)]
    flight = [state(1 + k, {CHEESE: p}) for k, p in enumerate(arc[1:-1])]
    traj = [state(0), *flight, *released_at(CHEESE, end, len(flight) + 1)]
    verdict = judge(subtask("Put the cream cheese to the right of the plate."), traj, GEOMETRY)
    assert verdict.goal.ok and not verdict.success and "thrown or knocked" in verdict.reason


def test_rotate_while_carrying_is_not_in_place() -> None:
    """Turned 0.8 rad while carried 14 cm: not turned in place."""
    start = START[CHEESE]
    points = np.linspace(start, start + np.array([0.0, -0.14, 0.0]), 9)
    traj = [state(k, {CHEESE: p}, quats={CHEESE: yaw_quat(a)}, contacts={("cream_cheese", TABLE)})
            for k, (p, a) in enumerate(zip(points, np.linspace(0, 0.8, 9), strict=True))]
    traj += at_rest(traj[-1])
    verdict = judge(subtask("Rotate the cream cheese right."), traj, GEOMETRY)
    assert verdict.goal.ok and not verdict.success
    assert "carried 0.140 m while turning" in verdict.reason and "in place" in verdict.reason


def test_a_large_clockwise_turn_does_not_wrap_to_counter_clockwise() -> None:
    """5.6 rad clockwise ends at +0.68 rad wrapped; the integrated angle says -5.6."""
    angles = np.linspace(0.0, -5.6, 29)
    traj = [state(k, quats={CHEESE: yaw_quat(a)}) for k, a in enumerate(angles)]
    assert signed_yaw(traj[0].poses[CHEESE], traj[-1].poses[CHEESE]) == pytest.approx(
        2 * math.pi - 5.6)
    verdict = judge(subtask("Rotate the cream cheese right."), traj, GEOMETRY)
    assert not verdict.goal.ok and not verdict.success
    assert "wrong way" in verdict.goal.reason and "wrong way" in verdict.action.reason
    assert verdict.action.values["yaw"] == pytest.approx(-5.6)


def test_moving_the_target_instead_of_the_patient_fails_the_goal() -> None:
    """The plate dragged to the left of the untouched cheese: the goal (SR too) fails."""
    graph = subtask("Put the cream cheese to the right of the plate.")
    dragged = np.array([START[CHEESE][0], START[CHEESE][1] + 0.16, 0.01])
    traj = [state(0), state(1, {Entity.PLATE: dragged}), state(2, {Entity.PLATE: dragged})]
    verdict = judge(graph, traj, GEOMETRY)
    assert not verdict.sr and "plate was moved" in verdict.goal.reason
    assert verdict.goal.values["target_shift"] > THRESHOLDS.target_max_displacement
    # The relation alone holds: the old checker (no reference state) accepted it.
    assert goal_satisfied(graph, traj[-1], GEOMETRY, previous=traj[-2]).ok


def test_a_patient_that_never_moved_fails_the_goal() -> None:
    """Within the target's tolerance the patient must still have been brought there."""
    graph = subtask("Put the cream cheese to the right of the plate.")
    nudged = START[Entity.PLATE] + np.array([-0.15, 0.10, 0.0])
    th = replace(THRESHOLDS, target_max_displacement=1.0)
    traj = [state(0), state(1, {Entity.PLATE: nudged}), state(2, {Entity.PLATE: nudged})]
    verdict = goal_satisfied(graph, traj[-1], GEOMETRY, initial=traj[0], previous=traj[-2], th=th)
    assert not verdict.ok and "cream cheese moved only 0.000 m" in verdict.reason


def test_still_tipping_or_tilted_is_not_placed() -> None:
    """Linear speed alone is not rest: a bottle tipping over in place fails, as does one that
    lies tilted when success would be declared."""
    bottle = Entity.WINE_BOTTLE
    graph = subtask("Put the wine bottle to the right of the plate.")
    spot = np.array([0.0, -0.08, 0.15])
    on_table = {("wine_bottle", TABLE)}

    def tipped(angle: float) -> np.ndarray:
        return np.array([math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0])

    initial = state(0)
    tipping = goal_satisfied(graph, state(11, {bottle: spot}, {bottle: tipped(0.05)}, on_table),
                             GEOMETRY, initial=initial,
                             previous=state(10, {bottle: spot}, {bottle: tipped(0.0)}, on_table))
    assert not tipping.ok and "still turning or tipping" in tipping.reason
    assert tipping.values["angular_speed"] == pytest.approx(1.0)
    assert tipping.values["speed"] == pytest.approx(0.0)  # the old rule saw it at rest
    lying = state(11, {bottle: spot}, {bottle: tipped(0.4)}, on_table)
    verdict = goal_satisfied(graph, lying, GEOMETRY, initial=initial, previous=lying)
    assert not verdict.ok and "not put down upright" in verdict.reason


def test_on_is_directional() -> None:
    """A plate lying on the untouched cream cheese is not "cream cheese on the plate"."""
    graph = subtask("Put the cream cheese on the plate.")
    geometry = {**GEOMETRY, Entity.PLATE: box(0.10, 0.10, 0.005)}
    plate_on_cheese = np.array([*START[CHEESE][:2], 0.045])
    world = state(1, {Entity.PLATE: plate_on_cheese}, contacts={("cream_cheese", "plate")})
    verdict = goal_satisfied(graph, world, geometry, previous=world)
    assert not verdict.ok and "the plate is on the cream cheese" in verdict.reason


def test_touching_the_table_is_not_resting_on_the_target() -> None:
    graph = subtask("Put the cream cheese on the plate.")
    on_plate = np.array([0.0, 0.10, 0.04])
    world = state(1, {CHEESE: on_plate}, contacts={("cream_cheese", "plate"),
                                                   ("cream_cheese", TABLE)})
    verdict = goal_satisfied(graph, world, GEOMETRY, previous=world)
    assert not verdict.ok and "touches the table" in verdict.reason


def test_palm_contact_is_not_released() -> None:
    graph = subtask("Put the bowl on the plate.")
    world = state(5, {Entity.BOWL: BOWL_ON_PLATE}, contacts={("bowl", "plate"), ("bowl", "robot")})
    verdict = goal_satisfied(graph, world, GEOMETRY, previous=world)
    assert not verdict.ok and "touching) the gripper" in verdict.reason


def test_an_untouched_knob_is_not_turned_the_wrong_way() -> None:
    graph = subtask("Rotate the stove knob right.")
    verdict = judge(graph, [state(0), state(1, knob=-0.0001)], GEOMETRY)
    assert not verdict.success
    assert "wrong way" not in verdict.reason and "knob at -0.00 rad" in verdict.reason
    assert "not turned" in verdict.action.reason


def test_completion_tracker_integrates_the_yaw() -> None:
    from comani.checkers import CompletionTracker

    tracker = CompletionTracker([subtask("Rotate the cream cheese right.")], GEOMETRY, state(0))
    for k, angle in enumerate(np.linspace(0.0, -5.6, 29)[1:], start=1):
        tracker.update(state(k, quats={CHEESE: yaw_quat(angle)}))
    assert not tracker.holds(0) and "wrong way" in tracker.verdict(0).reason


def test_world_state_round_trips_pinched_and_reads_old_records() -> None:
    world = state(3, pinched={"bowl"}, opening=0.03)
    data = world.to_dict()
    assert WorldState.from_dict(data).pinched == {"bowl"}
    del data["pinched"]  # a record written before checkers version 2
    assert WorldState.from_dict(data).pinched == frozenset()


# ------------------------------------------------------------------------------------------------
# Checkers version 3: shortcut classes found by an audit of version 2
# ------------------------------------------------------------------------------------------------

def _tilted(theta: float, direction: float) -> np.ndarray:
    """A pure tilt by ``theta`` about the horizontal axis at angle ``direction`` (no spin)."""
    half = theta / 2
    return np.array([math.cos(half), math.sin(half) * math.cos(direction),
                     math.sin(half) * math.sin(direction), 0.0])


def test_wobbling_the_tilt_in_circles_earns_no_turn() -> None:
    """Lifted 1 cm and tilted 14 deg, the tilt's direction swung round three times, set back
    level: the cheese ends as it started. Summing each step's own twist accumulated the
    geometric phase, 3 x 2 pi (1 - cos 14 deg) = 0.56 rad, past the 0.5 rad goal."""
    start = START[CHEESE]
    up = start + np.array([0.0, 0.0, 0.01])
    grip = {("cream_cheese", "gripper")}
    quats = [_tilted(math.radians(14) * k / 10, 0.0) for k in range(11)]
    quats += [_tilted(math.radians(14), 2 * math.pi * 3 * k / 180) for k in range(1, 181)]
    quats += [_tilted(math.radians(14) * k / 10, 0.0) for k in range(9, -1, -1)]
    traj = [state(0)] + [state(1 + k, {CHEESE: up}, {CHEESE: q}, grip)
                         for k, q in enumerate(quats)]
    traj.append(state(len(traj), contacts={("cream_cheese", TABLE)}))
    traj += at_rest(traj[-1])
    old_sum = sum(signed_yaw(a.poses[CHEESE], b.poses[CHEESE])
                  for a, b in itertools.pairwise(traj))
    assert old_sum > THRESHOLDS.rotate_min_yaw  # what version 2 read
    verdict = judge(subtask("Rotate the cream cheese right."), traj, GEOMETRY)
    assert not verdict.goal.ok and not verdict.success
    assert verdict.action.values["yaw"] == pytest.approx(0.0, abs=1e-9)
    assert "turned only" in verdict.action.reason


def test_the_turn_keeps_counting_whole_revolutions() -> None:
    """The unwrapped twist still tells 1.5 turns counter-clockwise from -0.5 turns."""
    angles = np.linspace(0.0, 3 * math.pi, 61)
    traj = [state(k, quats={CHEESE: yaw_quat(a)}) for k, a in enumerate(angles)]
    traj += at_rest(traj[-1])
    verdict = judge(subtask("Rotate the cream cheese right."), traj, GEOMETRY)
    assert verdict.success, verdict.reason
    assert verdict.action.values["yaw"] == pytest.approx(3 * math.pi)


def test_a_cheese_still_spinning_is_not_rotated_yet() -> None:
    """Flicked into a spin (or still being turned): not at rest, not yet rotated; held still
    in the gripper after the turn it is (the paper's goal does not judge the hold)."""
    graph = subtask("Rotate the cream cheese right.")
    initial = state(0)
    spinning = state(10, quats={CHEESE: yaw_quat(0.9)})
    verdict = goal_satisfied(graph, spinning, GEOMETRY, initial=initial,
                             previous=state(9, quats={CHEESE: yaw_quat(0.8)}), turned=0.9)
    assert not verdict.ok and "still moving or turning" in verdict.reason
    assert verdict.values["angular_speed"] == pytest.approx(2.0)
    held = state(9, {CHEESE: START[CHEESE] + [0, 0, 0.01]}, {CHEESE: yaw_quat(0.8)},
                 {("cream_cheese", "gripper")}, pinched={"cream_cheese"}, opening=0.04)
    verdict = goal_satisfied(graph, held, GEOMETRY, initial=initial, previous=held, turned=0.8)
    assert verdict.ok, verdict.reason


def test_a_throw_diluted_by_shaking_in_the_grip_is_not_a_put() -> None:
    """Lift 4 cm, shake 2 cm to and fro in the fingers (path held and off the support), carry
    6 cm, then let it fly 20 cm onto the goal: the shares of path passed it; the carry made in
    the fingers is a quarter of the displacement."""
    start = START[CHEESE]
    up = start + np.array([0.0, 0.0, 0.04])
    shaken = [up + np.array([0.02 * math.sin(math.pi * k / 2), -0.0015 * k, 0.0])
              for k in range(40)]
    path = held_path(CHEESE, [*np.linspace(start, up, 5), *shaken])
    released = shaken[-1]
    flight = [state(len(path) + 1 + k,
                    {CHEESE: released + np.array([0.0, -0.02 * (k + 1), -0.003 * (k + 1)])})
              for k in range(10)]
    end = released + np.array([0.0, -0.2, -0.04])
    traj = [state(0), *path, *flight, *released_at(CHEESE, end, len(path) + len(flight) + 1)]
    verdict = judge(subtask("Put the cream cheese to the right of the plate."), traj,
                    GEOMETRY).action
    assert verdict.values["held_share_off_support"] >= THRESHOLDS.put_min_held_share  # v2 passed
    assert not verdict.ok and "carried in the fingers" in verdict.reason
    assert "thrown or pushed" in verdict.reason


def test_a_sweep_diluted_by_jiggling_on_the_table_is_still_a_carry() -> None:
    """170 steps of 1.5 cm to-and-fro pushing on the table, then a 20 cm carry 1 cm up in the
    fingers: 93 % of the path on the support, but 95 % of the displacement off it."""
    start = START[CHEESE]
    pushing = {("cream_cheese", "gripper"), ("cream_cheese", TABLE)}
    jiggle = [state(1 + k, {CHEESE: start + np.array([0.0, 0.015 * math.sin(math.pi * k / 2),
                                                      0.0])}, contacts=pushing, opening=0.001)
              for k in range(170)]
    lifted = start + np.array([0.0, 0.0, 0.01])
    carry = held_path(CHEESE, [lifted + np.array([0.0, -0.01 * k, 0.0]) for k in range(1, 21)],
                      first_step=171)
    end = start + np.array([0.0, -0.2, 0.0])
    traj = [state(0), *jiggle, *carry, *released_at(CHEESE, end, 191)]
    verdict = judge(subtask("Sweep the cream cheese to the right of the plate."), traj,
                    GEOMETRY).action
    assert not verdict.ok
    assert "off its support" in verdict.reason and "not a sweep" in verdict.reason
    assert verdict.values["support_share"] < THRESHOLDS.sweep_min_support_share


def test_a_nan_pose_passes_no_rule() -> None:
    """Every rule is a comparison and NaN compares False: a diverged state must fail."""
    graph = subtask("Put the bowl on the plate.")
    good = put_trajectory(Entity.BOWL, BOWL_ON_PLATE, support=Entity.PLATE.value)
    nan_pose = Pose(np.full(3, np.nan), UPRIGHT)
    broken = replace(good[-1], poses={**good[-1].poses, Entity.BOWL: nan_pose})
    verdict = goal_satisfied(graph, broken, GEOMETRY, initial=good[0], previous=good[-2])
    assert not verdict.ok and "not finite" in verdict.reason
    in_the_middle = [*good[:5], replace(good[5], knob_angle=math.nan), *good[6:]]
    episode = judge(graph, in_the_middle, GEOMETRY)
    assert not episode.success and not episode.sr and "diverged" in episode.reason


def test_upright_is_judged_against_the_episode_start_in_a_sequence() -> None:
    """A bottle knocked over by an earlier subtask and put down lying: not put down upright,
    though it lay so already when its own subtask began."""
    bottle = Entity.WINE_BOTTLE
    graph = subtask("Put the wine bottle to the right of the plate.")
    lying = np.array([math.cos(0.6), math.sin(0.6), 0.0, 0.0])  # 69 deg about x
    knocked = state(100, {bottle: np.array([-0.25, 0.15, 0.04])}, {bottle: lying},
                    {("wine_bottle", TABLE)})
    spot = np.array([0.0, -0.08, 0.04])
    placed = state(200, {bottle: spot}, {bottle: lying}, {("wine_bottle", TABLE)})
    assert goal_satisfied(graph, placed, GEOMETRY, initial=knocked, previous=placed).ok
    verdict = goal_satisfied(graph, placed, GEOMETRY, initial=knocked, previous=placed,
                             episode_start=state(0))
    assert not verdict.ok and "not put down upright" in verdict.reason
    assert verdict.values["target_shift_since_episode_start"] == pytest.approx(0.0)
    assert "target_shift_since_episode_start" not in goal_satisfied(
        graph, placed, GEOMETRY, initial=knocked, previous=placed, episode_start=knocked).values
