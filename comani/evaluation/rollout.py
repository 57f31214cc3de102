"""The one episode loop every evaluation, data collection and replay goes through.

``run_episode`` resets the scene, asks the policy for action chunks, steps the simulator, tracks
every subtask's goal (:class:`~comani.checkers.CompletionTracker`), switches subtasks in a
sequence, and judges the result with the checkers. A policy that raises, returns NaN or the wrong
shape fails the episode with the reason recorded instead of crashing the whole evaluation.

Switching (the paper, Sec. III-E):

* **ES** (environment-based): advance when the active subtask's goal has held for
  ``GOAL_HOLD_STEPS`` consecutive steps.
* **SS** (self-switching): advance when the policy's predicted ``progress`` exceeds
  ``SS_PROGRESS_THRESHOLD`` on ``SS_CONSECUTIVE_CALLS`` consecutive policy calls.

On a transition the gripper is opened and lifted by a few scripted steps, the next subtask's
entities and language are selected (``env.set_subtask`` and ``policy.reset``), and the policy's
history is reset. Atomic tasks stop early once their goal has held ``GOAL_HOLD_STEPS`` steps (with
SS, also when the policy declares itself done), else at the step budget.

The loop is written stepwise (:func:`play_episode` yields each policy call; see
:mod:`comani.evaluation.stepwise`): :func:`run_episode` answers them with the policy itself, a
batched worker (``--envs-per-worker``) with one ``infer_batch`` over its environments, and both
play exactly this code.
"""

from __future__ import annotations

import time
from collections.abc import Generator, Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Protocol

import numpy as np

from comani.checkers import THRESHOLDS, CompletionSummary, CompletionTracker, EpisodeVerdict, judge
from comani.errors import CoManiValueError
from comani.evaluation.errors import InfrastructureError
from comani.evaluation.stepwise import PolicyCall, Stepwise, drive
from comani.experts.motion import release_and_lift
from comani.protocol import (
    PROPRIO_KEYS,
    STATE_KEYS,
    Policy,
    PolicyOutputError,
    policy_view,
    validate_output,
)
from comani.sim.state import WorldState
from comani.tasks.registry import Task

#: Control rate of the simulator (Hz): every step budget below is in these steps.
CONTROL_HZ = 20
#: Step budget of an atomic task: 300 steps = 15 s at 20 Hz.
ATOMIC_STEP_BUDGET = 300
#: Step budget of a whole sequence, shared by its subtasks (the paper: 1,500 steps at 20 Hz = 75 s);
#: a subtask that finishes early leaves its steps to the next ones.
SEQUENCE_STEP_BUDGET = 1500
#: Observation keys perceived only when the policy is called (their tracks depend on the cadence).
TRACKED_POINT_KEYS = frozenset({"patient_points", "target_points"})
#: Consecutive steps a goal must hold to count as completed (ES switching, atomic early stop).
GOAL_HOLD_STEPS = 5
#: SS: the predicted progress must exceed this ...
SS_PROGRESS_THRESHOLD = 0.9
#: ... on this many consecutive policy calls.
SS_CONSECUTIVE_CALLS = 2
#: Scripted transition: steps holding still with the gripper opening, then steps rising ...
TRANSITION_RELEASE_STEPS = 6
TRANSITION_LIFT_STEPS = 10
#: ... by this height (m).
TRANSITION_LIFT_HEIGHT = 0.10


class Switch(str, Enum):
    ES = "es"
    SS = "ss"


class Recorder(Protocol):
    """Anything that wants every step (the rerun replay recorder, a dataset writer)."""

    def log_step(self, step: int, obs: Mapping[str, Any], world: WorldState,
                 policy_out: Mapping[str, Any] | None) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class SwitchEvent:
    step: int
    subtask: int  # the subtask that ended
    cause: str  # "goal" (ES), "progress" (SS), "budget", "error"

    def to_dict(self) -> dict[str, object]:
        return {"step": self.step, "subtask": self.subtask, "cause": self.cause}


@dataclass
class SubtaskRecord:
    """One executed subtask: where its segment of the trajectory lies, and its judgement."""

    index: int
    instruction: str
    start_step: int
    end_step: int
    verdict: EpisodeVerdict

    def to_dict(self) -> dict[str, object]:
        return {"index": self.index, "instruction": self.instruction,
                "start_step": self.start_step, "end_step": self.end_step,
                **self.verdict.to_dict()}


