"""Scripted experts: their geometry helpers (no simulator), and end to end in the simulator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from comani.checkers.predicates import box_corners
from comani.checkers.thresholds import THRESHOLDS
from comani.experts import ENTITY_BOXES, ScriptedExpert, make_policy
from comani.experts.grasps import (
    GRASPS,
    RIM_GRASP_SIDE,
    WRIST_REPLAN_ANGLE,
    footprint_clearance,
    grasp_pose,
    grip_heading,
    predicted_wrist_angle,
)
from comani.experts.motion import TOP_DOWN, release_and_lift, top_down
from comani.experts.sweep_paths import (
    PUSH_MARGIN,
    PUSH_RADIUS,
    SWEEP_GOAL_MARGIN,
    is_clear_line,
    nearest_right_of_spot,
    push_path,
)
from comani.protocol import validate_output
from comani.sim.state import Pose
from comani.tasks import Entity, Suite, parse_task_ref

UPRIGHT = np.array([1.0, 0.0, 0.0, 0.0])
#: The arm's home joint angles (comani.sim.env.HOME_JOINTS): the wrist at pi/4.
HOME_WRIST_JOINTS = np.array([0.0, -0.7, 0.0, -2.6, 0.0, 1.9, np.pi / 4])


def test_make_policy_rejects_what_it_cannot_use() -> None:
    with pytest.raises(ValueError, match="no checkpoint"):
        make_policy(checkpoint="model.pt")
    with pytest.raises(ValueError, match="no variant"):
        make_policy(variant="fast")
    # it reads the simulator's object poses, and says so (its runs are marked privileged)
    assert make_policy().observation_keys == frozenset({"object_names", "object_poses"})


def test_grip_heading_opens_the_fingers_along_the_axis() -> None:
    for axis in (np.array([1.0, 0.0]), np.array([0.6, 0.8]), np.array([0.0, -1.0])):
        heading = grip_heading(axis, reference=0.3)
        opening = top_down(heading).as_matrix()[:2, 1]  # TCP y = finger-opening axis
        assert abs(float(opening @ axis)) == pytest.approx(1.0, abs=1e-9)
        assert abs(heading - 0.3) <= np.pi / 2 + 1e-9  # the nearer of the two symmetric ones


@pytest.mark.parametrize("bowl_yaw", [0.0, 0.4, -1.3, 2.9])
def test_bowl_grasp_pinches_the_rim_facet_facing_away_squarely(bowl_yaw: float) -> None:
    """The pads must lie flat on one rim facet (straddling two, the light bowl tilts out): the
    grasp point is that facet's centre, on the side facing ``RIM_GRASP_SIDE``, and the fingers
    open along its normal, whatever the bowl's yaw."""
    spec = GRASPS[Entity.BOWL]
    bowl = np.array([0.05, -0.1, 0.82])
    quat = Rotation.from_euler("z", bowl_yaw).as_quat(scalar_first=True)
    obs = {"object_names": [Entity.BOWL.value], "object_poses": [[*bowl, *quat]],
           "eef_pos": np.array([0.0, 0.0, 1.0]), "eef_quat": TOP_DOWN.as_quat(scalar_first=True),
           "joint_pos": HOME_WRIST_JOINTS}
    point, heading = grasp_pose(obs, Entity.BOWL)
    radial = point[:2] - bowl[:2]
    assert np.linalg.norm(radial) == pytest.approx(spec.rim_radius)
    assert point[2] == pytest.approx(bowl[2] + spec.height)
    angle = np.arctan2(radial[1], radial[0])
    local = np.remainder(angle - bowl_yaw + np.pi, 2 * np.pi) - np.pi
    assert min(abs(local - f) for f in spec.rim_facets) < 1e-9  # a facet centre, in body frame
    gaps = np.diff(np.sort(spec.rim_facets))
    assert abs(np.remainder(angle - RIM_GRASP_SIDE + np.pi, 2 * np.pi) - np.pi) <= (
        gaps.max() / 2 + 1e-9)  # the facet nearest the wanted side
    opening = top_down(heading).as_matrix()[:2, 1]  # TCP y = finger-opening axis
    assert abs(float(opening @ radial)) / np.linalg.norm(radial) == pytest.approx(1.0)


def test_release_and_lift_opens_then_rises() -> None:
    obs = {"eef_pos": np.array([0.1, 0.2, 0.9]), "eef_quat": TOP_DOWN.as_quat(scalar_first=True)}
    actions = release_and_lift(obs, release_steps=3, lift_steps=4, lift_height=0.1)
    assert actions.shape == (7, 7) and np.all(actions[:, 6] == -1.0)
    assert np.allclose(actions[:3, :3], obs["eef_pos"])
    assert actions[-1, 2] == pytest.approx(1.0)
    assert np.allclose(actions[:, 3:6], TOP_DOWN.as_rotvec())


