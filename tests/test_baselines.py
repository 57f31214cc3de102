"""The four baselines (DP3, Point Policy, ACT, Diffusion Policy) on tiny configs and synthetic
data: shapes, a short overfit, checkpoint round trip and the policy protocol."""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from comani.datagen.hdf5 import DemoMeta
from comani.errors import CoManiValueError
from comani.protocol import Policy, validate_output
from comani.sim.gripper_keypoints import gripper_keypoints
from comani.sim.rotations import quat_to_matrix
from comani.tasks import PaperIndex, Suite, get_task
from policies.baselines.base import (
    LAZY_KEYS,
    build_embeddings,
    decode_actions,
    encode_actions,
    matrices_to_rotvecs,
    rotvec_to_matrix,
)
from policies.common.dataset import WindowDataset
from policies.common.diffusion import ConditionalUnet1D, NoiseScheduler
from policies.common.vision import ImageEncoder, random_shift

BASELINES = ("dp3", "point_policy", "act", "diffusion_policy")
DIFFUSION = {"dp3", "diffusion_policy"}
T = 12


def _package(name: str):
    return importlib.import_module(f"policies.baselines.{name}")


def _model_class(name: str):
    package = _package(name)
    return next(getattr(package, n) for n in package.__all__ if n.endswith("Model"))


def _write_dataset(path: Path, demos: int = 2, length: int = T, image: int = 32,
                   points: int = 96) -> Path:
    """A contract-shaped HDF5 file: smooth trajectories, random images and clouds (lzf, as
    ``comani generate`` writes them)."""
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as handle:
        data = handle.create_group("data")
        # labelled track-mode, as `add-obs --point-mode track` writes, so that Point Policy's
        # trainer takes it (the points themselves are random)
        data.attrs["env_args"] = json.dumps({"env_name": "CoMani-mod", "type": 1,
                                             "env_kwargs": {},
                                             "perception": {"point_mode": "track"}})
        data.attrs["comani"] = json.dumps({"version": 1, "suite": "mod", "scene_set_version": 1})
        data.attrs["total"] = demos * length
        names = []
        for i in range(demos):
            task = get_task(Suite.MOD, PaperIndex(Suite.MOD, i % 2))
            group = data.create_group(f"demo_{i}")
            group.attrs["num_samples"] = length
            group.attrs["model_file"] = "<mujoco/>"
            group.attrs["comani"] = DemoMeta.for_task(
                task, init_index=i, source_demo=None, subtask_boundaries=[0], seed=i).to_json()
            s = np.linspace(0, 1, length)[:, None]
            pos = np.array([0.5, 0.0, 1.0]) + s * np.array([0.1, -0.1 * (i + 1), -0.1])
            axis_angle = np.array([np.pi * 0.9, 0.1, 0.0]) + s * 0.1
            grip = np.where(s > 0.5, 1.0, -1.0)
            group["actions"] = np.concatenate([pos, axis_angle, grip], 1).astype(np.float32)
            group["states"] = rng.standard_normal((length, 5))
            group["rewards"] = np.zeros(length)
            group["dones"] = np.zeros(length)
            obs = group.create_group("obs")
            quat = np.array([0.0, 1.0, 0.0, 0.0]) + 0.05 * rng.standard_normal((length, 4))
            obs["eef_pos"] = pos
            obs["eef_quat"] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
            obs["gripper_opening"] = 0.04 + 0.03 * s
            obs["joint_pos"] = rng.standard_normal((length, 7))
            obs["object_poses"] = rng.standard_normal((length, 6, 7))
            obs["knob_angle"] = np.zeros((length, 1))
            extrinsics = np.tile(np.eye(4), (length, 1, 1))
            extrinsics[:, 2, 3] = 1.0  # camera 1 m above the world origin, axes aligned
            obs["cam_extrinsics"] = extrinsics
            obs["actor_points"] = np.stack([
                gripper_keypoints(pos[t] - extrinsics[t, :3, 3],
                                  quat_to_matrix(obs["eef_quat"][t]), 0.06) for t in range(length)])
            obs["patient_points"] = rng.normal(0, 0.05, (length, 32, 3))
            obs["target_points"] = rng.normal(0, 0.05, (length, 32, 3))
            obs["progress"] = s[:, 0].astype(np.float32)
            for key in ("rgb", "front_rgb", "wrist_rgb"):
                obs.create_dataset(key, compression="lzf", data=rng.integers(
                    0, 255, (length, image, image, 3), dtype=np.uint8))
            obs.create_dataset("scene_points", compression="lzf", data=rng.normal(
                0, 0.2, (length, points, 3)).astype(np.float32))
            names.append(f"demo_{i}".encode())
        handle["mask/train"] = np.array(names)
        handle["mask/valid"] = np.array(names[:1])
    return path


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One intra-op thread: on a shared 2-core machine more threads only contend (and the
    tiny models gain nothing from them)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _write_dataset(tmp_path_factory.mktemp("baselines") / "synthetic.hdf5")


