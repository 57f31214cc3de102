"""Recording source demonstrations with the scripted experts (``comani.experts``).

MimicGen needs a handful of source demos per task, annotated with where each object-centric
segment ends. The experts plan in phases (reach, grasp, carry, release ...), so when they report
their phase boundaries and reference objects we use those; otherwise the boundaries are detected
from the executed actions (grasp and release) by :func:`comani.datagen.mimicgen.detect_boundaries`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from comani.datagen.mimicgen import Segment, reference_entity, segment_frame
from comani.protocol import STATE_KEYS, validate_output
from comani.sim.state import WorldState
from comani.tasks import Subtask, Task

#: Longest expert episode recorded (steps); the atomic evaluation budget is 300.
EXPERT_STEP_BUDGET = 400


@dataclass
class ExpertEpisode:
    success: bool
    actions: np.ndarray  # (T, 7) executed
    states: list[np.ndarray]  # (T+1) MuJoCo states, states[t] before action t
    trajectory: list[WorldState]  # (T+1) world states, trajectory[t] before action t
    segments: list[Segment] | None  # from the expert's own phases, when it reports them
    reason: str


def expert_segments(policy: Any, subtask: Subtask, length: int) -> list[Segment] | None:
    """MimicGen segments from the expert's phase log (``policy.segments``), if it keeps one.

    The expert logs fine phases (approach, descend, grasp, lift, carry, ...), each with the
    object it moves relative to; consecutive phases relative to the same object form one
    MimicGen segment, so the cuts fall exactly at the subtask-termination signals (the grasp
    is done, the release is done). Frames follow :func:`segment_frame`.
    """
    phases = getattr(policy, "segments", None)
    if not phases:
        return None
    merged: list[list[Any]] = []  # [reference, start, end, placing start or None]
    for phase in phases:
        reference = reference_entity(getattr(phase, "relative_to", None))
        start, end = int(phase.start), min(int(phase.end), length)
        if start >= length or end <= start:
            continue
        if merged and merged[-1][0] == reference:
            merged[-1][2] = end
        else:
            merged.append([reference, start, end, None])
        if getattr(phase, "name", "") in PLACING_PHASES and merged[-1][3] is None:
            merged[-1][3] = start
    if not merged or merged[0][1] != 0 or merged[-1][2] != length:
        return None
    patient = merged[0][0]
    segments = []
    for ref, a, b, placing in merged:
        # moving towards the target is a transit, blended from the patient's displacement
        # until the placing phases begin (lower, release: those are exact to the target)
        transit = ref != patient and subtask.target is not None
        blend = ((placing if placing is not None else b) - a) if transit else 0
        segments.append(Segment(a, b, ref, segment_frame(subtask, ref),
                                patient if blend > 0 else None, max(blend, 0)))
    return segments


#: Expert phases that place the patient relative to the target (no blending from there on).
PLACING_PHASES = frozenset({"lower", "release", "retreat"})


def run_expert(env: Any, task: Task, max_steps: int = EXPERT_STEP_BUDGET) -> ExpertEpisode:
    """One scripted-expert episode from the env's current scene, judged by the ACSR checker."""
    from comani.checkers import judge
    from comani.experts import make_policy

    (subtask,) = task.subtasks
    policy = make_policy()
    env.set_subtask(subtask)
    keys = frozenset(getattr(policy, "observation_keys", ()))
    env.set_observation_keys(keys - STATE_KEYS)
    policy.reset(subtask.instruction, subtask)
    obs = env.observe(keys)
    states, trajectory, actions = [env.get_state()], [env.world_state()], []
    finished = False
    while len(actions) < max_steps:
        out = policy.infer(obs)
        chunk, progress = validate_output(out)
        if progress is not None and progress >= 1.0:  # the expert's plan is finished
            finished = True
            break
        for action in chunk:
            action = np.asarray(action, dtype=np.float32).astype(np.float64)
            obs, info = env.step(action)
            actions.append(action)
            states.append(env.get_state())
            trajectory.append(info["world"])
            if len(actions) >= max_steps:
                break
    env.set_observation_keys(())
    verdict = judge(subtask, trajectory, env.geometry)
    n = active_length(np.asarray(actions))
    # an expert still busy at the budget (re-grasping, say) makes a poor, overlong source
    success = verdict.success and finished
    reason = verdict.reason if finished else f"unfinished after {max_steps} steps"
    return ExpertEpisode(success, np.asarray(actions[:n]), states[: n + 1],
                         trajectory[: n + 1], expert_segments(policy, subtask, n), reason)


def active_length(actions: np.ndarray, tail: int = 5, tolerance: float = 1e-4) -> int:
    """Steps up to the last change of command, plus ``tail`` (an expert holding still at the
    end would otherwise teach every generated demo to idle)."""
    if len(actions) < 2:
        return len(actions)
    changes = np.flatnonzero(np.abs(np.diff(actions, axis=0)).max(axis=1) > tolerance)
    last = int(changes[-1]) + 1 if len(changes) else 0
    return min(len(actions), last + 1 + tail)