def test_push_path_goes_around_an_obstacle() -> None:
    poses = {e: Pose(np.array([5.0, 5.0, 0.8]), UPRIGHT) for e in ENTITY_BOXES}  # far away
    poses[Entity.STOVE_KNOB] = Pose(np.array([0.0, 0.0, 0.8]), UPRIGHT)  # in the way
    start, goal = np.array([-0.0, 0.25]), np.array([0.0, -0.25])
    path = push_path(start, goal, poses, Entity.BOWL)
    assert len(path) >= 2 and np.allclose(path[-1], goal)
    points = np.concatenate([np.linspace(a, b, 50) for a, b in zip([start, *path[:-1]], path,
                                                                   strict=True)])
    knob = poses[Entity.STOVE_KNOB]
    assert min(footprint_clearance(p, knob, ENTITY_BOXES[Entity.STOVE_KNOB]) for p in points) > 0.05


def _poses_far_except(**placed: tuple[float, float]) -> dict[Entity, Pose]:
    """Every entity parked far off the table except the ones given as name=(x, y)."""
    poses = {e: Pose(np.array([5.0, 5.0 + i, 0.8]), UPRIGHT) for i, e in enumerate(ENTITY_BOXES)}
    for name, xy in placed.items():
        poses[Entity(name)] = Pose(np.array([*xy, 0.8]), UPRIGHT)
    return poses


def test_sweep_goal_is_the_nearest_spot_the_checker_accepts() -> None:
    poses = _poses_far_except(plate=(0.03, -0.31), bowl=(-0.24, -0.40))
    spot = nearest_right_of_spot(poses, Entity.BOWL, Entity.PLATE)
    corners = box_corners(poses[Entity.PLATE], ENTITY_BOXES[Entity.PLATE])
    beyond = corners[:, 1].min() - spot[1]
    assert THRESHOLDS.right_min_margin + SWEEP_GOAL_MARGIN - 1e-9 <= beyond
    assert beyond <= THRESHOLDS.right_max_distance - SWEEP_GOAL_MARGIN + 1e-9
    assert corners[:, 0].min() - THRESHOLDS.right_x_slack + SWEEP_GOAL_MARGIN - 1e-9 <= spot[0]
    assert footprint_clearance(spot, poses[Entity.PLATE], ENTITY_BOXES[Entity.PLATE]) >= (
        PUSH_RADIUS[Entity.BOWL] + PUSH_MARGIN)
    # nearer the bowl than the middle of the plate's right lane (a put's spot)
    lane_middle = np.array([0.03, corners[:, 1].min() - 0.1])
    bowl = poses[Entity.BOWL].pos[:2]
    assert np.linalg.norm(spot - bowl) < np.linalg.norm(lane_middle - bowl) - 0.05


def test_sweep_goal_prefers_a_spot_reachable_in_one_straight_push() -> None:
    free = _poses_far_except(plate=(0.03, -0.31), bowl=(-0.24, -0.40))
    nearest = nearest_right_of_spot(free, Entity.BOWL, Entity.PLATE)
    # the cream cheese beside the straight line to that spot: the goal moves to one in clear view
    poses = _poses_far_except(plate=(0.03, -0.31), bowl=(-0.24, -0.40),
                              cream_cheese=(-0.10, -0.52))
    spot = nearest_right_of_spot(poses, Entity.BOWL, Entity.PLATE)
    start = poses[Entity.BOWL].pos[:2]
    others = [e for e in ENTITY_BOXES if e is not Entity.BOWL]
    assert not is_clear_line(start, nearest, poses, Entity.BOWL, others, ends=(start, nearest))
    assert is_clear_line(start, spot, poses, Entity.BOWL, others, ends=(start, spot))
    cheese = Entity.CREAM_CHEESE
    assert footprint_clearance(spot, poses[cheese], ENTITY_BOXES[cheese]) >= (
        PUSH_RADIUS[Entity.BOWL] + PUSH_MARGIN)


# ------------------------------------------------------------------------------------------------
# In the simulator
# ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def act_env():
    pytest.importorskip("robosuite")
    from comani.sim import make_env

    env = make_env(Suite.ACT)
    yield env
    env.close()


@pytest.mark.sim
def test_measured_boxes_match_the_model(act_env) -> None:
    for entity, box in ENTITY_BOXES.items():
        model = act_env.geometry[entity]
        assert np.allclose(box.center, model.center, atol=0.003), entity
        assert np.allclose(box.half_extents, model.half_extents, atol=0.003), entity


