"""The CoMani simulation: one robosuite/MuJoCo scene per suite, matched initial states, a lean
20 Hz control step, headless rendering and oracle perception.

``from comani.sim import make_env, CoManiEnv`` is the entry point (see docs/sim.md). The heavy
imports (mujoco, robosuite) happen on first use, so ``comani.sim.state`` and
``comani.sim.gripper_keypoints`` stay importable without a simulator.
"""

from __future__ import annotations

from typing import Any

__all__ = ["CoManiEnv", "make_env"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from comani.sim import env

        return getattr(env, name)
    raise AttributeError(f"module 'comani.sim' has no attribute {name!r}")
