"""Probe behind a number in the docs (see benchmarks/probes/README.md); run from the repo root.

One closed-loop episode of a policy: the TCP at each call, the first and last target of the
chunk it returned, and where the patient and target are, to see where it heads.

    python benchmarks/probes/trace.py POLICY CHECKPOINT [PAPER_INDEX] [INIT]
"""
import sys

import numpy as np

sys.path.insert(0, ".")
from comani.evaluation.rollout import run_episode
from comani.policy_registry import make_policy
from comani.sim.env import make_env
from comani.tasks import PaperIndex, Suite, get_task

name, checkpoint = sys.argv[1], sys.argv[2]
index = int(sys.argv[3]) if len(sys.argv) > 3 else 0
init = int(sys.argv[4]) if len(sys.argv) > 4 else 0
policy = make_policy(name, checkpoint=checkpoint)
task = get_task(Suite.MOD, PaperIndex(Suite.MOD, index))
calls = []
infer = policy.infer


def traced(obs):
    out = infer(obs)
    calls.append((np.array(obs["eef_pos"]), np.asarray(out["actions"])[:, :3]))
    return out


policy.infer = traced
with make_env("mod") as env:
    env.reset(task, init)
    start = env.world_state()
    subtask = task.subtasks[0]
    print(f"{task.instruction} (Mod {index}, init {init}): patient {subtask.patient.value} at "
          f"{np.round(start.poses[subtask.patient].pos, 3)}, target {subtask.target.value} at "
          f"{np.round(start.poses[subtask.target].pos, 3)}")
    result = run_episode(env, policy, task, init, max_steps=200)
print(f"{result.steps} steps, success {result.success}")
for i, (tcp, targets) in enumerate(calls):
    print(f"call {i:2d} (step {10 * i:3d}): tcp {np.round(tcp, 3)}  chunk first "
          f"{np.round(targets[0], 3)} last {np.round(targets[-1], 3)}")
