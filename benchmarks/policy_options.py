"""The ``--policy`` / ``--checkpoint`` / ``--policy-arg`` options that the model-checking
benchmarks (open_loop.py, closed_loop_following.py) share, and the policy they name."""

from __future__ import annotations

import argparse
from typing import Any


def add_policy_options(parser: argparse.ArgumentParser) -> None:
    """Add the options :func:`policy_from_options` reads."""
    parser.add_argument("--policy", default="graphpoint")
    parser.add_argument("--checkpoint", default=None,
                        help="default: the policy's own (GraphPoint: the shipped checkpoint)")
    parser.add_argument("--policy-arg", action="append", default=[],
                        help="KEY=VALUE for the policy factory, as in comani evaluate")


def policy_from_options(args: argparse.Namespace) -> tuple[Any, str | None]:
    """The policy the options name, built as ``comani evaluate`` builds it, and the checkpoint
    it loaded (the policy's default when ``--checkpoint`` is not given)."""
    from policies.registry import default_checkpoint, make_policy, parse_policy_args

    kwargs = parse_policy_args(args.policy_arg)
    if args.checkpoint:
        kwargs["checkpoint"] = args.checkpoint
    policy = make_policy(args.policy, **kwargs)
    return policy, args.checkpoint or default_checkpoint(args.policy, **kwargs)
