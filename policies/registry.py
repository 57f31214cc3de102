"""Re-export of :mod:`comani.policy_registry`, where the registry now lives (the benchmark
owns it; method packages register into it). Kept so that ``from policies.registry import
make_policy`` and friends in user code keep working."""

from comani.policy_registry import (
    DEFAULT_CHECKPOINTS,
    ENTRY_POINT_GROUPS,
    POLICIES,
    TRAINERS,
    UNTRAINED_POLICIES,
    UnknownPolicyError,
    default_checkpoint,
    get_trainer,
    make_policy,
    parse_policy_args,
    policy_names,
    read_entry_points,
    register_policy,
    resolve,
    trainer_names,
)

__all__ = ["DEFAULT_CHECKPOINTS", "ENTRY_POINT_GROUPS", "POLICIES", "TRAINERS",
           "UNTRAINED_POLICIES", "UnknownPolicyError", "default_checkpoint", "get_trainer",
           "make_policy", "parse_policy_args", "policy_names", "read_entry_points",
           "register_policy", "resolve", "trainer_names"]
