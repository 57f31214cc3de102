"""Point Bridge and CbF (shapes, a short overfit, checkpoint and protocol round trips, their
entity graph), the action spaces of every baseline, and the one-declaration baseline specs."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from comani.protocol import Policy, validate_output
from comani.tasks import PaperIndex, Suite, all_tasks, get_task
from policies.baselines.action_space import absolute_to_delta, delta_to_absolute
from policies.baselines.base import LAZY_KEYS, build_embeddings, decode_actions, rotvec_to_matrix
from policies.baselines.spec import BASELINE_PACKAGES, get_spec
from policies.common.dataset import WindowDataset, write_synthetic_dataset
from policies.registry import POLICIES, TRAINERS

NEW = ("point_bridge", "cbf")
ALL = tuple(BASELINE_PACKAGES)
#: The action space the paper ran each baseline with (its LaTeX comments and issue #20).
PAPER_ACTION_SPACE = {"dp3": "delta", "cbf": "delta", "point_policy": "absolute",
                      "act": "absolute", "diffusion_policy": "absolute",
                      "point_bridge": "absolute"}


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One intra-op thread: on a shared 2-core machine more threads only contend."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _add_pixels_and_cloud(path: Path) -> Path:
    """Random 32² images and 96-point clouds, so the image and cloud baselines read the file."""
    rng = np.random.default_rng(1)
    with h5py.File(path, "a") as handle:
        for group in handle["data"].values():
            length = int(group.attrs["num_samples"])
            for key in ("rgb", "front_rgb", "wrist_rgb"):
                group[f"obs/{key}"] = rng.integers(0, 255, (length, 32, 32, 3), dtype=np.uint8)
            group["obs/scene_points"] = rng.normal(0, 0.2, (length, 96, 3)).astype(np.float32)
    return path


def _label_track_points(path: Path) -> Path:
    """Label the entity points track-mode, as ``add-obs --point-mode track`` does, so that
    Point Policy's trainer takes the file (the synthetic points are not re-perceived)."""
    with h5py.File(path, "a") as handle:
        env_args = json.loads(handle["data"].attrs["env_args"])
        env_args["perception"] = {**env_args.get("perception", {}), "point_mode": "track"}
        handle["data"].attrs["env_args"] = json.dumps(env_args)
    return path


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Scripted demos of two CoMani-Mod tasks (an ``on`` and a ``right`` modifier)."""
    tasks = [get_task(Suite.MOD, PaperIndex(Suite.MOD, i)) for i in (0, 2)]
    path = tmp_path_factory.mktemp("new_baselines") / "synthetic.hdf5"
    return _label_track_points(_add_pixels_and_cloud(
        write_synthetic_dataset(path, tasks, demos_per_task=2, length=24)))


@pytest.fixture(scope="module")
def rotate_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Demos of a rotate task: no target, its points the all-zero placeholder."""
    task = next(t for t in all_tasks() if t.subtasks[0].target is None)
    path = tmp_path_factory.mktemp("rotate") / "rotate.hdf5"
    return write_synthetic_dataset(path, [task], demos_per_task=2, length=24)


def _model_and_batch(name: str, path: Path, size: int = 8, **overrides):
    spec = get_spec(name)
    model_cls = spec.model_class()
    cfg = replace(spec.presets()["tiny"], **overrides)
    keys = set(model_cls.observation_keys)
    dataset = WindowDataset([path], obs_keys=sorted(keys), future_keys=model_cls.future_keys,
                            n_obs=cfg.n_obs_steps, horizon=cfg.horizon,
                            obs_stride=cfg.obs_stride, lazy_keys=keys & LAZY_KEYS,
                            include_ood=True)
    torch.manual_seed(0)
    model = model_cls(cfg, model_cls.fit_normalizer(dataset), build_embeddings("fake"))
    step = max(1, len(dataset) // size)
    batch = default_collate([dataset[i] for i in range(0, len(dataset), step)][:size])
    return model, batch


def _obs(path: Path, t: int, demo: str = "demo_0") -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as handle:
        group = handle[f"data/{demo}/obs"]
        return {key: np.asarray(group[key][t]) for key in group}


# -- action spaces -------------------------------------------------------------------------


def _random_rotvecs(rng: np.random.Generator, count: int) -> np.ndarray:
    axes = rng.standard_normal((count, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi - 1e-3, count - 3), [0.0, 1e-9, np.pi - 1e-6]])
    return axes * angles[:, None]


