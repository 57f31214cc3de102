"""Helpers for tests that need a simulator: one cached env per suite for the whole session.

Building a scene costs a few seconds, so every ``@pytest.mark.sim`` test shares these instances
(reset them; do not close them).
"""

from __future__ import annotations

from functools import cache

from comani.sim.env import CoManiEnv


@cache
def shared_env(suite: str = "mod") -> CoManiEnv:
    return CoManiEnv(suite, image_size=128, seed=0)  # its renderers close at exit
