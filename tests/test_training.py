"""The shared pieces every learned policy uses: windowed dataset, normaliser, training loop."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from torch import nn

from comani.tasks import Split, suite_tasks
from policies.common.dataset import DatasetFormatError, WindowDataset, write_synthetic_dataset
from policies.common.normalization import FeatureStats, Normalizer
from policies.common.training import (
    CheckpointMismatchError,
    TrainConfig,
    latest_checkpoint,
    load_checkpoint,
    train_loop,
)

LENGTH = 20


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)  # the CI machines are shared; two threads contend badly


@pytest.fixture(scope="module")
def act_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Act tasks 3 (rotate, ID), 4 (sweep, ID) and 8 (rotate, OOD): 5 demos each."""
    tasks = [t for t in suite_tasks("act") if t.paper_index.value in (3, 4, 8)]
    return write_synthetic_dataset(tmp_path_factory.mktemp("data") / "act.hdf5", tasks,
                                   demos_per_task=5, length=LENGTH)


# -- dataset -------------------------------------------------------------------------------

def test_windows_clamp_at_demo_edges(act_file: Path) -> None:
    ds = WindowDataset(act_file, obs_keys=["actor_points"], future_keys=["actions"], n_obs=4,
                       horizon=5)
    obs, future = ds.window_frames(0, 1)
    assert obs.tolist() == [0, 0, 0, 1]
    assert future.tolist() == [2, 3, 4, 5, 6]
    obs, future = ds.window_frames(0, LENGTH - 2)
    assert future.tolist() == [LENGTH - 1] * 5
    sample = ds[1]
    assert sample["obs"]["actor_points"].shape == (4, 6, 3)
    assert sample["future"]["actions"].shape == (5, 7)
    assert sample["obs_is_pad"].tolist() == [True, True, False, False]
    with h5py.File(act_file) as f:
        name = ds.demos[0].name
        raw = f[f"data/{name}/obs/actor_points"][()]
        actions = f[f"data/{name}/actions"][()]
    np.testing.assert_array_equal(sample["obs"]["actor_points"][0], raw[0])
    # commands from the current step on, observations from the next step on
    np.testing.assert_array_equal(sample["future"]["actions"], actions[1:6])
    future_obs = WindowDataset(act_file, obs_keys=[], future_keys=["actor_points"], horizon=5)[1]
    np.testing.assert_array_equal(future_obs["future"]["actor_points"], raw[2:7])
    assert ds.future_frames(0, LENGTH - 2, "actions").tolist() == [LENGTH - 2] + [LENGTH - 1] * 4
    strided = WindowDataset(act_file, obs_keys=["actor_points"], n_obs=3, obs_stride=4)
    assert strided.window_frames(0, 9)[0].tolist() == [1, 5, 9]
    assert strided[9]["obs_is_pad"].tolist() == [False, False, False]
    assert strided[5]["obs_is_pad"].tolist() == [True, False, False]


def test_ood_tasks_are_left_out_unless_asked(act_file: Path) -> None:
    ds = WindowDataset(act_file, obs_keys=["actor_points"], split=None)
    assert {d.paper_index for d in ds.demos} == {3, 4}
    assert all(d.split == Split.ID.value for d in ds.demos)
    with_ood = WindowDataset(act_file, obs_keys=["actor_points"], split=None, include_ood=True)
    assert {d.paper_index for d in with_ood.demos} == {3, 4, 8}
    only = WindowDataset(act_file, obs_keys=["actor_points"], split=None, tasks={"act": [4]})
    assert {d.paper_index for d in only.demos} == {4}


def test_masks_split_train_and_valid(act_file: Path) -> None:
    train = WindowDataset(act_file, obs_keys=["actor_points"], split="train", include_ood=True)
    valid = WindowDataset(act_file, obs_keys=["actor_points"], split="valid", include_ood=True)
    assert not {d.name for d in train.demos} & {d.name for d in valid.demos}
    assert len(train.demos) + len(valid.demos) == 15
    with pytest.raises(DatasetFormatError, match="mask/test"):
        WindowDataset(act_file, obs_keys=["actor_points"], split="test")


def test_samples_carry_both_task_numbers_and_the_subtask(act_file: Path) -> None:
    ds = WindowDataset(act_file, obs_keys=["actor_points"], start_keys=["patient_points"],
                       split=None)
    sample = ds[0]
    task = sample["task"]
    assert (task["paper_index"], task["code_id"]) == (3, 5)  # Act paper 3 is code 5
    assert task["action"] == "rotate" and task["has_target"] is False
    assert sample["start"]["patient_points"].shape == (32, 3)
    assert "rotate" in ds.vocabulary() and "Rotate the stove knob right." in ds.vocabulary()
    summary = ds.summary()
    assert summary["demos_per_task"] == {"act:3 (code:5)": 5, "act:4 (code:7)": 5}


