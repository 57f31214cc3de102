"""GraphPoint: masks, frames, pose recovery, RPC, flow sampling, variants, checkpoints, overfit.

All on CPU with the ``tiny`` config and synthetic demos in the dataset contract's layout.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torch.utils.data import default_collate

from comani.protocol import Policy, validate_output
from comani.sim.gripper_keypoints import gripper_keypoints
from comani.tasks import suite_tasks
from policies.common.dataset import write_synthetic_dataset
from policies.common.training import CheckpointMismatchError
from policies.graphpoint import VARIANTS, get_config, load_model, make_policy
from policies.graphpoint.modeling_graphpoint import (
    ACTOR,
    PATIENT,
    TARGET,
    EncoderBlock,
    GraphPointModel,
    decoder_attention_mask,
    global_attention_mask,
    keypoints_to_action,
    mask_missing_target,
    role_aware_point_collapse,
)
from policies.graphpoint.training import build_language_cache, fit_normalizer, make_dataset, train


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)  # shared CI cores: two threads contend badly on tiny models


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Act tasks 0 (put), 3 (rotate: no target) and 4 (sweep), 2 demos each."""
    tasks = [t for t in suite_tasks("act") if t.paper_index.value in (0, 3, 4)]
    return write_synthetic_dataset(tmp_path_factory.mktemp("gp") / "act.hdf5", tasks,
                                   demos_per_task=2, length=24)


def _model(data: Path, variant: str | None = None, **overrides: object) -> GraphPointModel:
    cfg = get_config("tiny", variant, **overrides)
    model = GraphPointModel(cfg, build_language_cache(cfg))
    model.normalizer = fit_normalizer(model, make_dataset(data, cfg, split=None))
    return model


def _batch(data: Path, model: GraphPointModel, items: tuple[int, ...] = (0, 30, 60, 90, 100)):
    dataset = make_dataset(data, model.config, split=None)
    batch = default_collate([dataset[i] for i in items])
    assert set(batch["task"]["action"]) == {"put", "rotate", "sweep"}
    return batch


def _obs(data: Path, demo: int = 0, t: int = 0) -> dict[str, np.ndarray]:
    import h5py

    with h5py.File(data) as f:
        group = f[f"data/demo_{demo}/obs"]
        return {k: group[k][t] for k in ("actor_points", "patient_points", "target_points",
                                          "cam_extrinsics", "eef_pos", "eef_quat")}


# -- attention masks -----------------------------------------------------------------------

def _token(role: int, time: int, cls: int, n_times: int = 3, n_cls: int = 2) -> int:
    return (role * n_times + time) * n_cls + cls


def test_chain_mask_links_neighbours_and_masks_actor_target() -> None:
    mask = global_attention_mask(3, 3, 2, "chain")
    tok = _token
    assert mask[tok(ACTOR, 1, 0), tok(PATIENT, 1, 1)]
    assert mask[tok(PATIENT, 1, 0), tok(ACTOR, 1, 0)]
    assert mask[tok(PATIENT, 2, 0), tok(TARGET, 2, 1)]
    assert mask[tok(TARGET, 0, 0), tok(PATIENT, 0, 0)]
    for t in range(3):  # actor and target never see each other, at any pair of times
        for u in range(3):
            assert not mask[tok(ACTOR, t, 0), tok(TARGET, u, 0)]
            assert not mask[tok(TARGET, t, 1), tok(ACTOR, u, 1)]
    # within-role temporal links, but no cross-role links across times
    assert mask[tok(ACTOR, 0, 0), tok(ACTOR, 2, 1)] and mask[tok(TARGET, 2, 0), tok(TARGET, 0, 0)]
    assert not mask[tok(ACTOR, 0, 0), tok(PATIENT, 1, 0)]
    assert torch.equal(mask, mask.T)  # bidirectional
    assert global_attention_mask(3, 3, 2, "full").all()


