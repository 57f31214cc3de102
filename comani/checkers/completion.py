"""Incremental subtask completion, fed one world state per control step during a rollout.

It watches *every* subtask's goal at every step (not only the active one), so one record serves
both definitions of sequence success the paper uses (LaTeX comments under Table IV):

* **ordered prefix** (SR_2, PR, and SR_3 by the strict reading): the longest run 0, 1, ..., k-1 at
  the front of the order in which subtasks first completed;
* **final-goal conjunction** (the paper's reported SR_3): every subtask's goal holds at the end,
  so a later step that undoes an earlier goal counts against it.

A goal "completes" once it has held for ``hold_steps`` consecutive steps (environment-based
switching, ES, advances on that); the first step it held at all is recorded too.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from comani.checkers.predicates import TwistAccumulator, Verdict, goal_satisfied
from comani.checkers.thresholds import THRESHOLDS, Thresholds
from comani.sim.state import EntityGeometry, WorldState
from comani.tasks.registry import Subtask
from comani.tasks.vocabulary import Action, Entity


@dataclass(frozen=True)
class CompletionSummary:
    """What the metrics need, per subtask index."""

    first_held_steps: tuple[int | None, ...]
    completed_steps: tuple[int | None, ...]
    #: Subtask indices in the order they completed (ties broken by index).
    completion_order: tuple[int, ...]
    #: Length of the ordered prefix 0..k-1 at the front of ``completion_order``.
    ordered_prefix: int
    #: Each subtask's goal verdict at the last state seen.
    final_goals: tuple[Verdict, ...]

    @property
    def all_final(self) -> bool:
        """Final-goal conjunction: every goal holds at the end."""
        return all(v.ok for v in self.final_goals)

    def to_dict(self) -> dict[str, object]:
        return {
            "first_held_steps": list(self.first_held_steps),
            "completed_steps": list(self.completed_steps),
            "completion_order": list(self.completion_order),
            "ordered_prefix": self.ordered_prefix,
            "final_goals": [v.to_dict() for v in self.final_goals],
            "all_final": self.all_final,
        }


class CompletionTracker:
    """Feed it each step's :class:`WorldState`; ask which subtasks have completed."""

    def __init__(self, subtasks: Sequence[Subtask], geometry: Mapping[Entity, EntityGeometry],
                 initial: WorldState, hold_steps: int = 1, th: Thresholds = THRESHOLDS) -> None:
        if hold_steps < 1:
            raise ValueError(f"hold_steps must be >= 1, got {hold_steps}")
        self.subtasks = tuple(subtasks)
        self.geometry = geometry
        self.hold_steps = hold_steps
        self.th = th
        n = len(self.subtasks)
        #: Reference state per subtask (rotation goals are relative to it).
        self._reference = [initial] * n
        #: The episode's first state: where every patient stood upright.
        self._episode_start = initial
        #: Per subtask that rotates an object: its twist since the reference, unwrapped step by
        #: step (None for the others), so a large turn the wrong way never wraps to "right".
        self._turned: list[TwistAccumulator | None] = [
            TwistAccumulator(initial.poses[s.patient])
            if s.action is Action.ROTATE and s.patient is not Entity.STOVE_KNOB else None
            for s in self.subtasks]
        self._previous: WorldState | None = initial
        self._streak = [0] * n
        self._first_held: list[int | None] = [None] * n
        self._completed: list[int | None] = [None] * n
        self._verdicts = [goal_satisfied(s, initial, geometry, initial=initial, th=th)
                          for s in self.subtasks]

    def start_subtask(self, index: int, state: WorldState) -> None:
        """Make ``state`` the reference of subtask ``index`` (when it becomes active)."""
        self._reference[index] = state
        if self._turned[index] is not None:
            self._turned[index] = TwistAccumulator(state.poses[self.subtasks[index].patient])

    def update(self, state: WorldState) -> list[int]:
        """Judge every goal on ``state``; return the subtasks that completed at this step."""
        newly = []
        for i, subtask in enumerate(self.subtasks):
            twist = self._turned[i]
            turned = twist.update(state.poses[subtask.patient]) if twist is not None else None
            verdict = goal_satisfied(subtask, state, self.geometry, initial=self._reference[i],
                                     previous=self._previous, th=self.th, turned=turned,
                                     episode_start=self._episode_start)
            self._verdicts[i] = verdict
            self._streak[i] = self._streak[i] + 1 if verdict.ok else 0
            if verdict.ok and self._first_held[i] is None:
                self._first_held[i] = state.step
            if self._streak[i] >= self.hold_steps and self._completed[i] is None:
                self._completed[i] = state.step
                newly.append(i)
        self._previous = state
        return newly

    def holds(self, index: int) -> bool:
        """Does subtask ``index``'s goal hold at the last state?"""
        return self._verdicts[index].ok

    def holding_for(self, index: int) -> int:
        """Consecutive steps, up to the last one, that subtask ``index``'s goal has held."""
        return self._streak[index]

    def completed(self, index: int) -> bool:
        return self._completed[index] is not None

    def verdict(self, index: int) -> Verdict:
        return self._verdicts[index]

    def summary(self) -> CompletionSummary:
        done = [i for i, step in enumerate(self._completed) if step is not None]
        order = tuple(sorted(done, key=lambda i: (self._completed[i], i)))
        prefix = 0
        while prefix < len(order) and order[prefix] == prefix:
            prefix += 1
        return CompletionSummary(tuple(self._first_held), tuple(self._completed), order, prefix,
                                 tuple(self._verdicts))