def test_delta_conversion_is_exact() -> None:
    """absolute -> delta -> absolute gives back the very target the evaluator executes."""
    rng = np.random.default_rng(0)
    b, h = 4, 10
    actions = np.concatenate([rng.uniform(-1, 1, (b * h, 3)), _random_rotvecs(rng, b * h),
                              rng.choice([-1.0, 1.0], (b * h, 1))], 1).reshape(b, h, 7)
    tcp_pos = torch.as_tensor(rng.uniform(-1, 1, (b, 3)))
    tcp_rot = rotvec_to_matrix(torch.as_tensor(_random_rotvecs(rng, b)))
    delta = absolute_to_delta(torch.as_tensor(actions), tcp_pos, tcp_rot)
    # the delta really is relative: position offsets from the TCP, rotation R_k R_tcp^T
    np.testing.assert_allclose(delta[..., :3].numpy(), actions[..., :3] - tcp_pos[:, None].numpy())
    executed = decode_actions(delta_to_absolute(delta, tcp_pos, tcp_rot))
    np.testing.assert_allclose(executed[..., :3], actions[..., :3], atol=1e-12)
    np.testing.assert_allclose(executed[..., 6], actions[..., 6])
    np.testing.assert_allclose(rotvec_to_matrix(torch.as_tensor(executed[..., 3:6])).numpy(),
                               rotvec_to_matrix(torch.as_tensor(actions[..., 3:6])).numpy(),
                               atol=1e-9)


@pytest.mark.parametrize("name", ALL)
def test_paper_action_space_is_each_default(name: str) -> None:
    presets = get_spec(name).presets()
    assert {cfg.action_space for cfg in presets.values()} == {PAPER_ACTION_SPACE[name]}


@pytest.mark.parametrize("action_space", ["absolute", "delta"])
@pytest.mark.parametrize("name", sorted(set(ALL) - {"point_policy"}))
def test_training_targets_decode_to_the_demonstrated_actions(name: str, action_space: str,
                                                             dataset_path: Path) -> None:
    """What a model learns (normalised, in its action space) decodes, through the same path
    as its predictions, to the dataset's absolute commands."""
    model, batch = _model_and_batch(name, dataset_path, action_space=action_space)
    target = model.target_actions(batch)
    executed = model.decode(target, batch["obs"])
    actions = batch["future"]["actions"][:, : model.config.horizon].double().numpy()
    np.testing.assert_allclose(executed[..., :3], actions[..., :3], atol=1e-5)
    np.testing.assert_allclose(rotvec_to_matrix(torch.as_tensor(executed[..., 3:6])).numpy(),
                               rotvec_to_matrix(torch.as_tensor(actions[..., 3:6])).numpy(),
                               atol=1e-5)
    # a delta model's targets move with the TCP; an absolute model's do not
    shifted = {**batch, "obs": {**batch["obs"], "eef_pos": batch["obs"]["eef_pos"] + 0.1}}
    moved = model.decode(target, shifted["obs"])[..., :3] - executed[..., :3]
    np.testing.assert_allclose(moved, 0.1 if action_space == "delta" else 0.0, atol=1e-5)


def test_point_policy_delta_applies_its_keypoint_motion_to_the_tcp(dataset_path: Path) -> None:
    from policies.common.keypoint_actions import keypoints_to_poses

    model, batch = _model_and_batch("point_policy", dataset_path, action_space="delta")
    points = model.command_keypoints(batch).double().numpy()
    poses = keypoints_to_poses(points, batch["obs"]["cam_extrinsics"][:, -1].double().numpy())
    actions = batch["future"]["actions"][:, : model.config.horizon].double().numpy()
    # keypoints and TCP agree in the data, so the motion applied to the TCP is the command
    np.testing.assert_allclose(model.applied_to_tcp(poses, batch["obs"])[..., :3],
                               actions[..., :3], atol=1e-5)
    shifted = {**batch["obs"], "eef_pos": batch["obs"]["eef_pos"] + 0.05}
    np.testing.assert_allclose(model.applied_to_tcp(poses, shifted)[..., :3],
                               actions[..., :3] + 0.05, atol=1e-5)