def test_missing_target_is_masked_for_everyone_else() -> None:
    base = global_attention_mask(3, 3, 2, "chain")
    masks = mask_missing_target(base, 3, 2, torch.tensor([True, False]))
    assert masks.shape == (2, 1, 18, 18)
    assert torch.equal(masks[0, 0], base)
    target_keys = slice(_token(TARGET, 0, 0), None)
    assert not masks[1, 0, : _token(TARGET, 0, 0), target_keys].any()
    assert masks[1, 0].any(-1).all()  # no attention row is left empty (NaN-free softmax)


def test_decoder_history_sees_only_history() -> None:
    mask = decoder_attention_mask(4, 3)
    assert not mask[:4, 4:].any() and mask[:4, :4].all() and mask[4:].all()


def test_encoder_block_rows_match_slicing_the_full_output() -> None:
    """The encoder's last layers compute only the tokens that leave it; that must equal
    running the whole block and keeping those rows (per-row and per-batch masks alike)."""
    torch.manual_seed(0)
    block = EncoderBlock(16, 2, 8, 2).eval()
    for p in block.parameters():  # the AdaLN projections start at zero: make them count
        torch.nn.init.normal_(p, std=0.3)
    x, cond = torch.randn(2, 18, 16), torch.randn(2, 8)
    mask = mask_missing_target(global_attention_mask(3, 3, 2, "chain"), 3, 2,
                               torch.tensor([True, False]))
    rows = torch.tensor([4, 5, 10, 11, 16, 17])
    with torch.no_grad():
        torch.testing.assert_close(block(x, cond, mask, rows=rows), block(x, cond, mask)[:, rows])
        key_mask = torch.rand(2, 1, 1, 18) > 0.3
        torch.testing.assert_close(block(x, cond, key_mask, rows=slice(0, 2)),
                                   block(x, cond, key_mask)[:, :2])


# -- geometry ------------------------------------------------------------------------------

def test_points_are_relative_to_the_current_tcp(data: Path) -> None:
    model = _model(data).eval()
    batch = _batch(data, model)
    geo = model.geometry(batch["obs"], batch["future"])
    tcp = batch["obs"]["actor_points"][:, -1, 5]
    torch.testing.assert_close(geo["tcp"], tcp)
    torch.testing.assert_close(geo["actor"][:, -1, 5], torch.zeros_like(tcp))
    torch.testing.assert_close(geo["actor"], batch["obs"]["actor_points"] - tcp[:, None, None])
    future = geo["target_traj"][..., :18].reshape(-1, 10, 6, 3)
    torch.testing.assert_close(future, batch["future"]["actor_points"] - tcp[:, None, None])
    torch.testing.assert_close(geo["target_traj"][..., 18], batch["future"]["actions"][..., 6])
    absolute = _model(data, "absolute_coords").eval().geometry(batch["obs"])
    torch.testing.assert_close(absolute["actor"], batch["obs"]["actor_points"])


def test_kabsch_recovers_the_world_pose_through_the_camera() -> None:
    rng = np.random.default_rng(3)
    cam_to_world = np.eye(4)
    cam_to_world[:3, :3] = Rotation.random(random_state=1).as_matrix()
    cam_to_world[:3, 3] = [1.0, -0.2, 1.5]
    world_to_cam = np.linalg.inv(cam_to_world)
    poses = [(rng.uniform(-0.3, 0.3, 3), Rotation.random(random_state=i).as_matrix(), o)
             for i, o in enumerate((0.0, 0.03, 0.08))]
    keypoints = np.array([gripper_keypoints(p, r, o) for p, r, o in poses])
    keypoints_cam = keypoints @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    actions = keypoints_to_action(keypoints_cam, np.array([-1.0, 0.2, 3.0]), cam_to_world)
    for (pos, rot, _), action in zip(poses, actions, strict=True):
        np.testing.assert_allclose(action[:3], pos, atol=1e-6)
        np.testing.assert_allclose(Rotation.from_rotvec(action[3:6]).as_matrix(), rot, atol=1e-6)
    np.testing.assert_allclose(actions[:, 6], [-1.0, 0.2, 1.0])  # gripper clipped to [-1, 1]


