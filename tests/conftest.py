"""Shared test configuration: slow end-to-end tests run only with COMANI_SLOW=1."""

from __future__ import annotations

import os

import pytest

import comani  # noqa: F401  (sets the headless MUJOCO_GL default before MuJoCo loads)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if os.environ.get("COMANI_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow end-to-end test; run with COMANI_SLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
