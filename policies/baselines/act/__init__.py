"""ACT (Zhao et al.): image + proprio CVAE transformer over action chunks.

Declared once (see :mod:`policies.baselines.spec`); the network is imported on first use."""

from policies.baselines.spec import BaselineSpec

SPEC = BaselineSpec(
    name="act",
    config="policies.baselines.act.configuration_act:ACTConfig",
    model="policies.baselines.act.modeling_act:ACTModel",
)
PRESETS = SPEC.presets()
default_checkpoint = SPEC.default_checkpoint
make_policy = SPEC.make_policy
train = SPEC.train
__getattr__ = SPEC.lazy_attributes
__all__ = SPEC.exported_names()
