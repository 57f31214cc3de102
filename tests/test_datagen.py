"""MimicGen pose algebra, segmentation and the resumable generation driver (no simulator)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from test_hdf5 import make_demo

from comani.datagen.generate import (
    FactorySpec,
    GenerationError,
    RunSettings,
    Slot,
    SlotResult,
    default_tasks,
    demos_dir,
    run_generation,
)
from comani.datagen.hdf5 import Dataset
from comani.datagen.mimicgen import (
    Frame,
    GenerationConfig,
    MotionLimits,
    NoiseConfig,
    Segment,
    Selection,
    SourceDemo,
    plan_segment,
    relative_segment_poses,
    run_attempt,
    segments_from_boundaries,
    select_source,
)
from comani.datagen.poses import (
    action_from_pose,
    interpolate_poses,
    make_pose,
    pose_from_action,
    retarget,
    rotation_angle,
)
from comani.datagen.stats import stats_path
from comani.sim.rotations import matrix_to_quat, matrix_to_rotvec, quat_to_matrix, rotvec_to_matrix
from comani.tasks import Entity, PaperIndex, Suite, get_task

TESTS = Path(__file__).parent


def yaw(angle: float) -> np.ndarray:
    return rotvec_to_matrix(np.array([0.0, 0.0, angle]))


def random_pose(rng: np.random.Generator) -> np.ndarray:
    return make_pose(rng.normal(size=3), rotvec_to_matrix(rng.normal(size=3)))


def pos_quat(pose: np.ndarray) -> np.ndarray:
    return np.concatenate([pose[:3, 3], matrix_to_quat(pose[:3, :3])])


# ------------------------------------------------------------------------------------------
# Pose algebra
# ------------------------------------------------------------------------------------------


def test_rotation_conversions_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        rotvec = rng.normal(size=3)
        rotvec *= min(1.0, 3.0 / np.linalg.norm(rotvec))  # stay below pi
        rot = rotvec_to_matrix(rotvec)
        np.testing.assert_allclose(matrix_to_rotvec(rot), rotvec, atol=1e-9)
        np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(rot)), rot, atol=1e-9)
    half_turn = rotvec_to_matrix(np.array([0.0, np.pi, 0.0]))
    np.testing.assert_allclose(rotvec_to_matrix(matrix_to_rotvec(half_turn)), half_turn,
                               atol=1e-9)


def test_action_pose_round_trip():
    action = np.array([0.1, -0.2, 1.0, 0.3, -2.0, 0.5, 1.0])
    np.testing.assert_allclose(action_from_pose(pose_from_action(action), 1.0), action, atol=1e-9)


def test_retarget_to_the_same_frame_is_identity():
    rng = np.random.default_rng(1)
    poses = np.stack([random_pose(rng) for _ in range(5)])
    frame = random_pose(rng)
    np.testing.assert_allclose(retarget(poses, frame, frame), poses, atol=1e-12)


def test_retarget_to_a_moved_frame_moves_rigidly():
    rng = np.random.default_rng(2)
    poses = np.stack([random_pose(rng) for _ in range(6)])
    old = make_pose(np.array([0.1, 0.2, 0.8]), yaw(0.3))
    new = make_pose(np.array([-0.2, 0.1, 0.8]), yaw(1.1))
    moved = retarget(poses, old, new)
    # pairwise distances preserved, and the poses keep their pose relative to the object
    for i in range(6):
        for j in range(6):
            assert np.linalg.norm(moved[i, :3, 3] - moved[j, :3, 3]) == pytest.approx(
                np.linalg.norm(poses[i, :3, 3] - poses[j, :3, 3]))
        np.testing.assert_allclose(np.linalg.inv(new) @ moved[i], np.linalg.inv(old) @ poses[i],
                                   atol=1e-12)
    # a pure translation of the frame translates every pose by the same vector
    shifted = retarget(poses, old, make_pose(old[:3, 3] + [0.05, -0.1, 0.0], old[:3, :3]))
    np.testing.assert_allclose(shifted[:, :3, 3] - poses[:, :3, 3],
                               np.tile([0.05, -0.1, 0.0], (6, 1)), atol=1e-12)


def test_interpolation_endpoints_and_midpoint():
    start = make_pose(np.zeros(3), np.eye(3))
    end = make_pose(np.array([0.4, 0.0, -0.2]), yaw(1.0))
    path = interpolate_poses(start, end, 4)
    assert path.shape == (4, 4, 4)
    np.testing.assert_allclose(path[-1], end)
    np.testing.assert_allclose(path[0][:3, 3], [0.1, 0.0, -0.05])
    assert rotation_angle(start[:3, :3], path[1][:3, :3]) == pytest.approx(0.5)
    assert rotation_angle(end[:3, :3], path[1][:3, :3]) == pytest.approx(0.5)
    np.testing.assert_allclose(interpolate_poses(start, end, 1)[0], end)
    with pytest.raises(ValueError):
        interpolate_poses(start, end, 0)


# ------------------------------------------------------------------------------------------
# Segments, sources, planning
# ------------------------------------------------------------------------------------------


def mod_task(index: int):
    return get_task(Suite.MOD, PaperIndex(Suite.MOD, index))


def test_segment_references_follow_the_subtask():
    put_right = mod_task(2).subtasks[0]  # bowl to the right of the plate
    segs = segments_from_boundaries(put_right, [10, 30], 50)
    assert [(s.start, s.end) for s in segs] == [(0, 10), (10, 30), (30, 50)]
    # the bowl and plate are round: position only
    assert [(s.reference, s.frame) for s in segs] == [
        (Entity.BOWL, Frame.POSITION), (Entity.PLATE, Frame.POSITION),
        (Entity.PLATE, Frame.POSITION)]
    put_on = mod_task(0).subtasks[0]  # bowl on the stove: the burner is off-centre, follow yaw
    assert segments_from_boundaries(put_on, [10], 20)[1].frame is Frame.YAW
    cheese_right = mod_task(7).subtasks[0]  # cream cheese right of the stove
    assert [s.frame for s in segments_from_boundaries(cheese_right, [10], 20)] == [
        Frame.YAW, Frame.POSITION]
    rotate = get_task(Suite.ACT, PaperIndex(Suite.ACT, 3)).subtasks[0]  # knob
    # the knob's motions follow the stove (datasets store only the six objects' poses)
    assert {s.reference for s in segments_from_boundaries(rotate, [5, 9], 12)} == {
        Entity.STOVE}


def line_source(name: str, bowl_xy: tuple[float, float], plate_xy=(0.0, -0.2),
                length: int = 20) -> SourceDemo:
    """A synthetic source: approach the bowl (10 steps), carry from above it to the plate."""
    bowl = np.array([*bowl_xy, 0.85])
    plate = np.array([*plate_xy, 0.85])
    actions = np.zeros((length, 7))
    half = length // 2
    actions[:half, :3] = bowl + np.linspace([0, 0, 0.2], [0, 0, 0.0], half)
    up = np.array([0.0, 0.0, 1.0])
    actions[half:, :3] = np.linspace(bowl + 0.15 * up, plate + 0.05 * up, length - half)
    actions[:, 3:6] = [np.pi, 0.0, 0.0]  # pointing down
    actions[:half, 6] = -1.0
    actions[half:, 6] = 1.0
    poses = {Entity.BOWL: np.tile([*bowl, 1, 0, 0, 0], (length, 1)),
             Entity.PLATE: np.tile([*plate, 1, 0, 0, 0], (length, 1))}
    segs = (Segment(0, half, Entity.BOWL), Segment(half, length, Entity.PLATE, Frame.POSITION))
    return SourceDemo(name, actions, poses, segs)


def test_source_demo_validates_tiling():
    src = line_source("a", (0.1, 0.1))
    with pytest.raises(ValueError, match="tile"):
        SourceDemo("b", src.actions, src.entity_poses, src.segments[:1])


def test_boundary_offsets_move_and_clip():
    src = line_source("a", (0.1, 0.1))
    assert src.with_boundary_offsets([3]).segments[0].end == 13
    assert src.with_boundary_offsets([3]).segments[1].start == 13
    assert src.with_boundary_offsets([50]).segments[0].end == 19  # clipped, both non-empty


def test_relative_poses_do_not_depend_on_where_the_object_was():
    a, b = line_source("a", (0.1, 0.1)), line_source("b", (-0.2, 0.3))
    np.testing.assert_allclose(relative_segment_poses(a, 0), relative_segment_poses(b, 0),
                               atol=1e-12)


def test_nearest_neighbour_selection():
    sources = [line_source("near", (0.1, 0.1)), line_source("far", (0.4, -0.3))]
    frame = make_pose(np.array([0.12, 0.1, 0.85]), np.eye(3))
    rng = np.random.default_rng(0)
    picks = {select_source(sources, 0, frame, Selection.NEAREST, rng, top_k=1).name
             for _ in range(10)}
    assert picks == {"near"}
    picks = {select_source(sources, 0, frame, Selection.RANDOM, rng).name for _ in range(40)}
    assert picks == {"near", "far"}


def test_carry_selection_prefers_the_source_that_needs_no_detour():
    # both sources carry to the same plate; only one picked its bowl up where ours stands
    here, there = line_source("here", (0.1, 0.1)), line_source("there", (-0.2, 0.3))
    tcp = pose_from_action(here.actions[here.segments[0].end - 1])  # just grasped, at "here"
    frame = here.reference_frame(1)
    rng = np.random.default_rng(0)
    picks = {select_source([there, here], 1, frame, Selection.NEAREST, rng, top_k=1,
                           tcp_pose=tcp).name for _ in range(5)}
    assert picks == {"here"}


def test_plan_segment_in_the_source_frame_replays_the_source():
    src = line_source("a", (0.1, 0.1))
    tcp = pose_from_action(src.actions[0])
    actions, n_interp = plan_segment(src, 0, src.reference_frame(0), tcp, -1.0)
    np.testing.assert_allclose(actions[n_interp:], src.actions[:10], atol=1e-9)
    np.testing.assert_allclose(actions[n_interp - 1], src.actions[0], atol=1e-9)  # joins it


class StubScene:
    """Objects that stay where they are put; the TCP follows each target exactly."""

    def __init__(self, poses: dict[Entity, np.ndarray], tcp: np.ndarray) -> None:
        self.poses, self.pose, self.gripper, self.executed = poses, tcp, -1.0, []

    def entity_poses(self):
        return self.poses

    def tcp(self):
        return self.pose, self.gripper

    def step(self, action):
        self.executed.append(action)
        self.pose, self.gripper = pose_from_action(action), float(action[6])
        return False


def test_attempt_follows_moved_objects():
    sources = [line_source("a", (0.1, 0.1))]
    bowl, plate = np.array([0.2, 0.25, 0.85]), np.array([-0.1, -0.3, 0.85])
    scene = StubScene({Entity.BOWL: np.array([*bowl, 1, 0, 0, 0]),
                       Entity.PLATE: np.array([*plate, 1, 0, 0, 0])},
                      make_pose(np.array([0.0, 0.0, 1.2]), rotvec_to_matrix([np.pi, 0, 0])))
    config = GenerationConfig(boundary_offset=(0, 0), noise=NoiseConfig(0.0, 0.0))
    plan = run_attempt(sources, scene, config, np.random.default_rng(0))
    assert not plan.truncated and plan.source_names == ["a", "a"]
    grasp_target = plan.actions[plan.boundaries[0] - 1]  # last target of the approach
    np.testing.assert_allclose(grasp_target[:3], bowl, atol=1e-9)
    final = plan.actions[-1]
    np.testing.assert_allclose(final[:3], plate + np.array([0, 0, 0.05]), atol=1e-9)
    assert final[6] == 1.0
    # the joining interpolation holds the gripper that was commanded last (open), and the
    # carried segment then closes it as the source did
    assert plan.actions[plan.boundaries[0]][6] == -1.0
    assert plan.actions[plan.boundaries[0] - 1][6] == -1.0


def test_transit_segment_starts_at_the_moved_patient_and_ends_at_the_target():
    from dataclasses import replace

    src = line_source("a", (0.1, 0.1))
    carry = replace(src.segments[1], origin=Entity.BOWL, blend_steps=8)
    src = SourceDemo("a", src.actions, src.entity_poses, (src.segments[0], carry))
    bowl, plate = np.array([-0.2, 0.3, 0.85]), np.array([0.05, -0.25, 0.85])
    frame = make_pose(plate, np.eye(3))
    tcp = make_pose(bowl + np.array([0, 0, 0.15]), rotvec_to_matrix([np.pi, 0, 0]))
    actions, n_join = plan_segment(src, 1, frame, tcp, 1.0,
                                   current_origin=make_pose(bowl, np.eye(3)))
    carried = actions[n_join:]
    np.testing.assert_allclose(carried[0, :3], bowl + np.array([0, 0, 0.15]), atol=1e-9)
    np.testing.assert_allclose(carried[-1, :3], plate + np.array([0, 0, 0.05]), atol=1e-9)
    assert n_join == MotionLimits().min_steps  # no detour to where the source's bowl stood
    # without the blend, the rigid transform starts above the source's bowl, shifted
    _, n_rigid = plan_segment(line_source("a", (0.1, 0.1)), 1, frame, tcp, 1.0)
    assert n_rigid > 20


def test_sources_with_different_segment_counts_are_refused():
    one = line_source("a", (0.1, 0.1))
    merged = SourceDemo("b", one.actions, one.entity_poses, (Segment(0, 20, Entity.BOWL),))
    scene = StubScene({}, np.eye(4))
    with pytest.raises(ValueError, match="number of segments"):
        run_attempt([one, merged], scene, GenerationConfig(), np.random.default_rng(0))


def test_expert_phases_merge_into_object_centric_segments():
    from types import SimpleNamespace

    from comani.datagen.source_demos import active_length, expert_segments

    def phase(name, ref, a, b):
        return SimpleNamespace(name=name, relative_to=ref, start=a, end=b)

    subtask = mod_task(2).subtasks[0]  # bowl right of plate
    policy = SimpleNamespace(segments=[
        phase("approach", Entity.BOWL, 0, 20), phase("descend", Entity.BOWL, 20, 30),
        phase("grasp", Entity.BOWL, 30, 40), phase("lift", Entity.BOWL, 40, 50),
        phase("carry", Entity.PLATE, 50, 80), phase("release", Entity.PLATE, 80, 90)])
    segs = expert_segments(policy, subtask, 90)
    assert [(s.start, s.end, s.reference) for s in segs] == [(0, 50, Entity.BOWL),
                                                             (50, 90, Entity.PLATE)]
    assert expert_segments(SimpleNamespace(segments=[]), subtask, 90) is None
    knob = get_task(Suite.ACT, PaperIndex(Suite.ACT, 3)).subtasks[0]
    turn = SimpleNamespace(segments=[phase("grasp", Entity.STOVE_KNOB, 0, 10),
                                     phase("turn", Entity.STOVE_KNOB, 10, 30)])
    assert [s.reference for s in expert_segments(turn, knob, 30)] == [Entity.STOVE]
    # an expert idling at the end is trimmed to its last change of command (+ a short tail)
    actions = np.zeros((50, 7))
    actions[:20, 0] = np.linspace(0, 1, 20)
    actions[20:, 0] = 1.0  # then holds still
    assert active_length(actions, tail=5) == 25


# ------------------------------------------------------------------------------------------
# Driver: slots, parts, resume
# ------------------------------------------------------------------------------------------


class FakeFactory:
    """A stand-in for the simulator: every third attempt fails; optional delay per attempt."""

    def __init__(self, delay: float = 0.0) -> None:
        self.delay = delay

    def generate(self, slot, seed, max_attempts, on_attempt):
        attempts = 0
        for attempt in range(max_attempts):
            time.sleep(self.delay)
            attempts += 1
            ok = (seed + attempt) % 3 != 0
            on_attempt(ok)
            if ok:
                demo = make_demo(slot.task.paper_index.value, 4 + slot.index % 3, seed % 1000)
                demo.meta["seed"] = seed
                return SlotResult(demo, attempts, 0.01, {"env_name": "CoMani-mod", "type": 1,
                                                         "env_kwargs": {}})
        return SlotResult(None, attempts, 0.01, {})


def settings(tmp_path: Path, demos: int = 3, workers: int = 0, **kwargs) -> RunSettings:
    tasks = tuple(mod_task(i) for i in (2, 3))
    return RunSettings(suite=Suite.MOD, tasks=tasks, demos=demos, out=tmp_path / "mod.hdf5",
                       factory=FactorySpec("test_datagen:FakeFactory", kwargs), workers=workers,
                       identity={"obs": ["points"]})


def slot_keys(path: Path) -> list[tuple[int, int]]:
    with Dataset(path) as ds:
        return [(ds.demo_meta(n)["paper_index"], ds.demo_meta(n)["slot"]) for n in ds.names]


def test_generate_in_process_writes_every_slot_once(tmp_path):
    report = run_generation(settings(tmp_path))
    assert report.demos == 6 and report.new_demos == 6
    assert slot_keys(tmp_path / "mod.hdf5") == [(2, 0), (2, 1), (2, 2), (3, 0), (3, 1), (3, 2)]
    with Dataset(tmp_path / "mod.hdf5") as ds:
        assert ds.check() == []
        assert ds.meta["suite"] == "mod"
    import json

    stats = json.loads(stats_path(tmp_path / "mod.hdf5").read_text())
    assert stats["successes"] == 6
    assert stats["attempts"] >= 6
    task_rows = {row["paper_index"]: row for row in stats["tasks"]}
    assert task_rows[2]["code_id"] == 3 and task_rows[3]["code_id"] == 5


def test_resume_after_crash_neither_loses_nor_duplicates(tmp_path):
    run_generation(settings(tmp_path))
    parts = demos_dir(tmp_path / "mod.hdf5")
    # a crash: the final file never written, one part cut in half, a temporary left over
    (tmp_path / "mod.hdf5").unlink()
    damaged = parts / "mod-03_slot001.hdf5"
    damaged.write_bytes(damaged.read_bytes()[:300])
    (parts / ".mod-02_slot002.hdf5.123.tmp").write_bytes(b"partial")
    (parts / "mod-02_slot000.hdf5").unlink()
    report = run_generation(settings(tmp_path))
    assert report.new_demos == 2  # the deleted and the damaged one, nothing else
    keys = slot_keys(tmp_path / "mod.hdf5")
    assert len(keys) == len(set(keys)) == 6
    assert not list(parts.glob("*.tmp"))


def test_more_demos_later_extends_the_dataset(tmp_path):
    run_generation(settings(tmp_path, demos=2))
    report = run_generation(settings(tmp_path, demos=3))
    assert report.new_demos == 2 and report.demos == 6


def test_resume_with_other_settings_is_refused(tmp_path):
    run_generation(settings(tmp_path, demos=1))
    changed = settings(tmp_path, demos=1)
    changed.identity = {"obs": ["rgb"]}
    with pytest.raises(GenerationError, match="--fresh"):
        run_generation(changed)
    changed.fresh = True
    assert run_generation(changed).new_demos == 2


def test_slot_seeds_are_distinct_and_stable():
    task = mod_task(2)
    seeds = {Slot(task, k).seed(0) for k in range(100)}
    assert len(seeds) == 100
    assert Slot(task, 5).seed(0) == Slot(task, 5).seed(0) != Slot(task, 5).seed(1)


def test_default_task_sets():
    assert [t.paper_index.value for t in default_tasks(Suite.MOD)] == list(range(12))
    assert len(default_tasks(Suite.MOD, include_ood=True)) == 18
    assert [t.paper_index.value for t in default_tasks(Suite.SEQ)] == [0, 1, 5, 6, 9, 10]
    assert [t.paper_index.value for t in default_tasks(Suite.SEQ, True)] == [
        0, 1, 5, 6, 9, 10, 12, 13, 16]
    assert all(t.suite is Suite.MOD for t in default_tasks(Suite.SEQ))
    assert [t.paper_index.value for t in default_tasks(Suite.ACT)] == list(range(7))


KILL_SCRIPT = textwrap.dedent("""
    import sys
    from pathlib import Path
    sys.path.insert(0, {tests!r})
    from test_datagen import settings
    from comani.datagen.generate import run_generation
    run_generation(settings(Path({tmp!r}), demos=6, workers=2, delay=0.15))