def test_unknown_action_space_is_one_clear_error() -> None:
    with pytest.raises(ValueError, match="unknown action_space 'relative'; choose one of: "
                                         "absolute, delta"):
        replace(get_spec("cbf").presets()["tiny"], action_space="relative")


@pytest.mark.parametrize(("name", "action_space"), [("cbf", None), ("point_bridge", "delta")])
def test_checkpoint_records_its_action_space(name: str, action_space: str | None,
                                             dataset_path: Path, tmp_path: Path) -> None:
    spec = get_spec(name)
    checkpoint = spec.train([dataset_path], config="tiny", steps=2, out_dir=tmp_path,
                            action_space=action_space)
    state = torch.load(checkpoint, weights_only=True)
    assert state["config"]["action_space"] == "delta"
    assert spec.make_policy(checkpoint=checkpoint).model.config.action_space == "delta"
    # a checkpoint from before action spaces existed predicted absolute targets
    del state["config"]["action_space"]
    old = tmp_path / "old.pt"
    torch.save(state, old)
    assert spec.make_policy(checkpoint=old).model.config.action_space == "absolute"


# -- Point Bridge and CbF ------------------------------------------------------------------


@pytest.mark.parametrize("name", NEW)
def test_predicts_finite_chunks_of_the_right_shape(name: str, dataset_path: Path,
                                                   rotate_path: Path) -> None:
    for path in (dataset_path, rotate_path):
        model, batch = _model_and_batch(name, path)
        model.eval()
        actions = model.predict_actions(batch)
        assert actions.shape == (len(batch["task"]["instruction"]), 10, 7)
        assert np.isfinite(actions).all()
        assert np.all(np.abs(actions[..., 6]) <= 1.0)


