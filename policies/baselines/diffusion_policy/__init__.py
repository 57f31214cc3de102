"""Diffusion Policy (Chi et al.): image + proprio history, DDPM over action chunks.

Declared once (see :mod:`policies.baselines.spec`); the network is imported on first use."""

from policies.baselines.spec import BaselineSpec

SPEC = BaselineSpec(
    name="diffusion_policy",
    config=("policies.baselines.diffusion_policy.configuration_diffusion_policy"
            ":DiffusionPolicyConfig"),
    model="policies.baselines.diffusion_policy.modeling_diffusion_policy:DiffusionPolicyModel",
)
PRESETS = SPEC.presets()
default_checkpoint = SPEC.default_checkpoint
make_policy = SPEC.make_policy
train = SPEC.train
__getattr__ = SPEC.lazy_attributes
__all__ = SPEC.exported_names()