def test_lazy_keys_read_the_same_frames(act_file: Path) -> None:
    eager = WindowDataset(act_file, obs_keys=["patient_points"], n_obs=3, split=None)
    lazy = WindowDataset(act_file, obs_keys=["patient_points"], n_obs=3, split=None,
                         lazy_keys=["patient_points"])
    for item in (0, 7, len(eager) - 1):
        np.testing.assert_array_equal(eager[item]["obs"]["patient_points"],
                                      lazy[item]["obs"]["patient_points"])


def test_missing_key_and_missing_file_name_the_fix(act_file: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetFormatError, match="obs/rgb"):
        WindowDataset(act_file, obs_keys=["rgb"], split=None)
    with pytest.raises(FileNotFoundError, match="comani generate"):
        WindowDataset(tmp_path / "nope.hdf5", obs_keys=["actor_points"])


def test_fingerprint_changes_with_the_data(act_file: Path, tmp_path: Path) -> None:
    ds = WindowDataset(act_file, obs_keys=["actor_points"], split=None)
    again = WindowDataset(act_file, obs_keys=["actor_points"], split=None)
    assert ds.fingerprint() == again.fingerprint()
    copy = tmp_path / "copy.hdf5"
    copy.write_bytes(act_file.read_bytes())
    with h5py.File(copy, "r+") as f:
        f[f"data/{ds.demos[0].name}/actions"][0, 0] += 0.01
    assert WindowDataset(copy, obs_keys=["actor_points"], split=None).fingerprint() \
        != ds.fingerprint()


# -- normalisation -------------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["meanstd", "minmax", "scale", "identity"])
def test_normalizer_round_trip(mode: str) -> None:
    values = np.random.default_rng(0).normal([1.0, -2.0, 5.0], [0.1, 2.0, 0.5], (500, 3))
    norm = Normalizer()
    norm.fit("x", values, mode=mode)
    restored = Normalizer.from_state_dict(json.loads(json.dumps(norm.state_dict())))
    scaled = restored.normalize("x", values)
    np.testing.assert_allclose(restored.unnormalize("x", scaled), values, atol=1e-5)
    torch_scaled = restored.normalize("x", torch.as_tensor(values, dtype=torch.float32))
    np.testing.assert_allclose(torch_scaled.numpy(), scaled, atol=1e-4)
    if mode == "meanstd":
        np.testing.assert_allclose(scaled.std(0), 1.0, atol=1e-3)
    if mode == "minmax":
        assert scaled.min() >= -1 - 1e-6 and scaled.max() <= 1 + 1e-6
    if mode == "scale":  # one spread for all axes: shapes are kept
        stats = restored.stats["x"]
        assert np.unique(stats.spread).size == 1


def test_constant_feature_does_not_blow_up() -> None:
    stats = FeatureStats.fit(np.ones((10, 2)), "meanstd")
    assert np.all(np.isfinite(stats.normalize(np.ones((3, 2)))))
    with pytest.raises(KeyError, match="fit them first"):
        Normalizer().normalize("missing", np.zeros(3))


# -- the loop ------------------------------------------------------------------------------

