"""Point Policy (Haldar et al. 2025): point tracks in, future gripper keypoints out.

Declared once (see :mod:`policies.baselines.spec`); the network is imported on first use. It
perceives its entity points as tracks (``point_mode = "track"``, comani.protocol): the policy
and its factory say so, for the evaluator, and its trainer refuses data without them.
"""

from typing import Any

from policies.baselines.spec import BaselineSpec

#: The same surface points per entity all episode (comani.sim.perception ``mode="track"``).
POINT_MODE = "track"

SPEC = BaselineSpec(
    name="point_policy",
    config="policies.baselines.point_policy.configuration_point_policy:PointPolicyConfig",
    model="policies.baselines.point_policy.modeling_point_policy:PointPolicyModel",
    trainer="policies.baselines.point_policy.training:train_on_tracks",
)
PRESETS = SPEC.presets()
train = SPEC.train
default_checkpoint = SPEC.default_checkpoint
__getattr__ = SPEC.lazy_attributes
__all__ = SPEC.exported_names()


def make_policy(checkpoint: Any = None, variant: str | None = None, **kwargs: Any) -> Any:
    """The baseline behind the policy protocol, declaring its track-mode points."""
    policy = SPEC.make_policy(checkpoint, variant, **kwargs)
    policy.point_mode = POINT_MODE
    return policy


#: The factory declares it too: a run's identity knows the mode before a worker builds it.
make_policy.point_mode = POINT_MODE  # type: ignore[attr-defined]