@dataclass
class EpisodeResult:
    """Everything one episode produced. ``success`` is SR (final goal; for a sequence the
    final-goal conjunction, the paper's SR_3); ``acsr`` also requires every executed subtask to
    show its instructed action; ``ordered_prefix`` gives SR_k and PR."""

    task: Task
    init_index: int
    seed: int
    switch: Switch
    success: bool
    acsr: bool
    ordered_prefix: int
    subtasks: list[SubtaskRecord]
    completion: CompletionSummary
    switches: list[SwitchEvent]
    steps: int
    wall_time: float
    error: str | None
    final_world: WorldState
    progress: list[tuple[int, float]] = field(default_factory=list)
    #: The full recorded trajectory (not in ``to_dict``: it is large; see ``final_world``).
    trajectory: list[WorldState] = field(default_factory=list, repr=False)

    @property
    def reason(self) -> str:
        """One line saying why the episode failed (or that it succeeded)."""
        if self.error:
            return f"error: {self.error}"
        unmet = [r for r in self.subtasks if not r.verdict.success]
        if self.success and not unmet:
            return "success"
        if not self.success:
            failing = [i for i, v in enumerate(self.completion.final_goals) if not v.ok]
            first = failing[0] if failing else 0
            return f"subtask {first}: {self.completion.final_goals[first].reason}"
        return f"subtask {unmet[0].index}: {unmet[0].verdict.reason}"

    def _subtask_dicts(self) -> list[dict[str, object]]:
        """One entry per subtask of the task, executed or not."""
        executed = {r.index: r for r in self.subtasks}
        out = []
        for i, subtask in enumerate(self.task.subtasks):
            final = self.completion.final_goals[i]
            entry: dict[str, object] = {
                "index": i, "instruction": subtask.instruction, "executed": i in executed,
                "first_held_step": self.completion.first_held_steps[i],
                "completed_step": self.completion.completed_steps[i],
                "goal_at_end": final.ok, "goal_at_end_reason": final.reason,
            }
            if i in executed:
                entry.update(executed[i].to_dict())
            else:
                entry["reason"] = "not reached"
            out.append(entry)
        return out

    def to_dict(self) -> dict[str, object]:
        return {
            "suite": self.task.suite.value,
            "paper_index": self.task.paper_index.value,
            "code_id": self.task.code_id.value,
            "instruction": self.task.instruction,
            "init_index": self.init_index,
            "seed": self.seed,
            "switch": self.switch.value,
            "success": self.success,
            "acsr": self.acsr,
            "ordered_prefix": self.ordered_prefix,
            "n_subtasks": len(self.task.subtasks),
            "reason": self.reason,
            "subtasks": self._subtask_dicts(),
            "completion": self.completion.to_dict(),
            "switch_events": [s.to_dict() for s in self.switches],
            "progress": [[step, round(p, 4)] for step, p in self.progress],
            "steps": self.steps,
            "wall_time": round(self.wall_time, 3),
            "error": self.error,
            "final_world": self.final_world.to_dict(),
            "thresholds": THRESHOLDS.to_dict(),
        }


def episode_outcome(task: Task, summary: CompletionSummary,
                    verdicts: list[EpisodeVerdict]) -> tuple[bool, bool]:
    """(SR, ACSR) of an episode from its executed subtasks' verdicts: SR is the final goal (for
    a sequence, every goal at the end); ACSR also needs every subtask run, done by its
    instructed action, with its goal met at the end of its segment. The one rule the evaluator
    and ``comani.gym`` both apply."""
    success = summary.all_final if task.is_sequence else verdicts[0].sr
    finished = len(verdicts) == len(task.subtasks)
    # Each subtask done by its action *and* its goal met when its own segment ended: a token
    # put declared done (SS) and pushed into place during the next subtask is no put.
    return success, success and finished and all(v.success for v in verdicts)


def step_budget(task: Task) -> int:
    """The default total step budget of a task."""
    if task.is_sequence:
        return SEQUENCE_STEP_BUDGET
    return ATOMIC_STEP_BUDGET