def test_rpc_collapses_patient_to_nearest_points_and_target_to_centroid() -> None:
    gen = torch.Generator().manual_seed(0)
    patient = torch.randn(2, 3, 8, 3, generator=gen)
    target = torch.randn(2, 3, 8, 3, generator=gen)
    tcp = torch.randn(2, 3, 3, generator=gen)
    new_p, new_t = role_aware_point_collapse(patient, target, tcp, torch.tensor([True, False]),
                                             torch.tensor([False, True]), nearest=4)
    nearest = (patient[0, 1] - tcp[0, 1]).norm(dim=-1).argsort()[:4]
    expected = patient[0, 1, nearest].mean(0)
    torch.testing.assert_close(new_p[0, 1], expected.expand(8, 3))
    torch.testing.assert_close(new_p[1], patient[1])  # not collapsed
    torch.testing.assert_close(new_t[1, 2], target[1, 2].mean(0).expand(8, 3))
    torch.testing.assert_close(new_t[0], target[0])


# -- flow decoder --------------------------------------------------------------------------

def test_flow_sampling_shapes_and_seeded_determinism(data: Path) -> None:
    model = _model(data).eval()
    batch = _batch(data, model)
    with torch.no_grad():
        geo = model.normalize_points(model.geometry(batch["obs"]))
        lang = model.language_condition(batch["task"])
        has_target = batch["task"]["has_target"].bool()
        memory, ok = model.encode(geo, lang, has_target)

    def draw(seed: int) -> torch.Tensor:
        return model.sample(geo["actor"].flatten(2), memory, ok, lang,
                            torch.Generator().manual_seed(seed))

    first = draw(7)
    assert first.shape == (5, 10, 19) and torch.isfinite(first).all()
    torch.testing.assert_close(first, draw(7))
    assert not torch.allclose(first, draw(8))

    # the sampler's per-call caching (memory keys/values, all steps' conditioning at once)
    # integrates the same flow as the training-time velocity, one Euler step at a time
    steps = model.config.flow_steps
    z = torch.randn(first.shape, generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        for i in range(steps):
            tau = torch.full((z.shape[0],), 1.0 - i / steps)
            z = z - model.velocity(z, tau, geo["actor"].flatten(2), memory, ok, lang) / steps
    torch.testing.assert_close(first, z, rtol=1e-4, atol=1e-5)


def test_language_variants_condition_on_the_right_words(data: Path) -> None:
    task_on = {"action": ["put"], "modifier": ["on"], "instruction": ["Put the bowl on the plate."]}
    task_right = {"action": ["put"], "modifier": ["right"],
                  "instruction": ["Put the bowl to the right of the plate."]}
    factored = _model(data)
    assert not torch.allclose(factored.language_condition(task_on),
                              factored.language_condition(task_right))
    raw = _model(data, "raw_language")
    assert not torch.allclose(raw.language_condition(task_on), raw.language_condition(task_right))
    assert torch.count_nonzero(raw.language_condition(task_on)[:, 32:]) == 0  # l_mod slot empty
    none = _model(data, "no_language")
    assert torch.count_nonzero(none.language_condition(task_on)) == 0


@pytest.mark.parametrize("variant", [None, *VARIANTS])
def test_each_variant_trains_and_acts(data: Path, variant: str | None) -> None:
    model = _model(data, variant, rpc_prob=0.5 if variant != "no_rpc" else 0.0)
    batch = _batch(data, model)
    loss, logs = model.compute_loss(batch)
    loss.backward()
    assert torch.isfinite(loss) and logs["flow_loss"] > 0
    grads = {name: p.grad for name, p in model.named_parameters() if p.grad is not None}
    assert all(torch.isfinite(g).all() for g in grads.values())
    # gates start at zero (DiT-style), so check the paths that must learn from step one
    must_learn = ["point_mlp.0.weight", "out.weight", "decoder.0.norm_cross.mod.weight",
                  "global_blocks.0.norm_attn.mod.bias", "progress_head.0.weight"]
    if variant != "no_language":  # the language condition reaches the global blocks
        must_learn += ["act_proj.weight", "global_blocks.0.norm_attn.mod.weight"]
    for name in must_learn:
        assert grads[name].abs().sum() > 0, f"no gradient reaches {name}"
    policy = make_policy_from(model)
    for task in (suite_tasks("act")[0], suite_tasks("act")[3]):  # put, rotate
        policy.reset(task.instruction, task.subtasks[0])
        for t in range(3):
            actions, progress = validate_output(policy.infer(_obs(data, 0, t)))
            assert actions.shape == (10, 7) and 0.0 <= progress <= 1.0



@pytest.mark.parametrize("variant", [None, *VARIANTS])
def test_frozen_policy_acts_like_the_eager_one(data: Path, variant: str | None) -> None:
    from policies.graphpoint import GraphPointPolicy

    model = _model(data, variant)
    torch.manual_seed(0)
    with torch.no_grad():  # off the zero-gate initialisation, so every path shapes the output
        for param in model.parameters():
            param.add_(0.05 * torch.randn_like(param))
    eager, frozen = GraphPointPolicy(model, freeze=False), GraphPointPolicy(model, freeze=True)
    for task in (suite_tasks("act")[0], suite_tasks("act")[3]):  # put, rotate (no target)
        for policy in (eager, frozen):
            policy.reset(task.instruction, task.subtasks[0])
        for t in range(3):
            want, got = eager.infer(_obs(data, 0, t)), frozen.infer(_obs(data, 0, t))
            np.testing.assert_allclose(got["actions"], want["actions"], atol=1e-4)
            assert got["progress"] == pytest.approx(want["progress"], abs=1e-5)
    assert len(frozen._frozen) == 2 and not eager._frozen  # one encoder + one flow graph

def test_infer_batch_answers_each_env_as_infer_alone(data: Path) -> None:
    """One stacked forward for several environments (--envs-per-worker) gives each the chunk
    and progress a policy of its own would, history, start reference and seed included,
    over partial batches and a task without a target."""
    from policies.graphpoint import GraphPointPolicy

    model = _model(data)
    torch.manual_seed(0)
    with torch.no_grad():  # off the zero-gate initialisation, so every path shapes the output
        for param in model.parameters():
            param.add_(0.05 * torch.randn_like(param))
    tasks = [suite_tasks("act")[i] for i in (0, 3, 4)]  # put, rotate (no target), sweep
    batched = GraphPointPolicy(model)
    alone = [GraphPointPolicy(model) for _ in tasks]
    for env, (task, single) in enumerate(zip(tasks, alone, strict=True)):
        single.set_seed(10 + env)
        single.reset(task.instruction, task.subtasks[0])
        batched.set_seed_env(env, 10 + env)
        batched.reset_env(env, task.instruction, task.subtasks[0])
    for t, envs in enumerate([[0, 1, 2], [0, 2], [1, 2], [0, 1, 2]]):
        observations = [_obs(data, 2 * env, t) for env in envs]  # demos 0, 2, 4: the 3 tasks
        got = batched.infer_batch(observations, envs)
        assert len(got) == len(envs)
        for env, obs, answer in zip(envs, observations, got, strict=True):
            want = alone[env].infer(obs)
            np.testing.assert_allclose(answer["actions"], want["actions"], atol=1e-4)
            assert answer["progress"] == pytest.approx(want["progress"], abs=1e-5)
    outputs = [batched.infer_batch([_obs(data, 0, 5)] * 2, [0, 2])[i]["actions"] for i in (0, 1)]
    assert not np.allclose(outputs[0], outputs[1])  # each env its own state, not a copy


def make_policy_from(model: GraphPointModel):
    from policies.graphpoint import GraphPointPolicy

    return GraphPointPolicy(model, seed=0)


def test_policy_protocol_history_and_reset(data: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        policy = make_policy(config="tiny")
    assert isinstance(policy, Policy)
    assert policy.observation_keys == {"actor_points", "patient_points", "target_points",
                                       "cam_extrinsics"}
    with pytest.raises(RuntimeError, match="reset"):
        policy.infer(_obs(data))
    task = suite_tasks("act")[0]
    policy.reset(task.instruction, task.subtasks[0])
    first = policy.infer(_obs(data, 0, 0))
    for t in range(1, 6):
        policy.infer(_obs(data, 0, t))
    assert len(policy._frames) == policy.model.config.n_obs_steps  # bounded history
    policy.reset(task.instruction, task.subtasks[0])
    assert len(policy._frames) == 0
    np.testing.assert_allclose(policy.infer(_obs(data, 0, 0))["actions"], first["actions"])
    policy.set_seed(1)  # the evaluator seeds each episode; reset() keeps that seed
    policy.reset(task.instruction, task.subtasks[0])
    assert not np.allclose(policy.infer(_obs(data, 0, 0))["actions"], first["actions"])



def test_bfloat16_encoder_keeps_the_memory_close_and_the_weights_untouched(data: Path) -> None:
    from policies.graphpoint import GraphPointPolicy

    model = _model(data)
    exact, fast = GraphPointPolicy(model), GraphPointPolicy(model, encoder_dtype=torch.bfloat16)
    assert model.frame_embed.dtype == torch.float32  # the bf16 copy is the policy's own
    task = suite_tasks("act")[0]
    for policy in (exact, fast):
        policy.reset(task.instruction, task.subtasks[0])
        actions = policy.infer(_obs(data))["actions"]
        assert actions.shape == (10, 7) and np.isfinite(actions).all()
    env = exact._env(0)  # the plain interface's environment
    geo = model.normalize_points(model.geometry(exact._window([env])))
    has_target = torch.tensor([True])
    memory, ok = exact._encode(geo, env.lang, has_target)
    memory_bf16, ok_bf16 = fast._encode(geo, env.lang, has_target)
    assert memory_bf16.dtype == torch.float32 and torch.equal(ok, ok_bf16)
    error = (memory_bf16 - memory).norm() / memory.norm()
    assert 0 < error < 0.05  # rounded (so it did run in bf16), but close
    with pytest.raises(ValueError, match="encoder_precision"):
        make_policy(config="tiny", encoder_precision="float16")

# -- training, checkpoints -----------------------------------------------------------------

def test_checkpoint_round_trip_resume_and_mismatch(data: Path, tmp_path: Path) -> None:
    checkpoint = train(data, "tiny", steps=6, out_dir=tmp_path, resume=False)
    assert checkpoint.name == "step_000006.pt"
    state = torch.load(checkpoint, weights_only=True)
    assert state["extra"]["language"]["encoder"] == "fake"
    assert "act:3 (code:5)" in state["extra"]["dataset"]["demos_per_task"]
    resumed = train(data, "tiny", steps=10, out_dir=tmp_path)
    steps = [json.loads(line)["step"] for line in (tmp_path / "metrics.jsonl").open()]
    assert resumed.name == "step_000010.pt" and steps.count(6) == 1 and steps[-1] == 10

    loaded = load_model(resumed)
    reference = torch.load(resumed, weights_only=True)["model"]
    for key, value in loaded.state_dict().items():
        torch.testing.assert_close(value, reference[key])
    task = suite_tasks("act")[3]
    outputs = []
    for _ in range(2):
        policy = make_policy(resumed, seed=5)
        policy.reset(task.instruction, task.subtasks[0])
        outputs.append(policy.infer(_obs(data, 2, 0))["actions"])
    np.testing.assert_allclose(outputs[0], outputs[1])

    with pytest.raises(CheckpointMismatchError, match=r"config\.d_model"):
        train(data, "tiny", steps=12, out_dir=tmp_path, d_model=16)
    with pytest.raises(ValueError, match="variant"):
        make_policy(resumed, variant="no_rpc")
    state["code_version"] = "comani-0.0.0/GraphPointModel-v0"
    torch.save(state, tmp_path / "old.pt")
    with pytest.raises(CheckpointMismatchError, match="code version"):
        load_model(tmp_path / "old.pt")


def test_tiny_model_overfits_a_few_demos(tmp_path: Path) -> None:
    tasks = [t for t in suite_tasks("act") if t.paper_index.value in (3, 4)]
    data = write_synthetic_dataset(tmp_path / "few.hdf5", tasks, demos_per_task=2, length=30)
    train(data, "tiny", steps=200, out_dir=tmp_path / "run", resume=False, lr=3e-3)
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").open()]
    first, last = records[0]["loss"], np.mean([r["loss"] for r in records[-2:]])
    assert last < 0.45 * first, f"loss only fell from {first:.3f} to {last:.3f}"