@pytest.mark.sim
def test_bowl_rim_facets_match_the_model(act_env) -> None:
    """The bowl grasp pinches one flat facet of the rim wall: its facets (the thin wall slabs
    that reach the bowl's top, wide enough for a finger pad) must be where ``GRASPS`` says, in
    the bowl's body frame, and the grasp height must lie on them."""
    model, data, index = act_env.model, act_env.data, act_env.index
    body = index.body[Entity.BOWL]
    rot, origin = data.xmat[body].reshape(3, 3), data.xpos[body]
    box = ENTITY_BOXES[Entity.BOWL]
    top = float(box.center[2] + box.half_extents[2])
    found, spans = set(), set()
    for g in index.entity_geoms(Entity.BOWL, collision_only=True, model=model):
        size = model.geom_size[g]
        local = rot.T @ (data.geom_xpos[g] - origin)
        # a wall slab (the inner, lower wall stops well below the rim) at least a pad wide
        if size[0] < 0.002 and size[1] > 0.008 and local[2] + size[2] > top - 0.003:
            found.add((round(float(np.degrees(np.arctan2(local[1], local[0]))), 1),
                       round(float(np.hypot(local[0], local[1])), 4)))
            spans.add((round(float(local[2] - size[2]), 4), round(float(local[2] + size[2]), 4)))
    spec = GRASPS[Entity.BOWL]
    assert {radius for _, radius in found} == {spec.rim_radius}
    assert sorted(a for a, _ in found) == pytest.approx(
        sorted(np.degrees(spec.rim_facets)), abs=0.2)
    assert all(low + 0.01 < spec.height < high - 0.01 for low, high in spans)


@pytest.mark.sim
def test_expert_turns_the_knob_end_to_end(act_env) -> None:
    from comani.evaluation import run_episode

    expert = make_policy()
    result = run_episode(act_env, expert, parse_task_ref("3", Suite.ACT), 0)
    assert result.success and result.acsr, result.reason
    assert result.final_world.knob_angle >= 0.5
    # Segments tile the executed actions and name the object they are relative to.
    assert expert.segments[0].start == 0
    assert all(a.end == b.start for a, b in zip(expert.segments, expert.segments[1:],
                                                strict=False))
    assert {s.relative_to for s in expert.segments} == {Entity.STOVE_KNOB}
    phases = [s.name for i, s in enumerate(expert.segments)
              if i == 0 or s.name != expert.segments[i - 1].name]  # settling repeats a phase
    assert phases[:4] == ["approach", "descend", "grasp", "turn"]


@pytest.mark.sim
def test_expert_puts_the_cream_cheese_right_of_the_stove(act_env) -> None:
    from comani.evaluation import run_episode

    expert = make_policy()
    result = run_episode(act_env, expert, parse_task_ref("7", Suite.ACT), 1)
    assert result.acsr, result.reason
    names = [s.name for s in expert.segments]
    assert names.index("grasp") < names.index("carry") < names.index("release")
    relative = {s.name: s.relative_to for s in expert.segments}
    assert relative["grasp"] is Entity.CREAM_CHEESE and relative["carry"] is Entity.STOVE
    out = expert.infer(act_env.observe(frozenset()))
    validate_output(out)


@pytest.mark.sim
@pytest.mark.slow
def test_expert_runs_a_sequence_with_self_switching() -> None:
    pytest.importorskip("robosuite")
    from comani.evaluation import run_episode
    from comani.sim import make_env

    with make_env(Suite.SEQ) as env:
        result = run_episode(env, make_policy(), parse_task_ref("0", Suite.SEQ), 0, switch="ss")
    assert [e.cause for e in result.switches][:2] == ["progress", "progress"], result.reason
    assert result.success and result.ordered_prefix == 3, result.reason


#: CoMani-Seq episodes the expert once failed (ES; issue 14), as (sequence, init):
#: - 5, 17: "bowl right of the stove" was set down with the TCP 0.78 m out, past the arm's
#:   reach, which over-extended the elbow; the approach to the wine bottle then straightened it
#:   into its limit, stopped 20 cm short and the bottle was never put on the wooden cabinet.
#: - 2, 11: "bowl on the plate" was let go ~3 mm above the plate's floor, touching only the
#:   fingers; it stayed hooked on the outer finger as they opened, was lifted 9 cm by the
#:   retreat and fell across the plate's rim, tilted 14.9 deg. Lowered on until the plate holds
#:   it, it settles flat (1.5 deg).
SEQ_REGRESSIONS = [(5, 17), (2, 11)]


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize(("sequence", "init"), SEQ_REGRESSIONS,
                         ids=["far-release-seq5-init17", "bowl-on-plate-seq2-init11"])
