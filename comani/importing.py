"""Resolve ``"package.module:attribute"`` strings: how CoMani names factories that worker
processes (and users, on the command line) import lazily."""

from __future__ import annotations

import importlib
from collections.abc import Callable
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


def target_name(target: Callable[..., Any] | str) -> str:
    """The ``"module:attribute"`` name of a target given either way (what records store, so a
    function passed from Python and the same one named on the command line read alike)."""
    if isinstance(target, str):
        return target
    module = getattr(target, "__module__", None)
    name = getattr(target, "__qualname__", None)
    return f"{module}:{name}" if module and name else repr(target)