""")


def test_kill_9_then_rerun_completes_without_duplicates(tmp_path):
    script = KILL_SCRIPT.format(tests=str(TESTS), tmp=str(tmp_path))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS.parent), str(TESTS)])}
    proc = subprocess.Popen([sys.executable, "-c", script], env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    parts = demos_dir(tmp_path / "mod.hdf5")
    deadline = time.time() + 60
    while time.time() < deadline and len(list(parts.glob("*.hdf5"))) < 3:
        time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read().decode()
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = len(list(parts.glob("*.hdf5")))
    assert 3 <= before < 12
    report = run_generation(settings(tmp_path, demos=6, workers=0))
    keys = slot_keys(tmp_path / "mod.hdf5")
    assert len(keys) == len(set(keys)) == 12
    assert report.new_demos == 12 - before


# ------------------------------------------------------------------------------------------
# On the simulator
# ------------------------------------------------------------------------------------------


@pytest.mark.sim
@pytest.mark.slow
def test_generate_one_demo_on_the_simulator_and_replay_it(tmp_path):
    """Record 2 expert sources, generate 1 demo of mod:2, replay it exactly, reuse it as source."""
    pytest.importorskip("mujoco")
    from comani.datagen.generate import parts_dir
    from comani.datagen.hdf5 import OBJECT_NAMES
    from comani.datagen.verify import ReplayChecker

    out = tmp_path / "mod.hdf5"

    def settings_for(path: Path, **extra) -> RunSettings:
        kwargs = {"suite": "mod", "parts": str(parts_dir(path)), "num_sources": 2, **extra}
        return RunSettings(Suite.MOD, (mod_task(2),), 1, path,
                           FactorySpec("comani.datagen.simgen:MimicGenFactory", kwargs),
                           workers=0, max_attempts=6)

    report = run_generation(settings_for(out))
    assert report.demos == 1 and not report.failed_slots
    with Dataset(out) as ds:
        assert ds.check() == []
        demo = ds.demo(ds.names[0])
        assert demo.meta["paper_index"] == 2 and demo.meta["code_id"] == 3
        assert demo.meta["init_index"] == -1  # a generation scene, not an evaluation one
        assert np.abs(demo.obs["patient_points"]).sum() > 0
        segments = demo.meta["mimicgen"]["segments"]
        assert [s["reference"] for s in segments] == ["bowl", "plate"]
        try:
            from comani.sim.scene_sets import load_scene_set

            eval_states = load_scene_set(Suite.MOD).states
        except Exception:  # no evaluation scene file yet
            eval_states = ()
        start = demo.obs["object_poses"][0, :, :3]
        for state in eval_states:
            stored = np.array([state.poses[Entity(n)].pos for n in OBJECT_NAMES])
            assert np.abs(stored - start).max() > 1e-3
        checker = ReplayChecker.for_dataset(ds)
        try:
            result = checker.replay(demo)
        finally:
            checker.close()
    assert result.success, result.reason
    assert result.drift < 1e-6  # float32 actions are executed as stored: an exact replay
    # the generated demo is itself a valid MimicGen source (--source PATH)
    again = tmp_path / "again.hdf5"
    report = run_generation(settings_for(again, source_path=str(out)))
    assert report.demos == 1
