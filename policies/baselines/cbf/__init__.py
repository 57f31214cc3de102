"""CbF, Compose by Focus (Qi et al. 2025): focused scene graph, GNN, diffusion, delta actions.

Declared once (see :mod:`policies.baselines.spec`); the network is imported on first use."""

from policies.baselines.spec import BaselineSpec

SPEC = BaselineSpec(
    name="cbf",
    config="policies.baselines.cbf.configuration_cbf:CbFConfig",
    model="policies.baselines.cbf.modeling_cbf:CbFModel",
)
PRESETS = SPEC.presets()
default_checkpoint = SPEC.default_checkpoint
make_policy = SPEC.make_policy
train = SPEC.train
__getattr__ = SPEC.lazy_attributes
__all__ = SPEC.exported_names()
