"""The paper's protocol details: CoMani-Seq's shared 1,500-step budget, the encoder depth of the
``paper`` config, RPC in the merged-entity ablation, six-keypoint pose recovery and the
switching mode of every reference row."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_rollout import KinematicEnv, TeleportExpert

from comani.evaluation import run_episode, step_budget
from comani.evaluation.rollout import SEQUENCE_STEP_BUDGET
from comani.tasks import Subtask, Suite, parse_task_ref

SEQ_3 = parse_task_ref("3", Suite.SEQ)


class DawdlingExpert(TeleportExpert):
    """Holds still for ``idle_steps`` steps of the first subtask, then acts like the expert."""

    def __init__(self, idle_steps: int) -> None:
        super().__init__()
        self.idle_steps, self.idled = idle_steps, 0

    def reset(self, instruction: str, graph: Subtask) -> None:
        super().reset(instruction, graph)
        self.first = len(self.resets) == 1

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        if self.first and self.idled < self.idle_steps:
            self.idled += 10
            return {"actions": [[*obs["eef_pos"], 0, 0, 0, -1.0]] * 10, "progress": 0.0}
        return super().infer(obs)


def test_sequence_budget_is_1500_steps_shared_by_its_subtasks() -> None:
    assert SEQUENCE_STEP_BUDGET == 1500 and step_budget(SEQ_3) == 1500
    assert step_budget(parse_task_ref("0", Suite.MOD)) == 300
    # 600 idle steps in subtask 1 exceed the old 500-per-subtask cap, not the shared budget.
    slow = run_episode(KinematicEnv(), DawdlingExpert(600), SEQ_3, 0, switch="es")
    assert [e.cause for e in slow.switches] == ["goal"] * 3, slow.reason
    assert slow.subtasks[0].end_step > 500 and slow.success
    # A policy that never finishes stops at the shared budget, in its first subtask.
    stuck = run_episode(KinematicEnv(), DawdlingExpert(10_000), SEQ_3, 0, switch="es")
    assert stuck.steps == 1500 and [e.cause for e in stuck.switches] == ["budget"]


# -- GraphPoint: encoder depth, merged-entity RPC, shipped checkpoint ------------------------


def test_paper_config_has_eight_local_global_pairs_and_the_old_shape_stays_named() -> None:
    from policies.graphpoint import GraphPointModel, get_config
    from policies.graphpoint.training import build_language_cache

    for name, pairs in (("paper", 8), ("paper-4pairs", 4)):
        cfg = get_config(name, text_encoder="fake")
        model = GraphPointModel(cfg, build_language_cache(cfg))
        assert len(model.local_blocks) == len(model.global_blocks) == pairs, name
    assert get_config("paper-4pairs").to_dict() == {
        **get_config("paper").to_dict(), "enc_layers": 8, "name": "paper-4pairs"}


def test_merged_entity_ablation_keeps_rpc(tmp_path: Path, monkeypatch: Any) -> None:
    import torch
    from torch.utils.data import default_collate

    from policies.common.dataset import write_synthetic_dataset
    from policies.graphpoint import GraphPointModel, get_config
    from policies.graphpoint import modeling_graphpoint as modeling
    from policies.graphpoint.training import build_language_cache, fit_normalizer, make_dataset

    data = write_synthetic_dataset(tmp_path / "mod.hdf5", [parse_task_ref("0", Suite.MOD)],
                                   demos_per_task=1, length=12)
    collapsed = []
    real = modeling.role_aware_point_collapse

    def spy(*args: Any) -> Any:
        collapsed.append(args[3].tolist())  # the patient flags
        return real(*args)

    monkeypatch.setattr(modeling, "role_aware_point_collapse", spy)
    for rpc_prob in (1.0, 0.0):
        cfg = get_config("tiny", "merged_entities", rpc_prob=rpc_prob)
        model = GraphPointModel(cfg, build_language_cache(cfg))
        dataset = make_dataset(data, cfg, split=None)
        model.normalizer = fit_normalizer(model, dataset)
        torch.manual_seed(0)
        loss, _ = model.compute_loss(default_collate([dataset[i] for i in (0, 5, 9)]))
        assert torch.isfinite(loss)
    assert collapsed == [[True, True, True]]  # collapsed with p=1; not even called with p=0


#: The shipped checkpoint's predicted keypoints (camera frame; first and last step of the
#: chunk) and progress on a fixed synthetic observation, recorded before the ``paper`` config
#: and the pose fit changed: architecture changes must leave the ``small`` model as it was.
SHIPPED_FIRST_STEP = [[0.113553, 1.07917, -0.492452], [0.153312, 1.109665, -0.449531],
                      [0.073357, 1.109645, -0.450137], [0.150945, 1.135316, -0.41378],
                      [0.077253, 1.136319, -0.413156], [0.114539, 1.135674, -0.413662]]
SHIPPED_LAST_STEP = [[0.154597, 1.069506, -0.509058], [0.192709, 1.102826, -0.468203],
                     [0.114494, 1.098499, -0.465748], [0.189062, 1.129475, -0.43223],
                     [0.118105, 1.124243, -0.428755], [0.153083, 1.126821, -0.430568]]
SHIPPED_PROGRESS = 0.5844675


def test_shipped_small_checkpoint_loads_and_predicts_as_before(monkeypatch: Any) -> None:
    from policies.common.dataset import synthetic_demo
    from policies.graphpoint import MOD_ACT_CHECKPOINT, make_policy
    from policies.graphpoint import policy_graphpoint as modeling

    captured: dict[str, np.ndarray] = {}
    real = modeling.keypoints_to_action

    def spy(keypoints: np.ndarray, gripper: np.ndarray, cam: np.ndarray) -> np.ndarray:
        captured["keypoints"] = keypoints.copy()
        return real(keypoints, gripper, cam)

    monkeypatch.setattr(modeling, "keypoints_to_action", spy)
    policy = make_policy(MOD_ACT_CHECKPOINT, freeze=False)
    assert policy.model.config.name == "small" and len(policy.model.local_blocks) == 2
    task = parse_task_ref("13", Suite.MOD)
    demo = synthetic_demo(task, 30, np.random.default_rng(0))
    policy.set_seed(0)
    policy.reset(task.instruction, task.subtasks[0])
    for t in (0, 10, 20):
        out = policy.infer({k: demo[f"obs/{k}"][t] for k in
                            ("actor_points", "patient_points", "target_points", "cam_extrinsics")})
    assert out["progress"] == pytest.approx(SHIPPED_PROGRESS, abs=1e-4)
    np.testing.assert_allclose(captured["keypoints"][0], SHIPPED_FIRST_STEP, atol=1e-4)
    np.testing.assert_allclose(captured["keypoints"][-1], SHIPPED_LAST_STEP, atol=1e-4)


# -- pose recovery -----------------------------------------------------------------------


def test_pose_recovery_fits_all_six_keypoints() -> None:
    from comani.sim.gripper_keypoints import RIGID_KEYPOINTS, gripper_keypoints, kabsch
    from comani.sim.rotations import rotvec_to_matrix
    from policies.common.keypoint_actions import fit_pose, keypoints_to_poses

    rot, pos = rotvec_to_matrix(np.array([2.9, 0.3, -0.2])), np.array([0.1, -0.2, 0.9])
    exact = gripper_keypoints(pos, rot, 0.05)
    got_pos, got_rot = fit_pose(exact)
    np.testing.assert_allclose(got_pos, pos, atol=1e-9)
    np.testing.assert_allclose(got_rot, rot, atol=1e-9)
    # Moving only a fingertip moves the six-point fit (a four-point fit ignores the tips).
    moved = exact.copy()
    moved[3] += rot @ np.array([0.0, 0.0, 0.01])
    assert np.linalg.norm(fit_pose(moved)[0] - pos) > 1e-3
    # Under i.i.d. noise the six-point fit is the more accurate one.
    rng = np.random.default_rng(0)
    six, four = [], []
    for _ in range(300):
        noisy = exact + rng.normal(0, 0.005, exact.shape)
        six.append(np.linalg.norm(fit_pose(noisy)[0] - pos))
        reference = gripper_keypoints(np.zeros(3), np.eye(3),
                                      np.linalg.norm(noisy[3] - noisy[4]))
        idx = list(RIGID_KEYPOINTS)
        four.append(np.linalg.norm(kabsch(reference[idx], noisy[idx])[1] - pos))
    assert np.mean(six) < 0.85 * np.mean(four)
    identity = np.eye(4)[None]
    poses = keypoints_to_poses(exact[None, None], identity)
    np.testing.assert_allclose(poses[0, 0, :3], pos, atol=1e-9)


# -- reference rows: switching mode --------------------------------------------------------


def test_every_reference_row_records_its_switching_mode() -> None:
    from comani import metrics, tables

    reference = metrics.load_reference()
    assert set(reference["switch"]) == {"es", "ss", "unstated"}
    modes = reference.groupby(["table", "method", "variant"])["switch"].agg(set)
    assert modes[("II", "GraphPoint", "")] == {"ss"} == modes[("III", "GraphPoint", "")]
    assert modes[("II", "CbF", "")] == {"es"}  # its run is named "...-oracle-..."
    assert modes[("V", "GraphPoint", "Raw language conditioning")] == {"ss"}
    assert modes[("V", "GraphPoint", "w/o RPC")] == {"unstated"}
    assert modes[("IV", "GraphPoint", "")] == {"es", "ss"}
    labels = [r.label for r in tables.build_table(None, Suite.MOD, reference="paper").rows]
    assert "GraphPoint SS (paper)" in labels and "DP3 ES (paper)" in labels
    ablation = tables.build_table(None, Suite.MOD, reference="paper-ablation")
    assert "GraphPoint w/o RPC ES/SS? (paper)" in [r.label for r in ablation.rows]
    assert any(note.startswith("ES/SS?: the paper does not say") for note in ablation.notes)