def test_expert_completes_the_sequences_it_once_failed(sequence: int, init: int) -> None:
    pytest.importorskip("robosuite")
    from comani.evaluation import run_episode
    from comani.sim import make_env

    with make_env(Suite.SEQ) as env:
        result = run_episode(env, make_policy(), parse_task_ref(str(sequence), Suite.SEQ), init)
    assert result.ordered_prefix == 3 and result.success, result.reason


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize("init", [23])
def test_expert_sweeps_the_cream_cheese_right_of_the_stove(act_env, init: int) -> None:
    """CoMani-Act task 6, init 23 (issue 14): the cream cheese's edge wedged between the closed
    fingertips on a push along x (they spread from 1 to 5 mm), it was pushed on held between
    them for 12% of its path, and the closed back-off tipped it onto its side. Caught at a
    2 mm spread and let go, it is held for 2% and ends upright."""
    from comani.evaluation import run_episode

    result = run_episode(act_env, make_policy(), parse_task_ref("6", Suite.ACT), init)
    assert result.success and result.acsr, result.reason


def test_right_of_spot_keeps_the_tcp_within_reach() -> None:
    """The "right of" spot keeps the TCP that sets the patient down within PLACE_MAX_REACH of
    the base where the target leaves room: next to the stove of CoMani-Seq sequence 5, init 17,
    the spot nearest the stove's middle put the bowl's far-rim pinch 0.78 m out (issue 14)."""
    from comani.experts.grasps import ROBOT_BASE_XY, grasp_offset
    from comani.experts.scripted import PLACE_MAX_REACH

    poses = {Entity(name): Pose.from_list(pose) for name, pose in {
        "bowl": [-0.2103, -0.3455, 0.7984, 0.9437, 0.0, 0.0, 0.3307],
        "plate": [0.0282, -0.3031, 0.8025, 0.6124, 0.0, 0.0, 0.7906],
        "stove": [-0.0664, 0.0106, 0.8199, 0.9998, 0.0, -0.0001, 0.0197],
        "wooden_cabinet": [0.0409, 0.4075, 0.7951, 0.7137, -0.0008, 0.0008, 0.7004],
        "cream_cheese": [0.0297, -0.4382, 0.8089, 0.9973, 0.0, 0.0, -0.0732],
        "wine_bottle": [-0.2596, -0.1535, 0.7989, 0.6519, 0.0, 0.0, -0.7583],
        "stove_knob": [-0.0664, 0.0106, 0.8199, 0.693, -0.0001, -0.0001, 0.7209],
    }.items()}
    spot = ScriptedExpert()._free_spot_right_of(poses, Entity.BOWL, Entity.STOVE)
    tcp = spot + grasp_offset(Entity.BOWL)
    assert np.linalg.norm(tcp - ROBOT_BASE_XY) <= PLACE_MAX_REACH + 1e-9
    edge = box_corners(poses[Entity.STOVE], ENTITY_BOXES[Entity.STOVE])[:, 1].min()
    assert edge - spot[1] >= THRESHOLDS.right_min_margin  # still right of the stove


# ------------------------------------------------------------------------------------------------
# The expert check's tables and the threshold margins (no simulator)
# ------------------------------------------------------------------------------------------------

def test_seq_expert_tables_gate_on_the_ordered_prefix(tmp_path) -> None:
    from comani.experts.check import gate_rate, write_tables

    row = {"suite": "seq", "paper_index": 5, "code_id": 5, "split": "ood",
           "instruction": "a → b → c", "trials": 20, "sr": 1.0, "acsr": 1.0, "switch": "es",
           "sr1_prefix": 1.0, "sr2_prefix": 0.95, "sr3_prefix": 0.9, "pr": 0.95,
           "mean_steps": 560.0, "seconds_per_episode": 9.0, "top_failure": "goal not met"}
    assert gate_rate(row) == 0.9  # SR_3 by the ordered prefix, not the final-goal SR
    _, md = write_tables([row], "seq-es", "CoMani-Seq (ES)", tmp_path, "python -m x")
    text = md.read_text()
    assert "| SR_1 | SR_2 | SR_3 |" in text and "| 90.0 |" in text
    assert "Below target: 5." in text and "checkers version" in text
    atomic = {**{k: v for k, v in row.items() if not k.startswith(("sr1", "sr2", "sr3", "pr",
                                                                     "switch"))}, "acsr": 0.96}
    assert gate_rate(atomic) == 0.96


