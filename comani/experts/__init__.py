"""Scripted experts (the ``scripted`` policy): privileged-state solvers for every atomic subtask,
used as the reference upper bound and as MimicGen-style source demonstrations."""

from __future__ import annotations

from typing import Any

from comani.errors import CoManiValueError
from comani.experts.grasps import ENTITY_BOXES
from comani.experts.scripted import ScriptedExpert, Segment


def make_policy(checkpoint: str | None = None, variant: str | None = None,
                **kwargs: Any) -> ScriptedExpert:
    """The policy-registry factory. The expert has no checkpoint or variants; ``chunk_size`` is
    the only option."""
    if checkpoint is not None:
        raise CoManiValueError(
            "the scripted expert takes no checkpoint (it reads privileged state)"
        )
    if variant not in (None, "default"):
        raise CoManiValueError(f"the scripted expert has no variant {variant!r}")
    return ScriptedExpert(**kwargs)


make_policy.observation_keys = ScriptedExpert.observation_keys  # type: ignore[attr-defined]


__all__ = ["ENTITY_BOXES", "ScriptedExpert", "Segment", "make_policy"]