class _Episode:
    """The mutable state of one running episode: latest observation, trajectory, tracker."""

    def __init__(self, env: Any, task: Task, obs: Mapping[str, Any],
                 recorder: Recorder | None) -> None:
        self.env = env
        self.obs = obs
        self.recorder = recorder
        #: What the policy reads: observed right before each call when nothing records frames.
        self.policy_keys: frozenset[str] = PROPRIO_KEYS
        self.trajectory: list[WorldState] = [env.world_state()]
        self.tracker = CompletionTracker(task.subtasks, env.geometry, self.trajectory[0],
                                         hold_steps=GOAL_HOLD_STEPS)
        self.steps = 0
        self.progress: list[tuple[int, float]] = []
        if recorder is not None:
            recorder.log_step(0, obs, self.trajectory[0], None)

    def step(self, action: np.ndarray, policy_out: Mapping[str, Any] | None) -> None:
        self.obs, info = self.env.step(action)
        world: WorldState = info["world"]
        self.trajectory.append(world)
        self.tracker.update(world)
        self.steps += 1
        if self.recorder is not None:
            self.recorder.log_step(self.steps, self.obs, world, policy_out)

    def held(self, index: int) -> bool:
        return self.tracker.holding_for(index) >= GOAL_HOLD_STEPS


def _run_subtask(episode: _Episode, index: int, last: bool, switch: Switch, end_step: int,
                 execute_steps: int | None) -> Generator[PolicyCall, Any, tuple[str, str | None]]:
    """Drive one subtask until it ends; return (cause, error message or None). Each policy
    call is yielded (comani.evaluation.stepwise), so the same loop serves batched workers."""
    confident_calls = 0
    delay = int(getattr(getattr(episode.env, "perception", None), "delay_steps", 0) or 0)
    while episode.steps < end_step:
        if episode.recorder is None:
            episode.obs = episode.env.observe(episode.policy_keys)
        elif episode.policy_keys & TRACKED_POINT_KEYS:  # entity points only at calls
            episode.obs = {**episode.obs,
                           **episode.env.observe(episode.policy_keys & TRACKED_POINT_KEYS)}
            episode.recorder.log_step(episode.steps, episode.obs, episode.trajectory[-1], None)
        try:
            view = policy_view(episode.obs, episode.policy_keys)  # privileged only if declared
            actions, progress = validate_output((yield PolicyCall("infer", (view,))))
        except PolicyOutputError as exc:
            return "error", f"invalid policy output at step {episode.steps}: {exc}"
        except InfrastructureError:  # a lost server or a timeout says nothing of the policy
            raise
        except Exception as exc:  # a broken policy fails its episode, not the evaluation
            return "error", (f"policy.infer raised {type(exc).__name__} at step "
                             f"{episode.steps}: {exc}")
        if progress is not None:
            episode.progress.append((episode.steps, progress))
            confident_calls = confident_calls + 1 if progress > SS_PROGRESS_THRESHOLD else 0
            if switch is Switch.SS and confident_calls >= SS_CONSECUTIVE_CALLS:
                return "progress", None
        policy_out = {"actions": actions, "progress": progress, "subtask": index}
        chunk = actions[:execute_steps]
        for i, act in enumerate(chunk):
            episode.step(act, policy_out)
            if delay and len(chunk) - 1 - i == delay:  # perceived now, seen at the next call
                episode.env.capture_entity_points()
            # ES advances on the goal; SS only ends the episode on it (termination, not switching).
            if episode.held(index) and (switch is Switch.ES or last):
                return "goal", None
            if episode.steps >= end_step:
                break
    return "budget", None


def run_episode(env: Any, policy: Policy, task: Task, init_index: int, *,
                switch: Switch | str = Switch.ES, seed: int = 0, max_steps: int | None = None,
                recorder: Recorder | None = None, execute_steps: int | None = None,
                perception: str | None = None, point_mode: str | None = None) -> EpisodeResult:
    """Run ``policy`` on ``task`` from initial state ``init_index`` and judge it.

    This is :func:`play_episode` with every call answered by ``policy`` (the unbatched
    evaluator, data collection, the expert checks); the arguments are the same.
    """
    return drive(play_episode(env, policy, task, init_index, switch=switch, seed=seed,
                              max_steps=max_steps, recorder=recorder,
                              execute_steps=execute_steps, perception=perception,
                              point_mode=point_mode), policy)


