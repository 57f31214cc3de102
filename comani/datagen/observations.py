"""``comani dataset add-obs``: render extra observations for demos that were stored without them.

Images and scene point clouds dominate a dataset's size and its generation time, and only the
image / point-cloud baselines need them. Because every demo stores its MuJoCo states, they can be
added afterwards (as robomimic's ``dataset_states_to_obs`` does): restore each state, render,
and write a copy of the dataset with the new ``obs/<key>`` arrays. ``per_task`` keeps the first N
demos of each task, for a small training set on a CPU.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from comani.datagen.hdf5 import OPTIONAL_OBS, Dataset, DatasetWriter, open_dataset
from comani.datagen.verify import dataset_env, demo_task

#: Top-level dataset metadata the writer sets itself.
_WRITER_META = frozenset({"version", "suite", "scene_set_version", "object_names"})


@dataclass
class AddObsReport:
    out: Path
    demos: int
    steps: int
    keys: tuple[str, ...]


def select_demos(dataset: Dataset, per_task: int | None) -> list[str]:
    """Demo names in file order, at most ``per_task`` of each (suite, paper index)."""
    taken: dict[tuple[str, int], int] = {}
    chosen = []
    for name in dataset.names:
        meta = dataset.demo_meta(name)
        key = (str(meta.get("suite")), int(meta.get("paper_index", -1)))
        if per_task is not None and taken.get(key, 0) >= per_task:
            continue
        taken[key] = taken.get(key, 0) + 1
        chosen.append(name)
    return chosen


def render_observations(env: Any, states: np.ndarray, keys: Sequence[str]
                        ) -> dict[str, np.ndarray]:
    """``keys`` observed at every state (restored with ``set_state``, nothing simulated)."""
    frames: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for state in states:
        env.set_state(np.asarray(state, dtype=float))
        obs = env.observe(keys)
        for key in keys:
            frames[key].append(np.asarray(obs[key]))
    return {k: np.stack(v) for k, v in frames.items()}


def add_observations(src: str | Path, out: str | Path, keys: Sequence[str],
                     per_task: int | None = None, image_size: int | None = None,
                     on_demo: Callable[[str], None] | None = None) -> AddObsReport:
    """Copy ``src`` to ``out`` with ``keys`` rendered for every kept demo."""
    keys = tuple(dict.fromkeys(keys))
    unknown = sorted(set(keys) - set(OPTIONAL_OBS))
    if unknown or not keys:
        raise ValueError(f"--obs must name some of {', '.join(OPTIONAL_OBS)} (got {list(keys)})")
    src, out = Path(src), Path(out)
    if src.resolve() == out.resolve():
        raise ValueError(f"--out {out} is the input file; write the copy elsewhere")
    with open_dataset(src) as dataset:
        env_kwargs = dict(dataset.env_args.get("env_kwargs", {}))
        if image_size is not None:
            env_kwargs["image_size"] = int(image_size)
        env = dataset_env(dataset, image_size=int(env_kwargs.get("image_size", 128)))
        env_args = {**dataset.env_args, "env_kwargs": env_kwargs}
        meta = {k: v for k, v in dataset.meta.items() if k not in _WRITER_META}
        meta["obs_added"] = {"keys": list(keys), "from": str(src)}
        valid = set(dataset.mask("valid"))
        names = select_demos(dataset, per_task)
        steps = 0
        writer = DatasetWriter(out, env_args=env_args, suite=str(dataset.meta.get("suite")),
                               scene_set_version=str(dataset.meta.get("scene_set_version")),
                               extra_meta=meta)
        try:
            for name in names:
                demo = dataset.demo(name)
                env.set_subtask(demo_task(demo).subtasks[0])
                demo.obs.update(render_observations(env, demo.states, keys))
                writer.add(demo, valid=name in valid)
                steps += demo.num_samples
                if on_demo is not None:
                    on_demo(name)
        except BaseException:
            writer.abort()
            raise
        finally:
            env.close()
        writer.close()
    return AddObsReport(out=out, demos=len(names), steps=steps, keys=keys)
