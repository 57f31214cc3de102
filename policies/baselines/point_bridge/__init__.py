"""Point Bridge (Haldar et al. 2026): task-relevant object and robot points, transformer.

Declared once (see :mod:`policies.baselines.spec`); the network is imported on first use."""

from policies.baselines.spec import BaselineSpec

SPEC = BaselineSpec(
    name="point_bridge",
    config="policies.baselines.point_bridge.configuration_point_bridge:PointBridgeConfig",
    model="policies.baselines.point_bridge.modeling_point_bridge:PointBridgeModel",
)
PRESETS = SPEC.presets()
default_checkpoint = SPEC.default_checkpoint
make_policy = SPEC.make_policy
train = SPEC.train
__getattr__ = SPEC.lazy_attributes
__all__ = SPEC.exported_names()
