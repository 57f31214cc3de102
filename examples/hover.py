"""Hover above the patient: the smallest complete CoMani policy."""

from collections.abc import Mapping
from typing import Any

import numpy as np

from comani.sim.rotations import quat_to_rotvec
from comani.tasks import Subtask

CHUNK = 8


class HoverPolicy:
    observation_keys = frozenset()  # proprioception only: nothing is rendered for it
    control = "absolute"

    def __init__(self, height: float) -> None:
        self.height = height
        self.patient = ""

    def reset(self, instruction: str, graph: Subtask) -> None:
        self.patient = graph.patient.value  # e.g. "bowl"

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        names = [str(n) for n in obs["object_names"]]
        above = obs["object_poses"][names.index(self.patient), :3] + [0.0, 0.0, self.height]
        positions = np.linspace(obs["eef_pos"], above, CHUNK + 1)[1:]
        orientation = np.tile(quat_to_rotvec(obs["eef_quat"]), (CHUNK, 1))
        gripper = -np.ones((CHUNK, 1))  # open
        return {"actions": np.hstack([positions, orientation, gripper]), "progress": 0.0}


def make_policy(checkpoint: str | None = None, variant: str | None = None,
                height: float = 0.15) -> HoverPolicy:
    return HoverPolicy(float(height))