def test_merged_tables_pool_further_initial_states_by_trials(tmp_path) -> None:
    """--merge: a task's 10 + 20 initial states make one row of 30, its rates weighted by
    trials; a task only in the table stays; a run that is not the next inits is refused."""
    from comani.experts.check import merge_rows, read_rows, write_tables

    def row(task: int, trials: int, acsr: float, inits: str | None, failure: str = "") -> dict:
        r = {"suite": "mod", "paper_index": task, "code_id": task, "split": "id",
             "instruction": "Put it there.", "trials": trials, "sr": acsr, "acsr": acsr,
             "mean_steps": 100.0, "seconds_per_episode": 5.0, "top_failure": failure}
        return r if inits is None else {**r, "inits": inits}

    csv_path, _ = write_tables([row(0, 30, 1.0, None), row(10, 10, 1.0, None)], "mod", "Mod",
                               tmp_path, "python -m x")
    earlier = read_rows(csv_path)
    merged = merge_rows(earlier, [row(10, 20, 0.9, "10-29", "dropped")])
    assert [(r["paper_index"], r["trials"], r["inits"]) for r in merged] == [
        (0, 30, "0-29"), (10, 30, "0-29")]
    assert merged[1]["acsr"] == pytest.approx((10 * 1.0 + 20 * 0.9) / 30, abs=1e-4)
    assert merged[1]["top_failure"] == "dropped" and merged[0]["top_failure"] == ""
    _, md = write_tables(merged, "mod", "Mod", tmp_path, "python -m x")
    assert "| 10 | 10 | id | Put it there. | 30 | 93.3 | 93.3 |" in md.read_text()
    with pytest.raises(ValueError, match="--first-init 10"):
        merge_rows(earlier, [row(10, 20, 1.0, "5-24")])
    rerun = merge_rows(earlier, [row(10, 30, 0.8, "0-29")])  # the same inits again: replaced
    assert (rerun[1]["trials"], rerun[1]["acsr"]) == (30, 0.8)


def test_margins_report_the_worst_expert_value_per_rule() -> None:
    from comani.experts.margins import margin_rows, to_markdown

    def record(slide: float, success: bool = True) -> dict:
        return {"suite": "mod", "paper_index": 0, "subtask": 0, "success": success,
                "goal": {"values": {"tilt": 0.01}}, "action": {"values": {"slide": slide}}}

    rows = {r["rule"]: r for r in margin_rows([record(0.01), record(0.02),
                                               record(0.5, success=False)])}
    slide = rows["put: slide"]
    assert slide["n"] == 2 and slide["max"] == pytest.approx(0.02)  # failures are not experts'
    assert slide["margin"] == pytest.approx(THRESHOLDS.put_max_slide - 0.02)
    assert rows["sweep: support_share"]["n"] == 0  # a put task: no sweep values
    table = to_markdown(list(rows.values()))
    assert f"| put: slide | <= {THRESHOLDS.put_max_slide:.4g} | 2 |" in table


REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("run_name", ["scripted-mod", "scripted-act"])
def test_the_committed_expert_tables_are_those_of_the_committed_runs(run_name: str) -> None:
    """results/experts/<suite>.csv is `--from-run results/runs/<run>`: the tables and the run
    describe the same episodes, under the current checkers."""
    from comani.experts.check import from_run, read_rows

    suite, switch, rows, lines = from_run(REPO / "results" / "runs" / run_name)
    committed = read_rows(REPO / "results" / "experts" / f"{suite.value}.csv")
    keys = ("paper_index", "trials", "inits", "sr", "acsr", "mean_steps", "top_failure")
    assert [{k: r[k] for k in keys} for r in rows] == [{k: r[k] for k in keys}
                                                       for r in committed]
    assert switch == "es" and len(lines) == sum(int(r["trials"]) for r in rows)


def test_from_run_refuses_what_is_not_a_complete_expert_run(tmp_path) -> None:
    import shutil

    from comani.experts.check import RunError, from_run

    with pytest.raises(RunError, match="not the scripted expert"):
        from_run(REPO / "results" / "runs" / "graphpoint-small-mod-mod")
    with pytest.raises(RunError, match=r"holds no episodes\.jsonl"):
        from_run(tmp_path)
    gap = tmp_path / "gap"
    shutil.copytree(REPO / "results" / "runs" / "scripted-act", gap)
    lines = (gap / "episodes.jsonl").read_text().splitlines(keepends=True)
    (gap / "episodes.jsonl").write_text("".join(lines[:3] + lines[4:]))
    with pytest.raises(RunError, match="with gaps"):
        from_run(gap)