def _model_and_batch(name: str, path: Path, size: int = 8):
    package, model_cls = _package(name), _model_class(name)
    cfg = package.PRESETS["tiny"]
    keys = set(model_cls.observation_keys)
    dataset = WindowDataset([path], obs_keys=sorted(keys), future_keys=model_cls.future_keys,
                            n_obs=cfg.n_obs_steps, horizon=cfg.horizon,
                            obs_stride=cfg.obs_stride, lazy_keys=keys & LAZY_KEYS)
    torch.manual_seed(0)
    model = model_cls(cfg, model_cls.fit_normalizer(dataset), build_embeddings("fake"))
    batch = default_collate([dataset[i] for i in range(0, len(dataset), len(dataset) // size)])
    return model, batch


# -- shared pieces -------------------------------------------------------------------------


def test_axis_angle_round_trip_including_near_pi() -> None:
    rng = np.random.default_rng(1)
    axes = rng.standard_normal((64, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi - 1e-3, 60), [1e-9, 0.0, np.pi - 1e-6, 3.0]])
    vectors = axes * angles[:, None]
    back = matrices_to_rotvecs(rotvec_to_matrix(torch.as_tensor(vectors)).numpy())
    assert np.allclose(back, vectors, atol=1e-5)


def test_action_encoding_round_trip() -> None:
    actions = torch.tensor([[0.4, -0.2, 1.1, 2.9, 0.3, -0.1, 1.0],
                            [0.5, 0.1, 0.9, 0.0, 0.0, 0.2, -1.0]])
    encoded = encode_actions(actions)
    assert encoded.shape == (2, 10)
    assert np.allclose(decode_actions(encoded), actions.numpy(), atol=1e-5)


def test_ddim_with_an_exact_denoiser_recovers_the_clean_sample() -> None:
    scheduler = NoiseScheduler(num_train_steps=100, num_inference_steps=10)
    clean = torch.rand(3, 10, 4) * 2 - 1

    def exact(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        alpha_bar = scheduler.alphas_cumprod[t].view(-1, 1, 1)
        return (x - alpha_bar.sqrt() * clean) / (1 - alpha_bar).sqrt()

    assert torch.allclose(scheduler.sample(exact, clean.shape), clean, atol=1e-5)
    noisy = scheduler.add_noise(clean, torch.randn_like(clean), torch.full((3,), 99))
    assert (noisy - clean).abs().mean() > 0.3  # the last step is (almost) pure noise


def test_ddim_with_an_exact_sample_predictor_recovers_the_clean_sample() -> None:
    scheduler = NoiseScheduler(num_train_steps=100, num_inference_steps=10,
                               prediction_type="sample")
    clean = torch.rand(3, 10, 4) * 2 - 1
    calls = []

    def exact(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        calls.append(int(t[0]))
        return clean

    assert torch.allclose(scheduler.sample(exact, clean.shape), clean, atol=1e-5)
    assert calls == list(range(90, -1, -10))


class _Returns(torch.nn.Module):
    """A denoiser that returns a fixed tensor, whatever it is given."""

    def __init__(self, value: torch.Tensor) -> None:
        super().__init__()
        self.value = value

    def forward(self, *_: torch.Tensor) -> torch.Tensor:
        return self.value


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample"])
def test_diffusion_loss_targets_what_the_denoiser_predicts(prediction_type: str,
                                                           dataset_path: Path) -> None:
    """The loss is zero exactly for the denoiser that returns its target (the drawn noise or the
    clean chunk), so a config's prediction_type and its training objective cannot drift apart."""
    import dataclasses

    model, batch = _model_and_batch("cbf", dataset_path)
    model.config = dataclasses.replace(model.config, prediction_type=prediction_type)
    model.build_denoiser(1)
    target = model.target_actions(batch)
    torch.manual_seed(3)
    noise = torch.randn_like(target)
    for returned, expect_zero in ((noise, prediction_type == "epsilon"),
                                  (target, prediction_type == "sample")):
        model.denoiser = _Returns(returned)
        torch.manual_seed(3)  # compute_loss draws the same noise
        loss, _ = model.compute_loss(batch)
        assert (float(loss) < 1e-10) == expect_zero


def test_diffusion_checkpoints_without_prediction_type_load_as_epsilon() -> None:
    from policies.baselines.dp3.configuration_dp3 import DP3Config

    stored = {k: v for k, v in DP3Config().to_dict().items() if k != "prediction_type"}
    assert DP3Config().prediction_type == "sample"
    assert DP3Config.from_dict({**DP3Config.LEGACY_DEFAULTS, **stored}).prediction_type == "epsilon"
    with pytest.raises(CoManiValueError, match="prediction_type"):
        DP3Config(prediction_type="v")


@pytest.mark.parametrize("horizon", [10, 7, 16])
def test_unet_keeps_any_horizon(horizon: int) -> None:
    net = ConditionalUnet1D(action_dim=10, cond_dim=5, down_dims=(8, 16, 32))
    out = net(torch.randn(2, horizon, 10), torch.tensor([0, 50]), torch.randn(2, 5))
    assert out.shape == (2, horizon, 10)


def test_image_encoder_and_shift_shapes() -> None:
    encoder = ImageEncoder(widths=(8, 16), out_dim=12)
    images = torch.randn(3, 3, 32, 40)
    assert encoder(images).shape == (3, 12)
    assert encoder.feature_map(images).shape == (3, 16, 4, 5)
    shifted = random_shift(images, pad=2)
    assert shifted.shape == images.shape and not torch.equal(shifted, images)


# -- each baseline -----------------------------------------------------------------------


@pytest.mark.parametrize("name", BASELINES)
def test_predicts_finite_chunks_of_the_right_shape(name: str, dataset_path: Path) -> None:
    model, batch = _model_and_batch(name, dataset_path)
    model.eval()
    actions = model.predict_actions(batch)
    assert actions.shape == (len(batch["task"]["instruction"]), 10, 7)
    assert np.isfinite(actions).all()
    assert np.all(np.abs(actions[..., 6]) <= 1.0)


@pytest.mark.parametrize("name", ["act", "diffusion_policy"])
def test_image_baselines_see_the_front_and_the_wrist_camera(name: str,
                                                            dataset_path: Path) -> None:
    """Each of the two cameras changes the chunk; the reference camera's ``rgb`` is not read."""
    from policies.baselines.base import IMAGE_KEYS

    model, batch = _model_and_batch(name, dataset_path)
    model.eval()
    assert model.observation_keys >= set(IMAGE_KEYS) and "rgb" not in model.observation_keys

    def chunk(obs: dict) -> np.ndarray:
        generator = torch.Generator().manual_seed(0)  # the diffusion draws alike each time
        return model.predict_actions({**batch, "obs": obs}, generator=generator)

    plain = chunk(batch["obs"])
    for key in IMAGE_KEYS:
        other = {**batch["obs"], key: batch["obs"][key].flip(0)}  # another sample's image
        assert not np.allclose(chunk(other), plain), key


@pytest.mark.parametrize("name", BASELINES)
def test_short_overfit_lowers_the_loss(name: str, dataset_path: Path) -> None:
    # diffusion: every sample of the file, for more noise draws (the ε loss is noisy)
    model, batch = _model_and_batch(name, dataset_path, size=24 if name in DIFFUSION else 8)

    def evaluate() -> float:
        torch.manual_seed(123)
        with torch.no_grad():
            return float(np.mean([model.compute_loss(batch)[0].item() for _ in range(3)]))

    # measured: ε loss ~0.65x after 60 steps (diffusion); L1/MSE heads fall below 0.25x in 40
    steps, required = (60, 0.8) if name in DIFFUSION else (40, 0.5)
    before = evaluate()
    optimizer = torch.optim.AdamW(model.parameters(), lr=2e-3)
    for _ in range(steps):
        loss, _logs = model.compute_loss(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = evaluate()
    assert after < required * before, (before, after)


def _fake_obs(path: Path, t: int) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as handle:
        group = handle["data/demo_0/obs"]
        return {key: np.asarray(group[key][t]) for key in group}


@pytest.mark.parametrize("name", BASELINES)
def test_train_checkpoint_and_protocol_round_trip(name: str, dataset_path: Path,
                                                   tmp_path: Path) -> None:
    package = _package(name)
    checkpoint = package.train([dataset_path], config="tiny", steps=3, out_dir=tmp_path)
    state = torch.load(checkpoint, weights_only=True)
    assert state["policy"] == name and state["step"] == 3
    policy = package.make_policy(checkpoint=checkpoint)
    assert isinstance(policy, Policy)
    task = get_task(Suite.MOD, PaperIndex(Suite.MOD, 12))  # OOD: never in the training data
    outputs = []
    for _ in range(2):  # a fresh reset must give the same answer (history is forgotten)
        policy.set_seed(7)  # the evaluator seeds each episode (diffusion sampling)
        policy.reset(task.instruction, task.subtasks[0])
        first = validate_output(policy.infer(_fake_obs(dataset_path, 0)))[0]
        second = validate_output(policy.infer(_fake_obs(dataset_path, 1)))[0]
        outputs.append(first)
        assert first.shape == second.shape == (10, 7)
    assert np.allclose(outputs[0], outputs[1])
    # loading the training directory gives the same weights as loading the file
    reloaded = package.make_policy(checkpoint=tmp_path)
    for key, value in policy.model.state_dict().items():
        assert torch.equal(value, reloaded.model.state_dict()[key]), key


@pytest.mark.parametrize("name", BASELINES)
def test_reports_missing_observations_and_missing_reset(name: str, dataset_path: Path) -> None:
    package = _package(name)
    with pytest.warns(UserWarning, match="UNTRAINED"):
        policy = package.make_policy(config="tiny")
    with pytest.raises(RuntimeError, match="reset"):
        policy.infer(_fake_obs(dataset_path, 0))
    policy.reset("Put the bowl on the stove.", None)
    obs = _fake_obs(dataset_path, 0)
    key = sorted(policy.observation_keys - {"eef_pos"})[0]
    del obs[key]
    with pytest.raises(KeyError, match=key):
        policy.infer(obs)


def test_unknown_options_and_variants_are_refused(dataset_path: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not take"):
        _package("dp3").make_policy(config="tiny", num_pionts=5)
    with pytest.raises(ValueError, match="no variants"):
        _package("act").train([dataset_path], config="tiny", steps=1, out_dir=tmp_path,
                              variant="no_roles")


def test_point_policy_tracks_decode_to_the_commanded_actions(dataset_path: Path) -> None:
    """Point Policy learns the keypoints of the commanded poses: their rigid fit is the dataset's
    action, even where the command leads the observed TCP (as the OSC's targets do)."""
    from policies.common.keypoint_actions import keypoints_to_poses

    model, batch = _model_and_batch("point_policy", dataset_path)
    batch["future"]["actions"][..., :3] += torch.tensor([0.03, -0.02, 0.01])  # a lead
    points = model.command_keypoints(batch).double().numpy()
    cam_to_world = batch["obs"]["cam_extrinsics"][:, -1].double().numpy()
    poses = keypoints_to_poses(points, cam_to_world)
    actions = batch["future"]["actions"][:, : model.config.horizon].double()
    np.testing.assert_allclose(poses[..., :3], actions[..., :3].numpy(), atol=1e-5)
    np.testing.assert_allclose(rotvec_to_matrix(torch.as_tensor(poses[..., 3:6])).numpy(),
                               rotvec_to_matrix(actions[..., 3:6]).numpy(), atol=1e-5)
    # the fingertips keep the observed opening
    observed = batch["future"]["actor_points"][:, : model.config.horizon].double().numpy()
    np.testing.assert_allclose(np.linalg.norm(points[..., 3, :] - points[..., 4, :], axis=-1),
                               np.linalg.norm(observed[..., 3, :] - observed[..., 4, :], axis=-1),
                               atol=1e-5)


def test_diffusion_fit_reports_a_denoiser_that_ignores_its_condition(dataset_path: Path) -> None:
    """benchmarks/diffusion_fit.py: the decode round trip is exact, and a denoiser blind to the
    observation scores the same with its own condition as with another window's."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from diffusion_fit import diffusion_fit

    model, _ = _model_and_batch("cbf", dataset_path)
    fit = diffusion_fit(model, dataset_path, windows=6)
    assert fit["decode_round_trip_m"] < 1e-6 and fit["hold_error_m"] > 0
    assert set(fit["sampled_by_ddim_steps"]) == {"10", "50"}

    class Blind(torch.nn.Module):
        def forward(self, sample: torch.Tensor, steps: torch.Tensor,
                    cond: torch.Tensor) -> torch.Tensor:
            return 0.5 * sample

    model.denoiser = Blind()
    for level in diffusion_fit(model, dataset_path, windows=6)[
            "clean_estimate_mse_by_noise_level"].values():
        assert level["own_condition"] == pytest.approx(level["shuffled_condition"])


# -- scripts/baselines.sh ---------------------------------------------------------------------

@pytest.mark.parametrize("names", [["cbf"], ["point_bridge", "cbf", "dp3"]])
def test_baselines_script_trains_every_name_it_is_given_and_succeeds(tmp_path: Path,
                                                                     names: list[str]) -> None:
    """An odd number of names once ended `train` with status 1 (and a caller's `set -e` with
    it) after the last training: every stage after it was skipped."""
    import shutil
    import subprocess

    repo = Path(__file__).resolve().parents[1]
    (tmp_path / "scripts").mkdir()
    shutil.copy(repo / "scripts" / "baselines.sh", tmp_path / "scripts" / "baselines.sh")
    (tmp_path / "datasets").mkdir()
    for name in ("mod.hdf5", "mod-rgb-points.hdf5"):
        (tmp_path / "datasets" / name).write_bytes(b"")
    calls = tmp_path / "calls.txt"
    fake = tmp_path / "fake-comani"
    fake.write_text(f'#!/usr/bin/env bash\necho "$@" >> {calls}\n')
    fake.chmod(0o755)
    result = subprocess.run(["bash", "scripts/baselines.sh", "train", *names], cwd=tmp_path,
                            env={"PATH": "/usr/bin:/bin", "COMANI": str(fake)},
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    trained = [line.split("--policy ")[1].split()[0] for line in calls.read_text().splitlines()]
    assert sorted(trained) == sorted(names)
