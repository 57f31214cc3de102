"""What the baselines share: the action/proprio encodings, the model base, the protocol adapter.

Each baseline is a ``torch.nn.Module`` with

* ``observation_keys`` - the dataset/observation keys it reads (proprio included),
* ``compute_loss(batch) -> (loss, logs)`` - what :mod:`policies.common.training` calls,
* ``predict_actions(batch, generator=None) -> (B, H, 7)`` numpy: absolute world-frame TCP
  targets + gripper,

and :class:`BaselinePolicy` turns it into a :class:`comani.protocol.Policy` (observation history,
instruction embedding, batching). A batch is what :class:`policies.common.dataset.WindowDataset`
collates: ``{"obs": {key: (B, T_obs, ...)}, "future": {"actions": (B, H, 7), ...}, "task":
{"instruction": [str] * B, ...}}``; at inference ``"language": (B, E)`` replaces ``"task"``.
Models use only the last ``n_obs_steps`` frames of the history they are given.

Rotations are learned as the continuous 6-D representation (first two columns of the rotation
matrix, Zhou et al.) rather than the axis-angle the dataset stores, because axis-angle jumps at
pi and diffusion/regression heads average across the jump. Diffusion Policy does the same for
absolute-pose actions.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import torch

from comani.errors import CoManiValueError
from comani.protocol import ACTION_DIM, RGB_KEYS
from comani.sim.rotations import matrix_to_rotvec
from comani.tasks.registry import Subtask
from policies.baselines.action_space import (
    ABSOLUTE,
    DELTA,
    STATS_NAME,
    absolute_to_delta,
    current_tcp,
    delta_to_absolute,
    matrix_to_rot6d,
    quat_wxyz_to_matrix,
    rot6d_to_matrix,
    window_deltas,
)
from policies.baselines.configuration import (  # noqa: F401  (re-exported: older imports)
    OPTIMISATION_FIELDS,
    BaselineConfig,
    ConfigT,
    pick_config,
)
from policies.common.keypoint_actions import rotvec_to_matrix
from policies.common.language import EmbeddingCache, get_text_encoder
from policies.common.normalization import FeatureStats, Normalizer

#: Model-space action: position (3) + rotation 6-D (6) + gripper (1).
MODEL_ACTION_DIM = 10
#: Proprio vector: TCP position (3) + TCP rotation 6-D (6) + fingertip opening (1).
PROPRIO_DIM = 10
PROPRIO_KEYS = ("eef_pos", "eef_quat", "gripper_opening")


# --------------------------------------------------------------------------------------------
# Rotations (torch, batched) and the action / proprio encodings
# --------------------------------------------------------------------------------------------


def matrices_to_rotvecs(matrix: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) axis-angle vectors (one rotation at a time: chunks are short)."""
    m = np.asarray(matrix, dtype=np.float64)
    flat = [matrix_to_rotvec(r) for r in m.reshape(-1, 3, 3)]
    return np.asarray(flat).reshape(*m.shape[:-2], 3)


def encode_actions(actions: torch.Tensor) -> torch.Tensor:
    """Dataset actions (..., 7) -> model actions (..., 10)."""
    rot6d = matrix_to_rot6d(rotvec_to_matrix(actions[..., 3:6]))
    return torch.cat([actions[..., :3], rot6d, actions[..., 6:7]], dim=-1)


def decode_actions(model_actions: torch.Tensor) -> np.ndarray:
    """Model actions (..., 10) -> executable (..., 7) numpy (gripper clipped to [-1, 1])."""
    matrix = rot6d_to_matrix(model_actions[..., 3:9]).detach().cpu().double().numpy()
    pos = model_actions[..., :3].detach().cpu().double().numpy()
    grip = np.clip(model_actions[..., 9:10].detach().cpu().double().numpy(), -1.0, 1.0)
    return np.concatenate([pos, matrices_to_rotvecs(matrix), grip], axis=-1)


