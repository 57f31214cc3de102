"""What the four baselines share: configs, the action/proprio encodings, the protocol adapter.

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
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, TypeVar

import numpy as np
import torch

from comani.protocol import ACTION_DIM
from comani.sim.rotations import matrix_to_rotvec
from comani.tasks.registry import Subtask
from policies.common.keypoints import rotvec_to_matrix
from policies.common.language import EmbeddingCache, get_text_encoder
from policies.common.normalization import FeatureStats, Normalizer

#: Model-space action: position (3) + rotation 6-D (6) + gripper (1).
MODEL_ACTION_DIM = 10
#: Proprio vector: TCP position (3) + TCP rotation 6-D (6) + fingertip opening (1).
PROPRIO_DIM = 10
PROPRIO_KEYS = ("eef_pos", "eef_quat", "gripper_opening")


#: Config fields that are optimisation settings (they go to the shared TrainConfig).
OPTIMISATION_FIELDS = frozenset({"batch_size", "steps", "lr", "weight_decay", "grad_clip", "seed"})


@dataclass
class BaselineConfig:
    """Fields every baseline has; each policy subclasses it with its architecture fields."""

    n_obs_steps: int = 2
    #: Frames between the observations a model sees. The evaluator calls ``infer`` once per
    #: executed chunk (by default all 10 actions), so consecutive calls are 10 steps apart and
    #: training windows are cut with the same spacing; keep it equal to ``execute_steps``.
    obs_stride: int = 10
    horizon: int = 10
    batch_size: int = 16
    steps: int = 1000
    lr: float = 1e-4
    weight_decay: float = 1e-6
    grad_clip: float = 1.0
    text_encoder: str = "minilm"
    language_dim: int = 384
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def model_dict(self) -> dict[str, Any]:
        """What defines the network (checkpoints are checked against it); optimisation fields
        are left out so ``--steps`` can change on resume."""
        return {k: v for k, v in asdict(self).items() if k not in OPTIMISATION_FIELDS}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> BaselineConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields {sorted(unknown)}; "
                             f"known: {sorted(known)}")
        # JSON turns tuples (layer widths) into lists
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


ConfigT = TypeVar("ConfigT", bound=BaselineConfig)


def pick_config(presets: Mapping[str, ConfigT], name: str | ConfigT,
                **overrides: Any) -> ConfigT:
    """A named preset (``tiny``/``small``/``paper``) or a config object, with overrides."""
    if not isinstance(name, str):
        return replace(name, **overrides)
    try:
        return replace(presets[name], **overrides)
    except KeyError:
        raise ValueError(f"unknown config {name!r}; choose one of: {', '.join(presets)}") from None


# --------------------------------------------------------------------------------------------
# Rotations (torch, batched) and the action / proprio encodings
# --------------------------------------------------------------------------------------------


def quat_wxyz_to_matrix(quat: torch.Tensor) -> torch.Tensor:
    q = quat / quat.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    w, x, y, z = q.unbind(-1)
    rows = [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]
    return torch.stack(rows, dim=-1).view(*quat.shape[:-1], 3, 3)


def matrix_to_rot6d(matrix: torch.Tensor) -> torch.Tensor:
    """First two columns, (..., 3, 3) -> (..., 6)."""
    return matrix[..., :, :2].transpose(-1, -2).reshape(*matrix.shape[:-2], 6)


def rot6d_to_matrix(rot6d: torch.Tensor) -> torch.Tensor:
    """Gram-Schmidt back to a proper rotation (any 6-vector maps to one)."""
    a, b = rot6d[..., :3], rot6d[..., 3:]
    c1 = torch.nn.functional.normalize(a, dim=-1)
    c2 = torch.nn.functional.normalize(b - (c1 * b).sum(-1, keepdim=True) * c1, dim=-1)
    c3 = torch.cross(c1, c2, dim=-1)
    return torch.stack([c1, c2, c3], dim=-1)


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
    for name, values in (("model_actions", actions), ("proprio", proprio)):
        normalizer.fit(name, values.numpy(), mode="minmax")
        stats = normalizer.stats[name]
        stats.offset[3:9], stats.spread[3:9] = 0.0, 1.0
    return normalizer


class BaselineModel(torch.nn.Module):
    """Base of the four baseline networks: owns the config, normaliser and instruction cache.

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

    def target_actions(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """(B, H, 10) normalised model-space actions of the future window."""
        actions = batch["future"]["actions"][:, : self.config.horizon].float().to(self.device)
        return self.normalizer.normalize("model_actions", encode_actions(actions))

    def decode(self, normalized: torch.Tensor) -> np.ndarray:
        """(B, H, 10) normalised model actions -> (B, H, 7) executable numpy."""
        return decode_actions(self.normalizer.unnormalize("model_actions", normalized))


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
    """DP and DP3 differ only in how they encode observations (``global_condition``); the
    ε-prediction loss and DDIM sampling over the normalised action chunk are shared here."""

    def build_denoiser(self, cond_dim: int) -> None:
        from policies.common.diffusion import ConditionalUnet1D, NoiseScheduler

        cfg = self.config
        self.denoiser = ConditionalUnet1D(MODEL_ACTION_DIM, cond_dim, cfg.down_dims)
        self.scheduler = NoiseScheduler(cfg.num_train_timesteps, cfg.num_inference_steps)

    def global_condition(self, batch: Mapping[str, Any]) -> torch.Tensor:
        raise NotImplementedError

    def compute_loss(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        target = self.target_actions(batch)
        noise = torch.randn_like(target)
        steps = self.scheduler.sample_timesteps(target.shape[0], device=self.device)
        noisy = self.scheduler.add_noise(target, noise, steps)
        predicted = self.denoiser(noisy, steps, self.global_condition(batch))
        loss = torch.nn.functional.mse_loss(predicted, noise)
        return loss, {"mse": float(loss.detach())}

    @torch.no_grad()
    def predict_actions(self, batch: Mapping[str, Any],
                        generator: torch.Generator | None = None) -> np.ndarray:
        cond = self.global_condition(batch)
        shape = (cond.shape[0], self.config.horizon, MODEL_ACTION_DIM)
        sample = self.scheduler.sample(lambda x, t: self.denoiser(x, t, cond), shape,
                                       generator=generator, device=self.device)
        return self.decode(sample)


# --------------------------------------------------------------------------------------------
# make_policy / train, shared by the four packages
# --------------------------------------------------------------------------------------------

#: Observation keys read lazily from the HDF5 file (too large to hold every frame in RAM).
LAZY_KEYS = frozenset({"rgb", "depth", "scene_points"})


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
                   **train_overrides: Any) -> Any:
    """Fit normalisation, cache instruction embeddings, run the shared training loop
    (``init_from``: warm-start from a checkpoint, keeping its normaliser and embeddings).

    Returns the path of the final checkpoint, which carries everything ``make_policy`` needs.
    """
    from pathlib import Path

    from policies.common.dataset import WindowDataset
    from policies.common.training import TrainConfig, load_checkpoint, train_loop

    if variant:
        raise ValueError(f"{policy} has no variants (got {variant!r}); ablation variants are "
                         "GraphPoint's")
    cfg = pick_config(presets, config, **({"steps": steps} if steps else {}))
    paths = [data] if isinstance(data, str | Path) else list(data)
    keys = set(model_cls.observation_keys)
    dataset = WindowDataset(paths, obs_keys=sorted(keys), future_keys=model_cls.future_keys,
                            n_obs=cfg.n_obs_steps, horizon=cfg.horizon,
                            obs_stride=cfg.obs_stride, split="train",
                            lazy_keys=keys & LAZY_KEYS)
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
                            save_every=max(1, min(1000, cfg.steps)), **train_overrides)
    result = train_loop(model, dataset, train_cfg, out_dir, policy=policy,
                        config=cfg.model_dict(), dataset_hash=dataset.fingerprint(),
                        extra={"normalizer": normalizer.state_dict(),
                               "embeddings": embeddings.state_dict(),
                               "train_summary": dataset.summary()},
                        resume=resume, init_from=init)
    return result.checkpoint