class Regression(nn.Module):
    """y = A x: the loop should fit it; exposes compute_loss like every CoMani model."""

    code_version = 1

    def __init__(self) -> None:
        super().__init__()
        self.linear = nn.Linear(4, 2)

    def compute_loss(self, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        loss = nn.functional.mse_loss(self.linear(batch["x"]), batch["y"])
        return loss, {"mse": loss.item()}


class Pairs(torch.utils.data.Dataset):
    def __init__(self, n: int = 64, seed: int = 0) -> None:
        gen = torch.Generator().manual_seed(seed)
        self.x = torch.randn(n, 4, generator=gen)
        self.y = self.x @ torch.tensor([[1.0, -2.0], [0.5, 0.0], [0.0, 3.0], [1.0, 1.0]])

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {"x": self.x[i], "y": self.y[i]}


def _run(out: Path, steps: int, **cfg_kw: object) -> object:
    cfg = TrainConfig(steps=steps, batch_size=16, lr=0.1, warmup_steps=0, save_every=10,
                      log_every=5, **cfg_kw)
    return train_loop(Regression(), Pairs(), cfg, out, policy="toy", config={"width": 4},
                      dataset_hash="abc", extra={"note": "hello"})


def test_loop_fits_and_checkpoints(tmp_path: Path) -> None:
    result = _run(tmp_path, 60)
    losses = [r["loss"] for r in result.history]
    assert losses[-1] < 0.05 * losses[0]
    state = load_checkpoint(result.checkpoint, policy="toy")
    assert state["step"] == 60 and state["dataset_hash"] == "abc"
    assert state["config"] == {"width": 4} and state["extra"] == {"note": "hello"}
    assert "Regression-v1" in state["code_version"]
    assert len(list((tmp_path / "checkpoints").glob("step_*.pt"))) == 3  # keep_last
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert json.loads(lines[-1])["step"] == 60


def test_resume_continues_from_the_latest_checkpoint(tmp_path: Path) -> None:
    _run(tmp_path, 20)
    assert latest_checkpoint(tmp_path).name == "step_000020.pt"
    result = _run(tmp_path, 40)
    assert result.step == 40
    assert result.history[0]["step"] == 25  # nothing before step 20 was redone
    finished = _run(tmp_path, 40)  # already done: returns the checkpoint without training
    assert finished.history == [] and finished.checkpoint == result.checkpoint
    cfg = TrainConfig(steps=10, batch_size=16, lr=0.1, warmup_steps=0, save_every=10)
    restarted = train_loop(Regression(), Pairs(), cfg, tmp_path, policy="toy",
                           config={"width": 4}, dataset_hash="abc", resume=False)
    assert restarted.history[0]["step"] == 10  # trained from step 0 again (one log at 10)
    assert latest_checkpoint(tmp_path).name == "step_000010.pt"  # the old step 40 is gone


def test_resume_refuses_another_config_or_dataset(tmp_path: Path) -> None:
    _run(tmp_path, 10)
    cfg = TrainConfig(steps=20, batch_size=16, lr=0.1, warmup_steps=0, save_every=10)
    with pytest.raises(CheckpointMismatchError, match=r"(?s)config.width.*--no-resume"):
        train_loop(Regression(), Pairs(), cfg, tmp_path, policy="toy", config={"width": 8},
                   dataset_hash="abc")
    with pytest.raises(CheckpointMismatchError, match="dataset hash"):
        train_loop(Regression(), Pairs(), cfg, tmp_path, policy="toy", config={"width": 4},
                   dataset_hash="zzz")
    with pytest.raises(CheckpointMismatchError, match=r"train_config\.lr"):
        train_loop(Regression(), Pairs(), TrainConfig(steps=20, batch_size=16, lr=0.02,
                                                      warmup_steps=0), tmp_path,
                   policy="toy", config={"width": 4}, dataset_hash="abc")
    with pytest.raises(CheckpointMismatchError, match="not 'other'"):
        load_checkpoint(tmp_path, policy="other")



def test_init_from_warm_starts_new_data_and_refuses_another_model(tmp_path: Path) -> None:
    first = load_checkpoint(_run(tmp_path / "a", 60).checkpoint)
    cfg = TrainConfig(steps=10, batch_size=16, lr=0.1, warmup_steps=0, save_every=10, log_every=5)
    fresh = train_loop(Regression(), Pairs(seed=1), cfg, tmp_path / "fresh", policy="toy",
                       config={"width": 4}, dataset_hash="other-data")
    warm = train_loop(Regression(), Pairs(seed=1), cfg, tmp_path / "b", policy="toy",
                      config={"width": 4}, dataset_hash="other-data", init_from=first)
    assert warm.history[0]["loss"] < 0.2 * fresh.history[0]["loss"]  # starts from fitted weights
    state = load_checkpoint(warm.checkpoint)
    assert state["step"] == 10 and state["init_from"]["step"] == 60  # own steps, lineage kept
    assert json.loads((tmp_path / "b" / "run.json").read_text())["init_from"]["dataset_hash"] \
        == "abc"
    with pytest.raises(CheckpointMismatchError, match=r"(?s)config\.width.*without --init-from"):
        train_loop(Regression(), Pairs(), cfg, tmp_path / "c", policy="toy",
                   config={"width": 8}, dataset_hash="abc", init_from=first)

# -- open-loop fit (benchmarks/open_loop.py) --------------------------------------------------

class _HoldPolicy:
    """Keeps the TCP where the last observation put it; records what it was fed."""

    observation_keys = frozenset({"eef_pos"})

    def __init__(self) -> None:
        self.calls: list[np.ndarray] = []

    def reset(self, instruction: str, graph: object) -> None:
        self.calls.clear()

    def infer(self, obs: dict) -> dict:
        self.calls.append(np.asarray(obs["eef_pos"]))
        actions = np.zeros((10, 7))
        actions[:, :3] = obs["eef_pos"]
        actions[:, 6] = -1.0
        return {"actions": actions}


def test_open_loop_scores_a_hold_policy_as_holding(act_file: Path) -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from open_loop import open_loop

    policy = _HoldPolicy()
    result = open_loop(policy, act_file, windows=8, history=3, stride=2)
    assert result["windows"] == 8
    assert result["position_error_m"] == pytest.approx(result["hold_error_m"])
    assert 1 <= len(policy.calls) <= 3  # the last window's history, padding not fed twice
    assert 0.0 <= result["gripper_sign_agreement"] <= 1.0
    assert "progress_mae" not in result  # this policy has no progress head


def test_open_loop_require_fit_fails_a_model_no_closer_than_holding_still(
        act_file: Path, tmp_path: Path, capsys) -> None:
    """``scripts/baselines.sh check`` stops before a model that does not fit its own data is
    exported and evaluated (Diffusion Policy's ε run: 9.4 cm against 6.0 holding still)."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from open_loop import main

    args = ["--data", str(act_file), "--windows", "4", "--history", "3", "--stride", "2",
            "--out", str(tmp_path)]
    hold = f"{__name__}:_HoldPolicy"
    assert main(["--policy", hold, *args]) == 0  # a diagnostic by default
    assert main(["--policy", hold, *args, "--require-fit"]) == 1
    err = capsys.readouterr().err
    assert "does not fit its training data" in err and "do not evaluate it" in err


def test_open_loop_scores_a_progress_head_against_the_labels(act_file: Path) -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from open_loop import open_loop

    class AlwaysDone(_HoldPolicy):
        def infer(self, obs: dict) -> dict:
            return {**super().infer(obs), "progress": 1.0}

    result = open_loop(AlwaysDone(), act_file, windows=8, history=3, stride=2)
    assert 0.0 < result["progress_mae"] <= 1.0
    assert result["progress_above_0.9_while_label_below_0.8"] == 1.0


def test_open_loop_swap_tells_an_input_the_policy_reads_from_one_it_ignores(
        act_file: Path) -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from open_loop import open_loop

    class HoldIgnoringPoints(_HoldPolicy):
        observation_keys = frozenset({"eef_pos", "patient_points"})

    ignored = open_loop(HoldIgnoringPoints(), act_file, windows=8, history=3, stride=2,
                        swap=["patient_points"])
    assert ignored["swapped_keys"] == ["patient_points"]
    assert ignored["position_error_swapped_m"] == pytest.approx(ignored["position_error_m"])
    read = open_loop(HoldIgnoringPoints(), act_file, windows=8, history=3, stride=2,
                     swap=["eef_pos"])  # another demo's TCP: the held position is elsewhere
    assert read["position_error_m"] == pytest.approx(ignored["position_error_m"])
    assert read["position_error_swapped_m"] > read["position_error_m"] + 0.01
    scene = open_loop(HoldIgnoringPoints(), act_file, windows=2, history=3, stride=2,
                      swap=["scene"])  # all but the robot's own state and the camera
    assert scene["swapped_keys"] == ["patient_points"]
    with pytest.raises(SystemExit, match="not an input of this policy"):
        open_loop(HoldIgnoringPoints(), act_file, windows=2, history=3, stride=2, swap=["rgb"])


@pytest.mark.sim
def test_open_loop_swap_objects_moves_the_objects_and_keeps_the_robot(tmp_path: Path) -> None:
    """``--swap objects``: a window's own states with another demo's object placements,
    re-rendered. Two reset scenes (the robot at home in both): scene 0 with scene 2's objects
    renders as scene 2 does, and a policy aiming at the patient's points now misses the
    demonstrated targets by about the distance between the two bowls (0.5 m)."""
    pytest.importorskip("mujoco")
    import sys

    from comani.datagen.hdf5 import OBJECT_NAMES, DatasetWriter, Demo
    from comani.datagen.observations import render_observations
    from comani.sim.env import make_env
    from comani.tasks import Entity, PaperIndex, Suite, get_task
    from tests.test_hdf5 import make_demo

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from open_loop import ObjectSwap, open_loop

    task = get_task(Suite.MOD, PaperIndex(Suite.MOD, 0))  # the bowl onto the stove
    length, keys = 4, ("rgb", "patient_points", "cam_extrinsics")
    env_args = {"env_name": "CoMani-mod", "type": 1,
                "env_kwargs": {"suite": "mod", "control": "absolute", "image_size": 32}}
    path = tmp_path / "mod.hdf5"
    with make_env("mod", image_size=32) as env, DatasetWriter(
            path, env_args=env_args, suite="mod", scene_set_version="t") as writer:
        for init in (0, 2):
            env.reset(task, init)
            states = np.stack([env.get_state()] * length)
            base = make_demo(task_index=0, length=length, seed=init)
            obs = {**base.obs, **render_observations(env, states, keys)}
            obs["object_poses"] = np.stack([np.concatenate(
                [env.entity_pose(Entity(n)).pos, env.entity_pose(Entity(n)).quat])
                for n in OBJECT_NAMES]).astype(np.float32)[None].repeat(length, 0)
            actions = np.zeros((length, 7), np.float32)
            actions[:, :3] = env.entity_pose(Entity.BOWL).pos  # where the demo goes: the bowl
            writer.add(Demo(actions=actions, states=states, obs=obs, meta=base.meta,
                            model_file=env.model_xml()))
    dataset = WindowDataset(path, obs_keys=list(keys), n_obs=2, obs_stride=1)
    first, second = dataset[0], dataset[dataset.item_of(1, 0)]
    mover = ObjectSwap(path, ["rgb"])
    try:
        moved = mover.frames(dataset, first, second, task.subtasks[0])
    finally:
        mover.close()
    assert not np.array_equal(first["obs"]["rgb"], second["obs"]["rgb"])
    np.testing.assert_array_equal(moved["rgb"], second["obs"]["rgb"])  # the robot unchanged
    result = open_loop(_AimAtPatient(), path, windows=4, history=2, stride=1,
                       swap=["objects"])
    assert result["swapped_keys"] == ["patient_points"]
    assert result["position_error_swapped_m"] > result["position_error_m"] + 0.3
    with pytest.raises(SystemExit, match="give it alone"):
        open_loop(_AimAtPatient(), path, windows=1, history=2, stride=1,
                  swap=["objects", "eef_pos"])


# -- object following near the grasp (benchmarks/object_following.py) ------------------------

class _AimAtPatient(_HoldPolicy):
    """Sends the TCP to the patient points' centroid (world frame): follows the object."""

    observation_keys = frozenset({"patient_points", "cam_extrinsics"})

    def infer(self, obs: dict) -> dict:
        extrinsics = np.asarray(obs["cam_extrinsics"], float)
        centroid = np.asarray(obs["patient_points"], float).mean(axis=0)
        actions = np.zeros((10, 7))
        actions[:, :3] = extrinsics[:3, :3] @ centroid + extrinsics[:3, 3]
        return {"actions": actions}


def test_object_following_tells_a_follower_from_a_policy_that_ignores_the_points(
        act_file: Path) -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from object_following import object_following

    follower = object_following(_AimAtPatient(), act_file, windows=4, history=3, stride=2,
                                lead_steps=2)
    assert follower["windows"] >= 1
    assert follower["gain"]["all_frames"]["mean"] == pytest.approx(1.0, abs=1e-3)
    assert follower["gain"]["current_frame"]["mean"] == pytest.approx(1.0, abs=1e-3)
    ignorer = object_following(_HoldPolicy(), act_file, windows=4, history=3, stride=2,
                               lead_steps=2)
    assert ignorer["gain"]["all_frames"]["mean"] == pytest.approx(0.0, abs=1e-9)


def test_object_following_reports_the_grasp_target_error_at_the_close(act_file: Path) -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from object_following import object_following, pre_grasp_windows

    from policies.common.dataset import WindowDataset

    result = object_following(_HoldPolicy(), act_file, windows=4, history=3, stride=2,
                              lead_steps=2)
    dataset = WindowDataset(act_file, obs_keys=["eef_pos", "patient_points", "cam_extrinsics"],
                            future_keys=("actions",), n_obs=3, obs_stride=2)
    errors = []
    for item in pre_grasp_windows(dataset, 2, 4, 0):  # the same windows, the same seed
        sample = dataset[int(item)]
        held = np.asarray(sample["obs"]["eef_pos"][-1], float)  # what the hold policy aims at
        errors.append(held - np.asarray(sample["future"]["actions"], float)[2, :3])
    errors = np.array(errors)
    grasp = result["grasp_error_at_close"]
    assert grasp["height_abs_mm_median"] == pytest.approx(
        np.median(np.abs(errors[:, 2])) * 1e3)
    assert grasp["horizontal_mm_median"] == pytest.approx(
        np.median(np.linalg.norm(errors[:, :2], axis=1)) * 1e3)