def proprio_vector(obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """(..., 10) from eef_pos, eef_quat (wxyz) and gripper_opening."""
    rot6d = matrix_to_rot6d(quat_wxyz_to_matrix(obs["eef_quat"].float()))
    return torch.cat([obs["eef_pos"].float(), rot6d, obs["gripper_opening"].float()], dim=-1)


# --------------------------------------------------------------------------------------------
# The shared model base: normalisation, language, proprio, action targets
# --------------------------------------------------------------------------------------------


def fit_normalizer(dataset: Any) -> Normalizer:
    """Statistics every baseline needs, from a :class:`policies.common.dataset.WindowDataset`.

    Model-space actions and proprio get min-max ranges (diffusion heads clip to [-1, 1]); their
    6-D rotation parts already lie in [-1, 1] and are left as they are.
    """
    normalizer = Normalizer()
    actions = encode_actions(torch.as_tensor(dataset.all_frames("actions"), dtype=torch.float32))
    proprio = proprio_vector({k: torch.as_tensor(dataset.all_frames(k)) for k in PROPRIO_KEYS})
    deltas = torch.as_tensor(delta_statistics_sample(dataset), dtype=torch.float32)
    for name, values in ((STATS_NAME[ABSOLUTE], actions), (STATS_NAME[DELTA], deltas),
                         ("proprio", proprio)):
        normalizer.fit(name, values.numpy(), mode="minmax")
        stats = normalizer.stats[name]
        stats.offset[3:9], stats.spread[3:9] = 0.0, 1.0
    return normalizer


def delta_statistics_sample(dataset: Any) -> np.ndarray:
    """Every delta action the dataset's training windows ask for (see
    :func:`policies.baselines.action_space.window_deltas`), over all selected demos."""
    lengths = [info.length for info in dataset.demos]
    per_demo = {key: np.split(dataset.all_frames(key), np.cumsum(lengths)[:-1])
                for key in ("actions", "eef_pos", "eef_quat")}
    return np.concatenate([window_deltas(a, p, q, dataset.horizon) for a, p, q in zip(
        per_demo["actions"], per_demo["eef_pos"], per_demo["eef_quat"], strict=True)])


class BaselineModel(torch.nn.Module):
    """Base of the baseline networks: owns the config, normaliser and instruction cache.

    The instruction cache travels with the model (and its checkpoint), so neither training nor
    evaluation runs the sentence encoder in its loop.
    """

    observation_keys: frozenset[str] = frozenset(PROPRIO_KEYS)
    #: Future-window keys the loss needs (actions for all; Point Policy adds actor points).
    future_keys: tuple[str, ...] = ("actions",)

    @classmethod
    def fit_normalizer(cls, dataset: Any) -> Normalizer:
        """Statistics from the training data; subclasses add their own features."""
        return fit_normalizer(dataset)

    @classmethod
    def add_identity_stats(cls, normalizer: Normalizer) -> None:
        """Identity statistics for the subclass's own features (untrained models)."""

    def __init__(self, config: BaselineConfig, normalizer: Normalizer,
                 embeddings: EmbeddingCache) -> None:
        super().__init__()
        self.config = config
        self.normalizer = normalizer
        self.embeddings = embeddings

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def language(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """(B, E) instruction embeddings: given directly, or looked up from the task strings."""
        if "language" in batch:
            return torch.as_tensor(batch["language"], dtype=torch.float32, device=self.device)
        vectors = np.stack([self.embeddings(text) for text in batch["task"]["instruction"]])
        return torch.as_tensor(vectors, dtype=torch.float32, device=self.device)

    def proprio(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """(B, T, 10) normalised proprio of the last ``n_obs_steps`` frames."""
        frames = last_frames({k: obs[k] for k in PROPRIO_KEYS}, self.config.n_obs_steps)
        return self.normalizer.normalize("proprio", proprio_vector(frames).to(self.device))

    @property
    def action_stats(self) -> str:
        """The normaliser entry of this model's action space."""
        return STATS_NAME[self.config.action_space]

    def target_actions(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """(B, H, 10) normalised model-space actions of the future window, in the config's
        action space (deltas against the TCP of the last observed frame)."""
        actions = batch["future"]["actions"][:, : self.config.horizon].float().to(self.device)
        if self.config.action_space == DELTA:
            tcp = current_tcp({k: batch["obs"][k].float().to(self.device)
                               for k in ("eef_pos", "eef_quat")})
            encoded = absolute_to_delta(actions, *tcp)
        else:
            encoded = encode_actions(actions)
        return self.normalizer.normalize(self.action_stats, encoded)

    def decode(self, normalized: torch.Tensor, obs: Mapping[str, torch.Tensor]) -> np.ndarray:
        """(B, H, 10) normalised model actions -> (B, H, 7) executable (absolute) numpy; a
        delta prediction is applied to the TCP pose of ``obs``'s last frame."""
        model_actions = self.normalizer.unnormalize(self.action_stats, normalized)
        if self.config.action_space == DELTA:
            tcp = current_tcp({k: obs[k].to(model_actions) for k in ("eef_pos", "eef_quat")})
            model_actions = delta_to_absolute(model_actions, *tcp)
        return decode_actions(model_actions)


# --------------------------------------------------------------------------------------------
# The protocol adapter
# --------------------------------------------------------------------------------------------


class BaselinePolicy:
    """A trained baseline model behind :class:`comani.protocol.Policy`.

    Keeps the last ``n_obs_steps`` observations (the first one repeated at an episode start, as
    the training windows clamp at frame 0) and the frozen embedding of the full instruction.
    """

    def __init__(self, model: torch.nn.Module, embeddings: EmbeddingCache,
                 text_encoder: str | None = None) -> None:
        self.model = model.eval()
        self.embeddings = embeddings
        self.text_encoder = text_encoder or embeddings.encoder_name
        self.observation_keys: frozenset[str] = frozenset(model.observation_keys)
        self.n_obs_steps: int = model.config.n_obs_steps
        self._history: deque[dict[str, np.ndarray]] = deque(maxlen=self.n_obs_steps)
        self._language: np.ndarray | None = None
        self._generator: torch.Generator | None = None

    def embed(self, instruction: str) -> np.ndarray:
        """The cached embedding, or (for an instruction never cached) the encoder's."""
        if instruction in self.embeddings.table:
            return self.embeddings(instruction)
        vector = get_text_encoder(self.text_encoder).encode([instruction])[0]
        self.embeddings.table[instruction] = vector
        return vector

    def set_seed(self, seed: int) -> None:
        """Seed the diffusion sampler (the evaluator calls this once per episode)."""
        self._generator = torch.Generator(device=self.model.device).manual_seed(int(seed))

    def reset(self, instruction: str, graph: Subtask | None = None) -> None:
        self._history.clear()
        self._language = self.embed(instruction)

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        if self._language is None:
            raise RuntimeError("call reset(instruction, graph) before infer(obs)")
        missing = sorted(k for k in self.model.observation_keys if k not in obs)
        if missing:
            raise KeyError(f"observation lacks {missing}; this policy reads "
                           f"{sorted(self.model.observation_keys)}")
        frame = {k: np.asarray(obs[k]) for k in self.model.observation_keys}
        if not self._history:
            self._history.extend([frame] * self.n_obs_steps)
        else:
            self._history.append(frame)
        batch_obs = {k: torch.as_tensor(np.stack([f[k] for f in self._history]))[None]
                     for k in frame}
        batch = {"obs": batch_obs, "language": torch.as_tensor(self._language)[None]}
        with torch.no_grad():
            actions = self.model.predict_actions(batch, generator=self._generator)[0]
        if actions.shape[-1] != ACTION_DIM:
            raise AssertionError(f"model returned {actions.shape}, expected (H, {ACTION_DIM})")
        return {"actions": actions}


def last_frames(obs: Mapping[str, torch.Tensor], n: int) -> dict[str, torch.Tensor]:
    """The last ``n`` frames of every (B, T, ...) observation."""
    return {k: v[:, -n:] for k, v in obs.items()}


class DiffusionBaselineModel(BaselineModel):
    """DP, DP3 and CbF differ only in how they encode observations (``global_condition``); the
    denoising loss (on the noise or on the clean chunk, the config's ``prediction_type``) and
    DDIM sampling over the normalised action chunk are shared here."""

    def build_denoiser(self, cond_dim: int) -> None:
        from policies.common.diffusion import ConditionalUnet1D, NoiseScheduler

        cfg = self.config
        self.denoiser = ConditionalUnet1D(MODEL_ACTION_DIM, cond_dim, cfg.down_dims)
        self.scheduler = NoiseScheduler(cfg.num_train_timesteps, cfg.num_inference_steps,
                                        prediction_type=cfg.prediction_type)

    def global_condition(self, batch: Mapping[str, Any]) -> torch.Tensor:
        raise NotImplementedError

    def compute_loss(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        target = self.target_actions(batch)
        noise = torch.randn_like(target)
        steps = self.scheduler.sample_timesteps(target.shape[0], device=self.device)
        noisy = self.scheduler.add_noise(target, noise, steps)
        predicted = self.denoiser(noisy, steps, self.global_condition(batch))
        loss = torch.nn.functional.mse_loss(predicted,
                                            self.scheduler.training_target(target, noise))
        return loss, {"mse": float(loss.detach())}

    @torch.no_grad()
    def predict_actions(self, batch: Mapping[str, Any],
                        generator: torch.Generator | None = None) -> np.ndarray:
        cond = self.global_condition(batch)
        shape = (cond.shape[0], self.config.horizon, MODEL_ACTION_DIM)
        sample = self.scheduler.sample(lambda x, t: self.denoiser(x, t, cond), shape,
                                       generator=generator, device=self.device)
        return self.decode(sample, batch["obs"])


# --------------------------------------------------------------------------------------------
# make_policy / train, shared by the baseline packages (see policies.baselines.spec)
# --------------------------------------------------------------------------------------------

#: Observation keys read lazily from the HDF5 file (too large to hold every frame in RAM).
#: The cameras the image baselines (ACT, Diffusion Policy) see: the front camera facing the
#: robot and the wrist camera, as LIBERO and robomimic give image policies (agentview +
#: eye-in-hand). The reference (shoulder) camera alone hides the patient behind the arm at
#: most grasps (docs/sim.md), which would handicap them against the entity-point policies,
#: whose points come from these same two views.
IMAGE_KEYS = ("front_rgb", "wrist_rgb")
LAZY_KEYS = frozenset({*RGB_KEYS, "depth", "scene_points"})


def instruction_vocabulary() -> list[str]:
    """Every instruction CoMani can issue (tasks and their subtasks, ID and OOD).

    The embedding of a held-out instruction is not training data (the encoder is frozen), so
    caching all of them lets a trained policy run on OOD tasks and CoMani-Seq steps offline.
    """
    from comani.tasks import all_tasks

    texts = set()
    for task in all_tasks():
        texts.add(task.instruction)
        texts.update(sub.instruction for sub in task.subtasks)
    return sorted(texts)


def build_embeddings(encoder: str, extra: Iterable[str] = ()) -> EmbeddingCache:
    return EmbeddingCache.build(instruction_vocabulary() + list(extra), get_text_encoder(encoder))


def train_baseline(policy: str, model_cls: type[BaselineModel], presets: Mapping[str, Any],
                   data: Any, config: str | BaselineConfig = "small", steps: int | None = None,
                   out_dir: Any = "runs/train", resume: bool = True,
                   variant: str | None = None, init_from: Any = None,
                   time_limit_s: float | None = None, exclude_ood_anywhere: bool = False,
                   **train_overrides: Any) -> Any:
    """Fit normalisation, cache instruction embeddings, run the shared training loop
    (``init_from``: warm-start from a checkpoint, keeping its normaliser and embeddings;
    ``train_overrides``: :class:`TrainConfig` fields such as ``device`` and ``precision``;
    ``time_limit_s`` counts from this call; ``exclude_ood_anywhere``: leave out compositions
    that are OOD in another suite).

    Returns the path of the final checkpoint, which carries everything ``make_policy`` needs.
    """
    import time
    from pathlib import Path

    from policies.common.dataset import WindowDataset
    from policies.common.training import TrainConfig, load_checkpoint, train_loop

    if variant:
        raise CoManiValueError(f"{policy} has no variants (got {variant!r}); ablation variants are "
                               "GraphPoint's")
    deadline = time.monotonic() + time_limit_s if time_limit_s else None
    cfg = pick_config(presets, config, **({"steps": steps} if steps is not None else {}))
    paths = [data] if isinstance(data, str | Path) else list(data)
    keys = set(model_cls.observation_keys)
    dataset = WindowDataset(paths, obs_keys=sorted(keys), future_keys=model_cls.future_keys,
                            n_obs=cfg.n_obs_steps, horizon=cfg.horizon,
                            obs_stride=cfg.obs_stride, split="train",
                            lazy_keys=keys & LAZY_KEYS,
                            exclude_ood_anywhere=exclude_ood_anywhere)
    init = load_checkpoint(init_from, policy=policy) if init_from is not None else None
    if init is not None:
        normalizer = Normalizer.from_state_dict(init["extra"]["normalizer"])
        embeddings = EmbeddingCache.from_state_dict(init["extra"]["embeddings"])
    else:
        normalizer = model_cls.fit_normalizer(dataset)
        embeddings = build_embeddings(cfg.text_encoder, [d.instruction for d in dataset.demos])
    torch.manual_seed(cfg.seed)
    model = model_cls(cfg, normalizer, embeddings)
    # one intra-op thread unless told otherwise: on a shared 2-core machine two threads made
    # steps 3-30x slower (spinning OpenMP workers), on an idle one they gain little here
    train_overrides.setdefault("threads", 1)
    train_cfg = TrainConfig(steps=cfg.steps, batch_size=cfg.batch_size, lr=cfg.lr,
                            weight_decay=cfg.weight_decay, grad_clip=cfg.grad_clip, seed=cfg.seed,
                            warmup_steps=min(500, cfg.steps // 10),
                            save_every=max(1, min(1000, cfg.steps)),
                            time_limit_s=time_limit_s, **train_overrides)
    result = train_loop(model, dataset, train_cfg, out_dir, policy=policy,
                        config=cfg.model_dict(), dataset_hash=dataset.fingerprint(),
                        extra={"normalizer": normalizer.state_dict(),
                               "embeddings": embeddings.state_dict(),
                               "train_summary": dataset.summary()},
                        resume=resume, init_from=init, deadline=deadline,
                        recipe=({"config": config, "steps": presets[config].steps}
                                if isinstance(config, str) else None))
    return result.checkpoint


def load_baseline(policy: str, model_cls: type[BaselineModel], presets: Mapping[str, Any],
                  config_cls: type[BaselineConfig], checkpoint: Any = None,
                  variant: str | None = None, config: str = "small",
                  device: str | None = None, threads: int | None = None,
                  **unknown: Any) -> BaselinePolicy:
    """A :class:`BaselinePolicy` from a checkpoint (file or training directory).

    Without a checkpoint it builds an *untrained* model with identity normalisation, which is
    only good for wiring checks (the evaluator, the server), and says so. ``threads``: torch
    threads (default 1 per process, see policies.common.runtime); ``device``: auto, cpu or
    cuda[:N] (default ``$COMANI_DEVICE``, else cpu).
    """
    import warnings

    from policies.common.runtime import resolve_device, set_inference_threads
    from policies.common.training import load_checkpoint

    set_inference_threads(threads)

    if variant:
        raise CoManiValueError(f"{policy} has no variants (got {variant!r})")
    if unknown:
        raise CoManiValueError(f"{policy} does not take {sorted(unknown)}; its options are config "
                               "(tiny/small/paper, untrained models only), device and threads")
    if checkpoint is None:
        warnings.warn(f"{policy}: no checkpoint given, using an UNTRAINED model (wiring checks "
                      "only); pass checkpoint=PATH for real results", stacklevel=3)
        cfg = pick_config(presets, config)
        normalizer = Normalizer({name: FeatureStats.fit(np.zeros((1, dim)), "identity")
                                 for name, dim in ((STATS_NAME[ABSOLUTE], MODEL_ACTION_DIM),
                                                   (STATS_NAME[DELTA], MODEL_ACTION_DIM),
                                                   ("proprio", PROPRIO_DIM))})
        model_cls.add_identity_stats(normalizer)
        model = model_cls(cfg, normalizer, build_embeddings(cfg.text_encoder))
    else:
        state = load_checkpoint(checkpoint, policy=policy)
        cfg = config_cls.from_dict(state["config"])
        normalizer = Normalizer.from_state_dict(state["extra"]["normalizer"])
        embeddings = EmbeddingCache.from_state_dict(state["extra"]["embeddings"])
        model = model_cls(cfg, normalizer, embeddings)
        model.load_state_dict(state["model"])
    return BaselinePolicy(model.to(resolve_device(device)), model.embeddings, cfg.text_encoder)