def play_episode(env: Any, policy: Policy, task: Task, init_index: int, *,
                 switch: Switch | str = Switch.ES, seed: int = 0, max_steps: int | None = None,
                 recorder: Recorder | None = None, execute_steps: int | None = None,
                 perception: str | None = None, point_mode: str | None = None
                 ) -> Stepwise[EpisodeResult]:
    """The episode loop, stepwise: it yields each call to the policy (``set_seed``, ``reset``,
    ``infer``; comani.evaluation.stepwise) instead of making it, so a batched worker can answer
    the ``infer`` calls of several environments at once. ``policy`` is read for its
    declarations only (``observation_keys``, whether it has ``set_seed``).

    ``max_steps`` caps the total steps (default :func:`step_budget`; a sequence's subtasks share
    it); ``execute_steps`` executes only the first actions of each chunk before
    asking again (default: the whole chunk). A policy with ``set_seed(seed)`` is seeded first.
    The recorder, if any, gets every step (step 0 is the reset) and is closed at the end.
    ``perception`` is a ``--perception`` spec (``comani.sim.perception_spec``) installed on the
    env first; None keeps the env's own. ``point_mode`` (the policy's declared
    ``comani.protocol`` point mode, "sample" or "track") perceives the entity points that way;
    with it the env's perception is replaced by one of that mode (``perception`` or the default
    spec), as datasets for such a policy are perceived (``comani dataset add-obs --point-mode``).
    """
    switch = Switch(switch.lower() if isinstance(switch, str) else switch)
    if execute_steps is not None and execute_steps < 1:
        raise CoManiValueError(f"execute_steps must be >= 1 or None, got {execute_steps}")
    started = time.perf_counter()
    if callable(getattr(policy, "set_seed", None)):
        yield PolicyCall("set_seed", (seed,))
    keys = PROPRIO_KEYS | frozenset(getattr(policy, "observation_keys", ()))
    # Rendering and perception cost ~30 ms a frame: after each control step observe only
    # proprioception, and render what the policy reads when it is asked (once per chunk) --
    # unless a recorder logs every frame. Entity points are perceived at the calls only, with
    # or without a recorder: their tracks depend on the cadence, which datasets share.
    env.set_observation_keys(keys - TRACKED_POINT_KEYS if recorder is not None else STATE_KEYS)
    if perception is not None or point_mode is not None:
        from comani.sim.perception import perception_from_spec
        from comani.sim.perception_spec import parse_perception

        env.set_perception(perception_from_spec(parse_perception(perception),
                                                mode=point_mode or "sample"))
    total_budget = max_steps or step_budget(task)
    records: list[SubtaskRecord] = []
    switches: list[SwitchEvent] = []
    error: str | None = None
    try:
        episode = _Episode(env, task, env.reset(task, init_index), recorder)
        episode.policy_keys = keys
        for index, subtask in enumerate(task.subtasks):
            start = episode.steps
            if index > 0:
                env.set_subtask(subtask)  # perception now grounds the new patient and target
                episode.obs = env.observe(keys)
                episode.tracker.start_subtask(index, episode.trajectory[-1])
            yield PolicyCall("reset", (subtask.instruction, subtask))
            last = index == len(task.subtasks) - 1
            cause, error = yield from _run_subtask(episode, index, last, switch, total_budget,
                                                   execute_steps)
            if cause == "progress" or (cause == "goal" and not last):
                for act in release_and_lift(episode.obs, TRANSITION_RELEASE_STEPS,
                                            TRANSITION_LIFT_STEPS, TRANSITION_LIFT_HEIGHT):
                    episode.step(act, {"scripted": "release_and_lift", "subtask": index})
            segment = episode.trajectory[start: episode.steps + 1]
            records.append(SubtaskRecord(index, subtask.instruction, start, episode.steps,
                                         judge(subtask, segment, env.geometry,
                                               episode_start=episode.trajectory[0])))
            switches.append(SwitchEvent(episode.steps, index, cause))
            if cause in ("budget", "error") or episode.steps >= total_budget:
                break
    finally:
        if recorder is not None:
            recorder.close()
    summary = episode.tracker.summary()
    success, acsr = episode_outcome(task, summary, [r.verdict for r in records])
    if error:
        success = acsr = False
    return EpisodeResult(
        task=task, init_index=init_index, seed=seed, switch=switch, success=success, acsr=acsr,
        ordered_prefix=summary.ordered_prefix, subtasks=records, completion=summary,
        switches=switches, steps=episode.steps, wall_time=time.perf_counter() - started,
        error=error, final_world=episode.trajectory[-1], progress=episode.progress,
        trajectory=episode.trajectory,
    )