@pytest.mark.parametrize("name", NEW)
def test_short_overfit_lowers_the_loss(name: str, dataset_path: Path) -> None:
    diffusion = name == "cbf"
    model, batch = _model_and_batch(name, dataset_path, size=24 if diffusion else 8)

    def evaluate() -> float:
        torch.manual_seed(123)
        with torch.no_grad():
            return float(np.mean([model.compute_loss(batch)[0].item() for _ in range(3)]))

    steps, required = (60, 0.8) if diffusion else (40, 0.5)
    before = evaluate()
    optimizer = torch.optim.AdamW(model.parameters(), lr=2e-3)
    for _ in range(steps):
        loss, _logs = model.compute_loss(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = evaluate()
    assert after < required * before, (before, after)


@pytest.mark.parametrize("name", NEW)
def test_train_checkpoint_and_protocol_round_trip(name: str, dataset_path: Path,
                                                   tmp_path: Path) -> None:
    package = importlib.import_module(f"policies.baselines.{name}")
    checkpoint = package.train([dataset_path], config="tiny", steps=3, out_dir=tmp_path)
    state = torch.load(checkpoint, weights_only=True)
    assert state["policy"] == name and state["step"] == 3
    policy = package.make_policy(checkpoint=checkpoint)
    assert isinstance(policy, Policy)
    task = get_task(Suite.MOD, PaperIndex(Suite.MOD, 13))  # OOD: never in the training data
    outputs = []
    for _ in range(2):  # a fresh reset must give the same answer (history is forgotten)
        policy.set_seed(7)
        policy.reset(task.instruction, task.subtasks[0])
        first = validate_output(policy.infer(_obs(dataset_path, 0)))[0]
        second = validate_output(policy.infer(_obs(dataset_path, 10)))[0]
        outputs.append(first)
        assert first.shape == second.shape == (10, 7)
    np.testing.assert_allclose(outputs[0], outputs[1])
    reloaded = package.make_policy(checkpoint=tmp_path)
    for key, value in policy.model.state_dict().items():
        assert torch.equal(value, reloaded.model.state_dict()[key]), key


@pytest.mark.parametrize("name", NEW)
def test_reports_missing_observations_and_missing_reset(name: str, dataset_path: Path) -> None:
    with pytest.warns(UserWarning, match="UNTRAINED"):
        policy = get_spec(name).make_policy(config="tiny")
    with pytest.raises(RuntimeError, match="reset"):
        policy.infer(_obs(dataset_path, 0))
    policy.reset("Put the bowl on the stove.", None)
    obs = _obs(dataset_path, 0)
    del obs["target_points"]
    with pytest.raises(KeyError, match="target_points"):
        policy.infer(obs)


def test_cbf_graph_drops_an_absent_target_and_sees_where_the_target_is(
        dataset_path: Path, rotate_path: Path) -> None:
    model, batch = _model_and_batch("cbf", rotate_path)
    obs = {k: v[:, -model.config.n_obs_steps:] for k, v in batch["obs"].items()}
    _nodes, _edges, present = model.scene_graph(obs)
    assert present[..., :2].all() and not present[..., 2].any()
    embedding = model.graph_embedding(obs).view(*present.shape, -1)
    assert torch.equal(embedding[..., 2, :], torch.zeros_like(embedding[..., 2, :]))

    model, batch = _model_and_batch("cbf", dataset_path)
    obs = {k: v[:, -model.config.n_obs_steps:] for k, v in batch["obs"].items()}
    moved = {**obs, "target_points": obs["target_points"] + torch.tensor([0.0, 0.2, 0.0])}
    with torch.no_grad():
        before, after = model.graph_embedding(obs), model.graph_embedding(moved)
    d = model.config.node_dim
    # the patient's state changes although its points did not: the relation reached it
    assert not torch.allclose(before[..., d:2 * d], after[..., d:2 * d])


def test_point_bridge_ignores_the_placeholder_of_an_absent_target(rotate_path: Path) -> None:
    model, batch = _model_and_batch("point_bridge", rotate_path)
    model.eval()
    obs = {k: v[:, -model.config.n_obs_steps:] for k, v in batch["obs"].items()}
    _tokens, absent = model.entity_tokens(obs)  # (B, T*3): robot, patient, target per frame
    assert absent[:, 2::3].all() and not absent[:, 0::3].any() and not absent[:, 1::3].any()
    base = model.predict_actions(batch)
    model.entity_embed.weight.data[2] += 1.0  # the target token's embedding: masked, no effect
    np.testing.assert_allclose(model.predict_actions(batch), base, atol=1e-6)


# -- one declaration per baseline ------------------------------------------------------------


@pytest.mark.parametrize("name", ALL)
def test_every_baseline_is_declared_once_and_registered(name: str) -> None:
    spec = get_spec(name)
    package = importlib.import_module(BASELINE_PACKAGES[name])
    assert spec.name == name and package.SPEC is spec
    assert POLICIES[name] == f"{BASELINE_PACKAGES[name]}:make_policy"
    assert TRAINERS[name] == f"{BASELINE_PACKAGES[name]}:train"
    assert set(package.PRESETS) == {"tiny", "small", "paper"}
    model_name = spec.model.partition(":")[2]
    assert getattr(package, model_name) is spec.model_class()
    with pytest.raises(AttributeError, match="no attribute 'NoSuchModel'"):
        package.NoSuchModel  # noqa: B018


def test_declarations_and_configs_load_without_torch() -> None:
    code = ("import sys\n"
            "from comani.policy_registry import TRAINERS, config_presets\n"
            "from policies.baselines.spec import BASELINE_PACKAGES, get_spec\n"
            "for name in BASELINE_PACKAGES:\n"
            "    spec = get_spec(name); spec.presets()['small']; spec.config_class()\n"
            "for name in TRAINERS:\n"
            "    config_presets(name)['small']\n"
            "print('torch' in sys.modules)\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True)
    assert result.stdout.strip() == "False"


def test_every_trainer_registers_the_configs_it_trains() -> None:
    """``comani train`` checks --config/--set against the registry's presets: they must be the
    very dicts the trainers pick from."""
    from comani.policy_registry import config_presets
    from policies.graphpoint.configuration_graphpoint import PRESETS as GRAPHPOINT_PRESETS

    assert config_presets("graphpoint") is GRAPHPOINT_PRESETS
    for name in ALL:
        assert config_presets(name) is get_spec(name).presets()
    assert config_presets("policies.remote:make_policy") is None  # an import path: its own


# -- the command line ------------------------------------------------------------------------


def test_cli_trains_a_baseline_in_the_action_space_asked_for(capsys, dataset_path: Path,
                                                             tmp_path: Path) -> None:
    from cli.main import main

    code = main(["train", "--policy", "cbf", "--data", str(dataset_path), "--config", "tiny",
                 "--steps", "2", "--device", "cpu", "--action-space", "absolute",
                 "--out", str(tmp_path / "run")])
    out = capsys.readouterr()
    assert code == 0, out.err
    checkpoint = out.out.split("checkpoint: ", 1)[1].splitlines()[0]
    state = torch.load(checkpoint, weights_only=True)
    assert state["config"]["action_space"] == "absolute"  # CbF's default is delta


@pytest.mark.parametrize(("policy", "value", "message"), [
    ("graphpoint", "delta", "graphpoint has no action space to choose"),
    ("dp3", "relative", "'relative' is not an action space; choose one of: absolute, delta"),
])
def test_cli_refuses_a_bad_action_space_in_one_line(capsys, dataset_path: Path, tmp_path: Path,
                                                    policy: str, value: str,
                                                    message: str) -> None:
    from cli.main import main

    code = main(["train", "--policy", policy, "--data", str(dataset_path), "--config", "tiny",
                 "--steps", "1", "--action-space", value, "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert message in " ".join(err.split())
    assert not (tmp_path / "run").exists()  # refused before any training started


@pytest.mark.parametrize("policy", ["dp3", "graphpoint"])
def test_cli_refuses_an_unknown_config_in_one_line(capsys, dataset_path: Path, tmp_path: Path,
                                                   policy: str) -> None:
    from cli.main import main

    code = main(["train", "--policy", policy, "--data", str(dataset_path), "--config", "smal",
                 "--steps", "1", "--out", str(tmp_path / "run")])
    err = " ".join(capsys.readouterr().err.split())
    assert code == 2 and "Traceback" not in err
    assert f"{policy} has no config 'smal'; choose one of: " in err and "small" in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("policy", ["diffusion_policy", "graphpoint"])
def test_cli_sets_config_fields_and_the_checkpoint_records_them(capsys, dataset_path: Path,
                                                                tmp_path: Path,
                                                                policy: str) -> None:
    from cli.main import main

    field, value, stored = (("prediction_type", "sample", "sample") if policy != "graphpoint"
                            else ("d_model", "16", 16))
    code = main(["train", "--policy", policy, "--data", str(dataset_path), "--config", "tiny",
                 "--steps", "1", "--device", "cpu", "--set", f"{field}={value}",
                 "--set", "lr=0.002", "--out", str(tmp_path / "run")])
    out = capsys.readouterr()
    assert code == 0, out.err
    checkpoint = out.out.split("checkpoint: ", 1)[1].splitlines()[0]
    state = torch.load(checkpoint, weights_only=True)
    config = state["config"]
    assert config[field] == stored
    assert state["train_config"]["lr"] == 0.002  # a training field reaches the loop too


@pytest.mark.parametrize(("pair", "message"), [
    ("prediction_typ=sample", "DiffusionPolicy has no config field 'prediction_typ'; its fields:"),
    ("lr=fast", "config field 'lr' is a float (now 0.0001); got 'fast'"),
    ("down_dims=64", "config field 'down_dims' is a tuple"),
    ("lr", "--set needs KEY=VALUE, got 'lr'"),
])
def test_cli_refuses_a_bad_config_field_in_one_line(capsys, dataset_path: Path, tmp_path: Path,
                                                     pair: str, message: str) -> None:
    from cli.main import main

    code = main(["train", "--policy", "diffusion_policy", "--data", str(dataset_path),
                 "--config", "small", "--steps", "1", "--set", pair,
                 "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code in (1, 2) and "Traceback" not in err
    assert message in " ".join(err.split())
    assert not (tmp_path / "run").exists()  # refused before any training started


# -- Point Policy's points are tracks -----------------------------------------------------------


def test_point_policy_declares_track_points_on_the_policy_and_its_factory() -> None:
    from comani.protocol import declared_point_mode
    from policies.registry import resolve

    factory = resolve("point_policy", POLICIES, "policy")
    assert declared_point_mode(factory) == "track"
    with pytest.warns(UserWarning, match="UNTRAINED"):
        policy = factory(config="tiny")
    assert declared_point_mode(policy) == "track"
    others = [name for name in ALL if name != "point_policy"]
    assert {declared_point_mode(resolve(name, POLICIES, "policy")) for name in others} == {
        "sample"}


def test_point_policy_refuses_data_without_track_points_naming_the_command(
        capsys, rotate_path: Path, tmp_path: Path) -> None:
    from cli.main import main
    from comani.datagen.observations import dataset_point_mode

    assert dataset_point_mode(rotate_path) == "sample"  # write_synthetic_dataset's default
    code = main(["train", "--policy", "point_policy", "--data", str(rotate_path), "--config",
                 "tiny", "--steps", "1", "--out", str(tmp_path / "run")])
    err = " ".join(capsys.readouterr().err.split())
    assert code == 2 and "Traceback" not in err, err
    assert "sample-mode entity points" in err
    assert f"comani dataset add-obs {rotate_path} --point-mode track" in err
    assert not (tmp_path / "run").exists()


_EPISODE_CALLS: list[dict[str, object]] = []


def _episode_noting_the_point_mode(env, policy, task, init_index, **kwargs):
    """The fake rollout, noting which point mode the worker asked for and the policy declared."""
    from comani.evaluation import fakes

    _EPISODE_CALLS.append({"asked": kwargs.pop("point_mode", "sample"),
                           "declared": getattr(policy, "point_mode", "sample")})
    return fakes.run_episode(env, fakes.FakePolicy(), task, init_index, **kwargs)


@pytest.mark.parametrize(("policy", "mode"), [("point_policy", "track"), ("act", "sample")])
def test_the_runner_perceives_a_policy_in_the_point_mode_it_declares(
        tmp_path: Path, policy: str, mode: str) -> None:
    from comani.evaluation import fakes
    from comani.evaluation.records import EPISODES_FILE, RUN_FILE, read_episodes
    from comani.evaluation.runner import evaluate

    _EPISODE_CALLS.clear()
    with pytest.warns(UserWarning, match="UNTRAINED"):
        evaluate(policy, "mod", tasks="0", trials=2, out_dir=tmp_path, progress=False,
                 env_factory=fakes.make_env, episode_fn=_episode_noting_the_point_mode,
                 policy_kwargs={"config": "tiny"})
    assert len(_EPISODE_CALLS) == 2
    assert all(call == {"asked": mode, "declared": mode} for call in _EPISODE_CALLS)
    # part of what was run; written only where it is not the default (older records stay)
    records = read_episodes(tmp_path / EPISODES_FILE)
    written = {mode} if mode == "track" else {None}
    assert {r["config"].get("point_mode") for r in records} == written
    assert json.loads((tmp_path / RUN_FILE).read_text()).get("point_mode") in written
    if mode == "track":  # a run from before tracks (sampled points) is not extended
        from comani.evaluation.records import RunConflictError

        for name in (RUN_FILE, EPISODES_FILE):
            lines = (tmp_path / name).read_text().replace(', "point_mode": "track"', "")
            (tmp_path / name).write_text(lines.replace('"point_mode": "track",', ""))
        with pytest.raises(RunConflictError, match="point_mode: 'sample' there, 'track' now"):
            evaluate(policy, "mod", tasks="0", trials=3, out_dir=tmp_path, progress=False,
                     env_factory=fakes.make_env, episode_fn=_episode_noting_the_point_mode,
                     policy_kwargs={"config": "tiny"})


@pytest.mark.sim
def test_point_policy_is_evaluated_on_track_mode_points(tmp_path: Path) -> None:
    """The real rollout: the untrained tiny Point Policy's entity points are tracks."""
    pytest.importorskip("mujoco")
    from comani.evaluation.runner import evaluate

    _PERCEPTION_SEEN.clear()
    with pytest.warns(UserWarning, match="UNTRAINED"):
        evaluate("point_policy", "mod", tasks="0", trials=1, max_steps=20, out_dir=tmp_path,
                 progress=False, policy_kwargs={"config": "tiny"},
                 episode_fn=_real_episode_noting_the_perception)
    (mode, status), = _PERCEPTION_SEEN
    assert mode == "track" and status["bowl"].startswith("track ("), status


_PERCEPTION_SEEN: list[tuple[str, dict[str, str]]] = []


def _real_episode_noting_the_perception(env, policy, task, init_index, **kwargs):
    from comani.evaluation.rollout import run_episode

    result = run_episode(env, policy, task, init_index, **kwargs)
    _PERCEPTION_SEEN.append((env.perception.mode, dict(env.perception.status)))
    return result


# -- the shipped models ----------------------------------------------------------------------


def test_a_shipped_baseline_is_what_runs_without_a_checkpoint(dataset_path: Path, tmp_path: Path,
                                                              monkeypatch) -> None:
    """Where a baseline's suite model ships, the factory and the evaluator load it when no
    checkpoint is named (CoMani-Seq the Mod one), and the run records its hash; asking for an
    untrained config, or a suite with none shipped, still gets no weights."""
    import hashlib

    from comani.evaluation import fakes
    from comani.evaluation.runner import evaluate
    from comani.policy_registry import default_checkpoint
    from policies.baselines.spec import BaselineSpec
    from policies.common.training import export_for_inference

    spec = get_spec("cbf")
    trained = spec.train(dataset_path, config="tiny", steps=2, out_dir=tmp_path / "run")
    shipped = tmp_path / "checkpoints" / "cbf-small-mod.pt"
    export_for_inference(trained, shipped)
    monkeypatch.setattr(BaselineSpec, "shipped_checkpoint",
                        lambda self, suite="mod": tmp_path / "checkpoints"
                        / f"{self.name}-small-{'mod' if suite == 'seq' else suite}.pt")

    assert spec.default_checkpoint(suite="seq") == shipped
    assert default_checkpoint("cbf", suite="mod") == str(shipped)
    assert default_checkpoint("cbf", suite="act") is None  # none shipped for Act
    assert default_checkpoint("cbf", suite="mod", config="tiny") is None
    assert default_checkpoint("dp3", suite="mod") is None
    loaded = spec.make_policy().model.state_dict()
    for key, value in torch.load(shipped, weights_only=True)["model"].items():
        assert torch.equal(loaded[key].to(value.dtype), value), key

    evaluate("cbf", "mod", tasks="0", trials=1, out_dir=tmp_path / "eval", progress=False,
             env_factory=fakes.make_env, max_steps=20)
    run = json.loads((tmp_path / "eval" / "run.json").read_text())
    assert run["checkpoint_sha256"] == hashlib.sha256(shipped.read_bytes()).hexdigest()


def test_a_baseline_ships_from_the_package_that_declares_it() -> None:
    """The shipped checkpoint's folder comes from the config's package, not from the name (a
    plug-in or renamed baseline need not live under policies/baselines/<name>/)."""
    from policies.baselines.spec import BaselineSpec

    spec = BaselineSpec(name="renamed", config="policies.baselines.cbf.configuration_cbf:CbFConfig",
                        model="policies.baselines.cbf.modeling_cbf:CbFModel")
    path = spec.shipped_checkpoint("seq")
    assert path.name == "renamed-small-mod.pt"
    assert path.parent == Path(__file__).resolve().parents[1] / "policies/baselines/cbf/checkpoints"


def _shipped_baselines() -> list[str]:
    from policies.baselines.spec import BASELINE_PACKAGES

    return [name for name in BASELINE_PACKAGES if get_spec(name).shipped_checkpoint().exists()]


@pytest.mark.parametrize("name", _shipped_baselines())
def test_each_shipped_baseline_trained_to_length_on_mod_id_only(name: str) -> None:
    """A baseline that ships for CoMani-Mod loads with today's code, says it trained its named
    config's full steps (so its records are not under-trained), and saw only Mod ID tasks less
    Mod ID 7 (Act OOD 7), so no suite's OOD task was trained on."""
    from comani.episode_records import shortfall
    from comani.provenance import checkpoint_provenance, training_length
    from comani.tasks import suite_tasks
    from comani.tasks.leakage import ood_elsewhere

    path = get_spec(name).shipped_checkpoint()
    assert path.stat().st_size < 16 * 2**20  # the device carries files of at most 16 MiB out
    policy = get_spec(name).make_policy()
    assert not policy.model.training
    length = training_length(path)
    assert length is not None and shortfall({"training": length}) is None
    # the full `small` recipe, whether or not the checkpoint predates recording it
    assert length["steps"] >= get_spec(name).presets()["small"].steps
    assert length.get("config", "small") == "small"
    provenance = checkpoint_provenance(path)
    trained = {(t["suite"], t["paper_index"]) for t in provenance["trained_tasks"]}
    assert trained == {("mod", t.paper_index.value) for t in suite_tasks("mod", "id")
                       if t.paper_index.value != 7}
    assert ood_elsewhere(provenance) == []
