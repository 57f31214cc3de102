"""Resolve ``"package.module:attribute"`` strings: how CoMani names factories that worker
processes (and users, on the command line) import lazily."""

from __future__ import annotations

import importlib
from typing import Any

from comani.errors import CoManiLookupError


def load_target(target: str) -> Any:
    """Import ``module`` and return its ``attribute`` for ``"module:attribute"``."""
    module_name, _, attr = target.partition(":")
    module = importlib.import_module(module_name)
    try:
        return getattr(module, attr)
    except AttributeError:
        raise CoManiLookupError(f"{module_name} has no attribute {attr!r}") from None
