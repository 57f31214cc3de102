"""Hover above the patient: the smallest complete CoMani policy."""

from collections.abc import Mapping
from typing import Any

import numpy as np

from comani.sim.rotations import quat_to_rotvec
from comani.tasks import Subtask

CHUNK = 8


class HoverPolicy:
    # what it perceives (rendered for it at each call); the simulator's object poses would
    # have to be declared, and its runs would then be marked privileged
    observation_keys = frozenset({"patient_points", "cam_extrinsics"})
    control = "absolute"

    def __init__(self, height: float) -> None:
        self.height = height

    def reset(self, instruction: str, graph: Subtask) -> None:
        pass  # nothing to forget; patient_points are on the patient this graph names

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        to_world = np.asarray(obs["cam_extrinsics"])  # camera-to-world
        seen = np.asarray(obs["patient_points"]) @ to_world[:3, :3].T + to_world[:3, 3]
        above = seen.mean(axis=0) + np.array([0.0, 0.0, self.height])
        positions = np.linspace(obs["eef_pos"], above, CHUNK + 1)[1:]
        orientation = np.tile(quat_to_rotvec(obs["eef_quat"]), (CHUNK, 1))
        gripper = -np.ones((CHUNK, 1))  # open
        return {"actions": np.hstack([positions, orientation, gripper]), "progress": 0.0}


def make_policy(checkpoint: str | None = None, variant: str | None = None,
                height: float = 0.15) -> HoverPolicy:
    return HoverPolicy(float(height))
