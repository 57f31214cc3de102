"""Train GraphPoint on CoMani HDF5 data with the shared loop (policies.common.training).

``train(data, config="small", variant="no_rpc")`` builds the named config with the ablation
applied, fits the normaliser on the training windows, embeds the closed language vocabulary
once (the checkpoint carries both, so inference needs neither the data nor the text encoder),
and optimises; re-running the same command resumes from the latest checkpoint. ``data`` may be
HDF5 datasets or training packs (``comani dataset pack``); a pack's precomputed embeddings are
used, so a machine without the text encoder (or the simulator) can train.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import default_collate

from comani.errors import CoManiValueError
from comani.tasks import all_tasks
from policies.common.dataset import WindowDataset
from policies.common.language import EmbeddingCache, get_text_encoder
from policies.common.normalization import Normalizer
from policies.common.training import TrainConfig, load_checkpoint, resume_checkpoint, train_loop
from policies.graphpoint.configuration_graphpoint import PRESETS, GraphPointConfig, get_config
from policies.graphpoint.modeling_graphpoint import OBS_KEYS, GraphPointModel

POLICY_NAME = "graphpoint"
FUTURE_KEYS = ("actions", "actor_points")
START_KEYS = ("actor_points", "patient_points", "target_points")
TRAIN_SEED = 0
#: Windows sampled to fit the normaliser (enough for stable statistics, quick to collect).
NORMALIZER_SAMPLES = 1024


def registry_vocabulary() -> list[str]:
    """Every action word, modifier word and subtask instruction of the three suites, so one
    cache serves Mod, Act and Seq (whose subtasks reuse Mod instructions)."""
    words = set()
    for task in all_tasks():
        for subtask in task.subtasks:
            words.update((subtask.action.value, subtask.modifier.value, subtask.instruction))
    return sorted(words)


def build_language_cache(config: GraphPointConfig, extra_words: Sequence[str] = (),
                         precomputed: Mapping[str, Mapping[str, np.ndarray]] | None = None
                         ) -> EmbeddingCache:
    """Embed the vocabulary once with the frozen encoder (none for ``no_language``).

    ``precomputed`` (encoder name -> text -> vector, from a training pack) is used instead of
    the encoder when it covers the whole vocabulary for ``config.text_encoder``.
    """
    if config.language == "none":
        return EmbeddingCache({}, "none")
    words = sorted({*registry_vocabulary(), *extra_words})
    table = (precomputed or {}).get(config.text_encoder, {})
    if table and all(w in table for w in words):
        vectors = {w: np.asarray(table[w], np.float32) for w in words}
        dims = {v.shape[-1] for v in vectors.values()}
        if dims != {config.lang_dim}:
            raise CoManiValueError(
                f"the pack's {config.text_encoder} embeddings are {sorted(dims)}-d "
                f"but the config expects lang_dim={config.lang_dim}"
            )
        return EmbeddingCache(vectors, config.text_encoder)
    encoder = get_text_encoder(config.text_encoder)
    if encoder.dim != config.lang_dim:
        raise CoManiValueError(f"text encoder {encoder.name} gives {encoder.dim}-d vectors but the "
                               f"config expects lang_dim={config.lang_dim}")
    return EmbeddingCache.build(words, encoder)


def fit_normalizer(model: GraphPointModel, dataset: WindowDataset, seed: int = 0) -> Normalizer:
    """Point statistics (one isotropic scale, so geometry keeps its shape) and per-dimension
    statistics of the trajectory target, from a fixed random subset of training windows."""
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(dataset), size=min(NORMALIZER_SAMPLES, len(dataset)), replace=False)
    batch = default_collate([dataset[int(i)] for i in picks])
    with torch.no_grad():
        geo = model.geometry(batch["obs"], batch["future"])
    has_target = torch.as_tensor(batch["task"]["has_target"]).bool()
    points = [geo["actor"].reshape(-1, 3), geo["patient"].reshape(-1, 3),
              geo["target"][has_target].reshape(-1, 3)]
    normalizer = Normalizer()
    normalizer.fit("points", torch.cat(points).numpy(), mode="scale")
    normalizer.fit("target", geo["target_traj"].reshape(-1, model.config.target_dim).numpy(),
                   mode="meanstd")
    return normalizer


def make_dataset(data: str | Path | Sequence[str | Path], config: GraphPointConfig,
                 **kwargs: Any) -> WindowDataset:
    return WindowDataset(data, obs_keys=OBS_KEYS, future_keys=FUTURE_KEYS, start_keys=START_KEYS,
                         n_obs=config.n_obs_steps, horizon=config.horizon,
                         obs_stride=config.obs_stride, **kwargs)


def default_out_dir(config: GraphPointConfig) -> Path:
    return Path("runs") / "-".join(filter(None, [POLICY_NAME, config.name, config.variant]))


def train(data: str | Path | Sequence[str | Path], config: str | GraphPointConfig = "small",
          steps: int | None = None, out_dir: str | Path | None = None, resume: bool = True,
          variant: str | None = None, init_from: str | Path | None = None,
          device: str = "cpu", precision: str = "float32", time_limit_s: float | None = None,
          num_workers: int = 0, exclude_ood_anywhere: bool = False,
          config_fields: Mapping[str, Any] | None = None, **overrides: Any) -> Path:
    """Train (or resume) GraphPoint; returns the final checkpoint path.

    ``init_from`` warm-starts from another run's checkpoint of the same config (continuing
    training, or fine-tuning on more data) with its normaliser and embeddings, so the weights
    see inputs scaled as they were trained on. ``overrides`` set config fields
    (``batch_size=8``, ``text_encoder="fake"``, ...), as do ``config_fields`` (``comani train
    --set``). ``device``, ``precision``,
    ``time_limit_s`` (counted from this call, data loading included) and ``num_workers`` (data
    loader processes: a GPU outruns one) go to the loop's :class:`TrainConfig`.
    ``exclude_ood_anywhere`` leaves out demos of compositions that are OOD in another suite
    (:class:`~policies.common.dataset.WindowDataset`).
    """
    deadline = time.monotonic() + time_limit_s if time_limit_s else None
    cfg = get_config(config, variant, **{**overrides, **(config_fields or {})})
    torch.manual_seed(TRAIN_SEED)  # reproducible initial weights and point subsets
    out_dir = Path(out_dir) if out_dir is not None else default_out_dir(cfg)
    dataset = make_dataset(data, cfg, exclude_ood_anywhere=exclude_ood_anywhere)
    previous = resume_checkpoint(out_dir, POLICY_NAME) if resume else None
    init = load_checkpoint(init_from, policy=POLICY_NAME) if init_from is not None else None
    stats_from = previous if previous is not None else init
    if stats_from is not None:  # the run's (or the warm start's) statistics and embeddings
        extra = stats_from["extra"]
        language = EmbeddingCache.from_state_dict(extra["language"])
        model = GraphPointModel(cfg, language, Normalizer.from_state_dict(extra["normalizer"]))
    else:
        model = GraphPointModel(cfg, build_language_cache(cfg, dataset.vocabulary(),
                                                          dataset.language_tables))
        model.normalizer = fit_normalizer(model, dataset)
    train_config = TrainConfig(steps=cfg.steps if steps is None else steps,
                               batch_size=cfg.batch_size, lr=cfg.lr,
                               warmup_steps=cfg.warmup_steps, save_every=cfg.save_every,
                               threads=cfg.threads, seed=TRAIN_SEED, device=device,
                               precision=precision, time_limit_s=time_limit_s,
                               num_workers=num_workers)
    result = train_loop(
        model, dataset, train_config, out_dir, policy=POLICY_NAME, config=cfg.to_dict(),
        dataset_hash=dataset.fingerprint(), resume=resume, init_from=init, deadline=deadline,
        recipe=({"config": config, "steps": PRESETS[config].steps} if isinstance(config, str)
                else None),
        extra={"normalizer": model.normalizer.state_dict(),
               "language": model.language.state_dict(), "dataset": dataset.summary()},
    )
    return result.checkpoint
