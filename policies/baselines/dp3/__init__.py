"""DP3 (Ze et al.): scene point cloud + proprio, DDPM over (delta) action chunks.

Declared once (see :mod:`policies.baselines.spec`); the network is imported on first use."""

from policies.baselines.spec import BaselineSpec

SPEC = BaselineSpec(
    name="dp3",
    config="policies.baselines.dp3.configuration_dp3:DP3Config",
    model="policies.baselines.dp3.modeling_dp3:DP3Model",
)
PRESETS = SPEC.presets()
default_checkpoint = SPEC.default_checkpoint
make_policy = SPEC.make_policy
train = SPEC.train
__getattr__ = SPEC.lazy_attributes
__all__ = SPEC.exported_names()
