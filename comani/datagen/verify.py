"""``comani dataset verify``: replay stored demos from their initial state and judge them.

A demo is only worth training on if its actions really produce the instructed behaviour from its
stored initial state. The replay restores ``states[0]`` on freshly reset MuJoCo data (as the
generator started from), executes the stored actions, and runs the ACSR checker; it also reports
how far the objects drifted from the stored ``object_poses`` (0 for an exact replay).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from comani.datagen.hdf5 import Dataset, Demo
from comani.tasks import PaperIndex, Suite, Task, get_task


@dataclass
class ReplayResult:
    success: bool
    reason: str
    #: largest object position difference from the stored object_poses (m)
    drift: float


def demo_task(demo: Demo) -> Task:
    meta = demo.meta
    suite = Suite.parse(meta["suite"])
    return get_task(suite, PaperIndex(suite, int(meta["paper_index"])))


def dataset_env(dataset: Dataset, **overrides: Any) -> Any:
    """A CoMani env built from the dataset's ``env_args`` (the scene its states fit)."""
    from comani.sim.env import make_env

    kwargs = dataset.env_args.get("env_kwargs", {})
    suite = kwargs.get("suite") or dataset.meta.get("suite", "mod")
    if suite == Suite.SEQ.value:
        suite = Suite.MOD.value
    settings = {"control": kwargs.get("control", "absolute"),
                "image_size": int(kwargs.get("image_size", 128)), **overrides}
    return make_env(suite, **settings)


class ReplayChecker:
    """Owns one env; replays demos of the suite it was built for."""

    def __init__(self, env: Any) -> None:
        self.env = env

    @classmethod
    def for_dataset(cls, dataset: Dataset) -> ReplayChecker:
        return cls(dataset_env(dataset))

    def replay(self, demo: Demo) -> ReplayResult:
        import mujoco

        from comani.checkers import judge

        task = demo_task(demo)
        (subtask,) = task.subtasks
        env = self.env
        env.set_subtask(subtask)
        env.set_observation_keys(())
        mujoco.mj_resetData(env.model, env.data)
        try:
            env.set_state(np.asarray(demo.states[0], dtype=float))
        except ValueError as exc:
            return ReplayResult(False, f"state does not fit this model ({exc}); the dataset was "
                                       "made with another scene version", float("nan"))
        trajectory = [env.world_state()]
        for action in demo.actions:
            _, info = env.step(np.asarray(action, dtype=np.float64))
            trajectory.append(info["world"])
        verdict = judge(subtask, trajectory, env.geometry)
        drift = _drift(trajectory, demo)
        return ReplayResult(verdict.success, verdict.reason, drift)

    def close(self) -> None:
        self.env.close()


def _drift(trajectory: list, demo: Demo) -> float:
    """Largest object position deviation between the replay and the stored observations."""
    if "object_poses" not in demo.obs:
        return float("nan")
    from comani.datagen.hdf5 import OBJECT_NAMES
    from comani.tasks import Entity

    stored = np.asarray(demo.obs["object_poses"])[:, :, :3]
    replayed = np.array([[w.poses[Entity(n)].pos for n in OBJECT_NAMES]
                         for w in trajectory[: len(stored)]])
    return float(np.max(np.abs(replayed - stored))) if len(replayed) else 0.0