def load_baseline(policy: str, model_cls: type[BaselineModel], presets: Mapping[str, Any],
                  config_cls: type[BaselineConfig], checkpoint: Any = None,
                  variant: str | None = None, config: str = "small",
                  device: str = "cpu", threads: int | None = None,
                  **unknown: Any) -> BaselinePolicy:
    """A :class:`BaselinePolicy` from a checkpoint (file or training directory).

    Without a checkpoint it builds an *untrained* model with identity normalisation, which is
    only good for wiring checks (the evaluator, the server), and says so. ``threads``: torch
    threads (default 1 per process, see policies.common.runtime).
    """
    import warnings

    from policies.common.runtime import set_inference_threads
    from policies.common.training import load_checkpoint

    set_inference_threads(threads)

    if variant:
        raise ValueError(f"{policy} has no variants (got {variant!r})")
    if unknown:
        raise ValueError(f"{policy} does not take {sorted(unknown)}; its options are config "
                         "(tiny/small/paper, untrained models only), device and threads")
    if checkpoint is None:
        warnings.warn(f"{policy}: no checkpoint given, using an UNTRAINED model (wiring checks "
                      "only); pass checkpoint=PATH for real results", stacklevel=3)
        cfg = pick_config(presets, config)
        normalizer = Normalizer({name: FeatureStats.fit(np.zeros((1, dim)), "identity")
                                 for name, dim in (("model_actions", MODEL_ACTION_DIM),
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
    return BaselinePolicy(model.to(device), model.embeddings, cfg.text_encoder)
