"""Probe behind a number in the docs (see benchmarks/probes/README.md); run from the repo root.

Where a learned policy's evaluation episode spends its time: cProfile over two CoMani-Mod
episodes (after one warm-up episode that traces and freezes the model), grouped into physics,
the controller, rendering, perception's point sampling and the policy.

    python benchmarks/probes/episode_profile.py [POLICY] [STEPS]
"""
import cProfile
import pstats
import sys
import time

sys.path.insert(0, ".")
from comani.evaluation.rollout import run_episode
from comani.policy_registry import make_policy
from comani.sim.env import make_env
from comani.tasks import PaperIndex, Suite, get_task

name = sys.argv[1] if len(sys.argv) > 1 else "graphpoint"
steps = int(sys.argv[2]) if len(sys.argv) > 2 else 300
policy = make_policy(name)
task = get_task(Suite.MOD, PaperIndex(Suite.MOD, 0))
#: (label, "file:function" patterns whose cumulative times it sums)
GROUPS = [("env.step (physics, controller, bookkeeping)", ("comani/sim/env.py:advance",)),
          ("  mj_step1 + mj_step2", ("mj_step1>", "mj_step2>")),
          ("  controller", ("comani/sim/controller.py:apply",)),
          ("observe at the calls (render + perception)", ("comani/sim/env.py:observe",)),
          ("  mjr_render", ("mjr_render>",)),
          ("  mjr_readPixels", ("mjr_readPixels>",)),
          ("  entity point sampling", ("comani/sim/perception.py:entity_points",)),
          ("policy calls (infer, reset)", ("comani/evaluation/stepwise.py:answer_with",)),
          ("checkers (completion tracker)", ("comani/checkers/completion.py:update",))]
with make_env("mod") as env:
    run_episode(env, policy, task, 0, max_steps=60)  # warm-up: tracing and freezing
    profile = cProfile.Profile()
    start = time.perf_counter()
    profile.enable()
    played = sum(run_episode(env, policy, task, k, max_steps=steps).steps for k in (1, 2))
    profile.disable()
    wall = time.perf_counter() - start
stats = pstats.Stats(profile).stats
print(f"{name}: {played} steps in {wall:.2f} s = {played / wall:.1f} steps/s")
for label, patterns in GROUPS:
    total = sum(cumulative for (path, _, func), (_, _, _, cumulative, _) in stats.items()
                if any(pattern in f"{path}:{func}" for pattern in patterns))
    print(f"{label:46s} {total:6.2f} s {100 * total / wall:5.1f}% "
          f"{1e3 * total / played:6.2f} ms/step")