def test_from_run_on_the_command_line_writes_the_tables(tmp_path) -> None:
    import subprocess
    import sys

    out = tmp_path / "experts"
    done = subprocess.run([sys.executable, "-m", "comani.experts.check", "--from-run",
                           str(REPO / "results" / "runs" / "scripted-act"), "--out", str(out)],
                          capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert {p.name for p in out.iterdir()} == {"act.csv", "act.md", "act.verdicts.jsonl"}
    bad = subprocess.run([sys.executable, "-m", "comani.experts.check", "--from-run",
                          str(REPO / "results" / "runs" / "graphpoint-small-mod-mod"),
                          "--out", str(out)], capture_output=True, text=True, cwd=REPO)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1, bad.stderr


def test_a_low_start_rises_before_approaching() -> None:
    """In a sequence a subtask starts low, where the last one let go: the straight approach to
    the next patient swept the wrist into the stove and stuck there (issue 14). The expert first
    rises to APPROACH_FROM_HEIGHT; from the home pose (0.5 m up) it goes straight."""
    from comani.experts.scripted import APPROACH_FROM_HEIGHT

    bottle = [-0.27, 0.2, 0.8, *UPRIGHT]  # standing on the table (top z = 0.8)

    def obs(eef: list[float]) -> dict:
        return {"object_names": [Entity.WINE_BOTTLE.value], "object_poses": [bottle],
                "eef_pos": np.array(eef), "eef_quat": TOP_DOWN.as_quat(scalar_first=True)}

    bottom = 0.8 - float(ENTITY_BOXES[Entity.WINE_BOTTLE].half_extents[2]
                         - ENTITY_BOXES[Entity.WINE_BOTTLE].center[2])
    rise = ScriptedExpert()._rise_before_approach(obs([0.2, -0.15, 0.92]), Entity.WINE_BOTTLE)
    assert rise is not None and np.allclose(rise, [0.2, -0.15, bottom + APPROACH_FROM_HEIGHT])
    assert ScriptedExpert()._rise_before_approach(obs([0.2, -0.15, 1.3]),
                                                  Entity.WINE_BOTTLE) is None


def _bottle_obs(eef: list[float], yaw: float, wrist: float,
                bottle: tuple[float, float] = (-0.218, -0.36)) -> dict:
    """A wine bottle standing at ``bottle`` and the TCP top-down at ``yaw`` over ``eef`` with
    the wrist joint at ``wrist``."""
    joints = HOME_WRIST_JOINTS.copy()
    joints[6] = wrist
    return {"object_names": [Entity.WINE_BOTTLE.value],
            "object_poses": [[*bottle, 0.8, *UPRIGHT]], "eef_pos": np.array(eef),
            "eef_quat": top_down(yaw).as_quat(scalar_first=True), "joint_pos": joints}


def test_predicted_wrist_follows_the_turn_and_the_swing() -> None:
    """A top-down TCP's heading is the arm's swing about the base minus the wrist angle: turning
    the heading by +a at the same spot turns the wrist by -a; swinging out to a spot at a
    larger base azimuth, by that azimuth."""
    obs = _bottle_obs([0.1, 0.0, 1.0], yaw=0.0, wrist=0.5)
    here = np.array([0.1, 0.0])
    assert predicted_wrist_angle(obs, 0.3, here) == pytest.approx(0.5 - 0.3)
    left = np.array([-0.56 + 0.66, 0.66])  # 45 deg left of the base
    assert predicted_wrist_angle(obs, 0.0, left) == pytest.approx(0.5 + np.pi / 4)


def test_grasp_heading_turns_the_other_way_when_the_wrist_is_wound() -> None:
    """CoMani-Seq, sequence 4, init 2 (issue 14): after the bowl the wrist is at -0.79 rad and
    the TCP heads 1.65 rad; the bottle grasp nearest that heading (pi) needs the wrist at about
    -3.1 rad, past its limit (the descent ended 2.5 cm off the bottle). The symmetric grasp
    needs about 0; from the home pose the nearest heading is kept."""
    wound = _bottle_obs([0.136, 0.018, 1.0], yaw=1.65, wrist=-0.79)
    point, heading = grasp_pose(wound, Entity.WINE_BOTTLE)
    assert abs(predicted_wrist_angle(wound, heading, point[:2])) < 1.0
    assert np.cos(heading) == pytest.approx(1.0)  # heading 0, not pi
    twin = heading + np.pi
    assert abs(predicted_wrist_angle(wound, twin, point[:2])) > WRIST_REPLAN_ANGLE
    home = _bottle_obs([0.136, 0.018, 1.0], yaw=0.0, wrist=np.pi / 4)
    assert grasp_pose(home, Entity.WINE_BOTTLE)[1] == pytest.approx(0.0)
    home_turned = _bottle_obs([0.136, 0.018, 1.0], yaw=2.0, wrist=np.pi / 4)
    assert grasp_pose(home_turned, Entity.WINE_BOTTLE)[1] == pytest.approx(np.pi)


def test_grasp_heading_counts_where_the_object_is_carried() -> None:
    """The carry keeps the grasp heading, and swinging the arm there turns the wrist: a grasp
    fine where it is taken is turned when the destination would wind the wrist past the
    limit (the cheese carried onto the wooden cabinet stopped 15 cm short, issue 14)."""
    obs = _bottle_obs([-0.2, 0.36, 1.0], yaw=-1.0, wrist=-1.0, bottle=(-0.2, 0.36))
    point, kept = grasp_pose(obs, Entity.WINE_BOTTLE)
    assert abs(predicted_wrist_angle(obs, kept, point[:2])) < WRIST_REPLAN_ANGLE
    far_right = np.array([0.06, -0.42])
    _, turned = grasp_pose(obs, Entity.WINE_BOTTLE, held_at=(far_right,))
    assert np.cos(kept - turned) == pytest.approx(-1.0)
    assert abs(predicted_wrist_angle(obs, kept, far_right)) > WRIST_REPLAN_ANGLE
    assert max(abs(predicted_wrist_angle(obs, turned, p)) for p in (point[:2], far_right)) < 2.0


# ------------------------------------------------------------------------------------------------
# Kinematic stand-ins for the simulator (no physics engine): enough to drive the plans
# ------------------------------------------------------------------------------------------------

TABLE_Z = 0.8
#: The plate stands on the table; a bowl's origin rests 2 mm below the table, and on the plate's
#: dished floor 1.2 cm below the plate box's top (as measured in the simulator: bowl at 0.806
#: over a plate at 0.8025 whose box top is 0.8185).
PLATE_ORIGIN_Z = TABLE_Z + 0.0025
BOWL_ON_TABLE_Z = TABLE_Z - 0.002
BOWL_ON_PLATE_Z = PLATE_ORIGIN_Z + 0.0035


class _ToyWorld:
    """The TCP goes ``gain`` of the way to its command each step (at most ``speed``), the
    fingers open or close 1 cm a step (a pushed object wedged between the closed fingers
    spreads them by ``wedge`` a step). A closed pinch near the bowl's rim holds the bowl, which
    follows the TCP until its support stops it (the plate's floor over the plate, else the
    table) and then slips in the pinch; opening lets go. A pusher (a disc of the closed
    fingers' half width at the TCP, low over the table) shoves a pushed object (a disc)."""

    def __init__(self, poses: dict[Entity, Pose], eef: np.ndarray, speed: float = 0.02,
                 pushed: Entity | None = None, pushed_radius: float = 0.03,
                 gain: float = 0.6, wedge: float = 0.0) -> None:
        from comani.experts.scripted import FINGER_HALF_WIDTH

        self.poses = {e: Pose(p.pos.copy(), p.quat.copy()) for e, p in poses.items()}
        self.eef = np.asarray(eef, dtype=float).copy()
        self.rotation = TOP_DOWN
        self.opening = 0.08
        self.speed, self.gain = speed, gain
        self.wedge, self.spread = wedge, 0.0  # closed fingers spread by ``wedge`` a push step
        self.held: np.ndarray | None = None  # bowl origin minus TCP while pinched
        self.pushed, self.pushed_radius = pushed, pushed_radius
        self.finger = FINGER_HALF_WIDTH

    def bowl_support(self) -> float:
        bowl, plate = self.poses[Entity.BOWL].pos, self.poses[Entity.PLATE].pos
        return BOWL_ON_PLATE_Z if np.linalg.norm(bowl[:2] - plate[:2]) < 0.05 else (
            BOWL_ON_TABLE_Z)

    def step(self, action: np.ndarray) -> None:
        move = self.gain * (action[:3] - self.eef)
        self.eef = self.eef + move * min(1.0, self.speed / max(np.linalg.norm(move), 1e-12))
        self.rotation = Rotation.from_rotvec(action[3:6])
        closing = action[6] > 0
        if not closing:
            self.spread = 0.0
        self.opening = float(np.clip(self.opening + (-0.01 if closing else 0.01),
                                     0.001 + self.spread, 0.08))
        bowl = self.poses.get(Entity.BOWL)
        if bowl is not None:
            rim = np.linalg.norm(self.eef[:2] - bowl.pos[:2])
            if closing and self.held is None and abs(rim - GRASPS[Entity.BOWL].rim_radius) < 0.01 \
                    and abs(self.eef[2] - bowl.pos[2] - GRASPS[Entity.BOWL].height) < 0.01:
                self.held = bowl.pos - self.eef
            if not closing:
                self.held = None
            if self.held is not None:
                self.opening = max(self.opening, 0.0035)
                want = self.eef + self.held
                if want[2] < self.bowl_support():  # supported: the pinch slips up the wall
                    want[2] = self.bowl_support()
                    self.held = want - self.eef
                bowl.pos[:] = want
            else:
                bowl.pos[2] = self.bowl_support()
        if self.pushed is not None and self.eef[2] < TABLE_Z + 0.03:
            obj = self.poses[self.pushed].pos
            gap = obj[:2] - self.eef[:2]
            reach = self.pushed_radius + self.finger
            if np.linalg.norm(gap) < reach:
                obj[:2] = self.eef[:2] + gap / np.linalg.norm(gap) * reach
                if closing and self.wedge:  # the object's edge wedges between the fingertips
                    self.spread += self.wedge
                    self.opening = 0.001 + self.spread

    def obs(self) -> dict:
        names = list(self.poses)
        return {"object_names": [e.value for e in names],
                "object_poses": [[*self.poses[e].pos, *self.poses[e].quat] for e in names],
                "eef_pos": self.eef.copy(), "eef_quat": self.rotation.as_quat(scalar_first=True),
                "gripper_opening": np.array([self.opening]), "joint_pos": HOME_WRIST_JOINTS,
                "knob_angle": np.array([0.0])}


def _drive(world: _ToyWorld, expert: ScriptedExpert, graph, steps: int = 3000):
    """Run ``expert`` on ``graph`` in the toy world; yields (segment name, obs, chunk) per
    chunk until the plan has finished."""
    expert.reset(graph.instruction if hasattr(graph, "instruction") else "", graph)
    for _ in range(steps):
        obs = world.obs()
        out = expert.infer(obs)
        if out["progress"] >= 1.0:
            return
        yield expert.segments[-1].name, obs, out["actions"]
        for action in out["actions"]:
            world.step(action)


def test_the_bowl_is_set_down_on_the_plate_before_it_is_let_go() -> None:
    """CoMani-Seq sequence 2, inits 11 and 13 (issue 14): the put planned the release with the
    bowl PLACE_DROP above the plate box's top, ~2 cm above the dished floor where it rests, so
    it hung touching only the fingers; opening, it stayed hooked on the outer finger, was
    dragged 3.4 cm with it and lifted 9 cm by the retreat, and fell across the plate's rim
    (tilted 14.9 deg). The expert now lowers it on until its support holds it."""
    task = parse_task_ref("12", Suite.MOD)  # Put the bowl on the plate.
    graph = task.subtasks[0]
    poses = _poses_far_except(bowl=(-0.06, 0.08), plate=(0.03, -0.30))
    poses[Entity.BOWL].pos[2] = BOWL_ON_TABLE_Z
    poses[Entity.PLATE].pos[2] = PLATE_ORIGIN_Z
    world = _ToyWorld(poses, eef=np.array([-0.1, 0.0, 1.3]))
    phases, above_rest = [], None
    for name, obs, _chunk in _drive(world, make_policy(), graph):
        phases.append(name)
        if name == "release" and above_rest is None:
            bowl = Pose.from_list(obs["object_poses"][obs["object_names"].index("bowl")])
            above_rest = float(bowl.pos[2] - BOWL_ON_PLATE_Z)
    assert "carry" in phases and above_rest is not None, phases
    assert above_rest < 1e-3  # resting on the plate's floor when the fingers start to open
    assert world.held is None and world.poses[Entity.BOWL].pos[2] == pytest.approx(
        BOWL_ON_PLATE_Z)


def test_a_wedged_object_is_let_go_before_the_pusher_backs_off() -> None:
    """CoMani-Act task 6, init 23 (issue 14): on a push along x the cream cheese's edge wedged
    between the closed fingertips (they spread from 1 to 5 mm): it was pushed on, held between
    the fingers for 12% of its path (10% allowed), and the closed back-off dragged it onto its
    side. A push whose fingers spread past PUSH_WEDGE_OPENING now ends there, and the fingers
    open where they are before backing off."""
    from comani.experts import scripted

    task = parse_task_ref("6", Suite.ACT)  # Sweep the cream cheese to the right of the stove.
    graph = task.subtasks[0]
    poses = _poses_far_except(stove=(0.0, 0.10), cream_cheese=(-0.25, -0.05))
    poses[Entity.CREAM_CHEESE].pos[2] = TABLE_Z + 0.009
    world = _ToyWorld(poses, eef=np.array([-0.1, 0.0, 1.3]), pushed=Entity.CREAM_CHEESE,
                      wedge=0.0005)
    names, spread_pushing = [], []
    for name, obs, _chunk in _drive(world, make_policy(), graph):
        names.append(name)
        if name == "push":
            spread_pushing.append(float(obs["gripper_opening"][0]))
        if len(names) > 1 and names[-2] == "let_go" and name != "let_go":
            break
    assert "let_go" in names, names
    # caught within a chunk (PUSH_CHUNK steps) of spreading past the limit
    assert max(spread_pushing) <= scripted.PUSH_WEDGE_OPENING + scripted.PUSH_CHUNK * 0.0005
    first = names.index("let_go")
    assert names[first - 1] == "push"
    assert world.opening > 0.03  # the fingers opened where they were, before moving off
