"""Probe behind a number in the docs (see benchmarks/probes/README.md); run from the repo root.

Closed-loop grasp error at the close (issue 15, item 6): a policy and the scripted expert play
the same CoMani-Mod episodes (same task, initial state, seed); at each one's first gripper close
command the TCP's offset from the patient is read from the simulator, and the policy's offset
is compared with the expert's on the same episode (height: |dz| and the signed mean; horizontal:
distance), over all episodes, by outcome, and by patient and outcome.

    python benchmarks/probes/grasp_close.py POLICY CHECKPOINT [INITS_PER_TASK]
"""
import sys
from contextlib import ExitStack

import numpy as np

sys.path.insert(0, ".")
sys.path.insert(0, "benchmarks")
from closed_loop_following import first_close, player_env

from comani.policy_registry import make_policy
from comani.provenance import training_perception
from comani.tasks import Suite, Task, suite_tasks


def offset_at_first_close(env, policy, task: Task, init: int, perception: str | None = None
                          ) -> tuple[np.ndarray | None, bool]:
    """TCP minus patient position at the step whose command first closes the gripper (None:
    it never closed), and whether the episode succeeded."""
    close = first_close(env, policy, task, init, perception=perception)
    return (None if close.tcp is None else close.tcp - close.patient_at_close), close.success


def main() -> None:
    name, checkpoint = sys.argv[1], sys.argv[2]
    inits = int(sys.argv[3]) if len(sys.argv) > 3 else 2
    players = {"expert": make_policy("scripted"), name: make_policy(name, checkpoint=checkpoint)}
    seen_as = {"expert": None, name: training_perception(checkpoint)}  # as comani evaluate
    rows = []
    with ExitStack() as stack:  # one env each: a delta-action policy needs its own
        envs = {who: stack.enter_context(player_env(p)) for who, p in players.items()}
        for task in suite_tasks(Suite.MOD):
            for init in range(inits):
                found = {who: offset_at_first_close(envs[who], player, task, init, seen_as[who])
                         for who, player in players.items()}
                rows.append((task, init, found))
                (e, _), (o, ok) = found["expert"], found[name]
                said = "never closed" if o is None else (
                    f"dz {1e3 * (o[2] - e[2]):+6.1f} mm, horizontal "
                    f"{1e3 * np.linalg.norm(o[:2] - e[:2]):5.1f} mm")
                print(f"Mod {task.paper_index.value:2d} init {init}: {name} {said} "
                      f"(success {ok}); expert dz {1e3 * e[2]:+.1f} mm above the patient's origin",
                      flush=True)
    closed = [f for _, _, f in rows if f[name][0] is not None]
    print(f"{name}: closed in {len(closed)} of {len(rows)} episodes; against the expert on the "
          "same episode:")
    patients = sorted({task.subtasks[0].patient.value for task, _, _ in rows})
    by_patient = [(f"{patient} {outcome}", [
        f for task, _, f in rows if f[name][0] is not None
        and task.subtasks[0].patient.value == patient and f[name][1] == won])
        for patient in patients for outcome, won in (("succeeded", True), ("failed", False))]
    for label, group in [("all", closed), ("succeeded", [f for f in closed if f[name][1]]),
                         ("failed", [f for f in closed if not f[name][1]]), *by_patient]:
        if not group:
            continue
        e, o = (np.array([f[who][0] for f in group]) for who in ("expert", name))
        dz, dxy = (o[:, 2] - e[:, 2]) * 1e3, np.linalg.norm(o[:, :2] - e[:, :2], axis=1) * 1e3
        print(f"  {label:22s} ({len(group):2d}): height |dz| median {np.median(abs(dz)):5.1f} mm "
              f"(mean dz {dz.mean():+5.1f}), horizontal median {np.median(dxy):5.1f} mm "
              f"(mean {dxy.mean():5.1f})")


if __name__ == "__main__":
    main()
