"""The incremental completion tracker: first-held and completed steps, hold streaks, the at-rest
requirement, the ordered prefix and the final-goal conjunction (the two SR_3 readings)."""

from __future__ import annotations

import numpy as np
import pytest
from test_checkers import BOWL_ON_PLATE, GEOMETRY, state, subtask, yaw_quat

from comani.checkers import CompletionTracker
from comani.tasks import Entity

CHEESE_RIGHT_OF_PLATE = np.array([0.0, -0.06, 0.02])
BOWL_PLATE = {("bowl", "plate")}
SEQUENCE = (subtask("Put the bowl on the plate."),
            subtask("Put the cream cheese to the right of the plate."))


def feed(tracker: CompletionTracker, steps: list[int], moved=None, contacts=()) -> list[int]:
    """Update with the same scene at each of ``steps``; return the steps something completed."""
    completed = []
    for step in steps:
        completed += [step] * len(tracker.update(state(step, moved, contacts=contacts)))
    return completed


def test_goal_must_hold_at_rest_for_hold_steps() -> None:
    tracker = CompletionTracker(SEQUENCE[:1], GEOMETRY, state(0), hold_steps=3)
    on_plate = {Entity.BOWL: BOWL_ON_PLATE}
    assert feed(tracker, [1], on_plate, BOWL_PLATE) == []
    assert not tracker.holds(0) and "still moving" in tracker.verdict(0).reason  # just arrived
    assert feed(tracker, [2], on_plate, BOWL_PLATE) == [] and tracker.holds(0)
    assert feed(tracker, [3]) == []  # knocked off: the streak restarts
    assert feed(tracker, [4, 5, 6, 7, 8], on_plate, BOWL_PLATE) == [7]  # 4 moving; 5, 6, 7 held
    summary = tracker.summary()
    assert summary.first_held_steps == (2,) and summary.completed_steps == (7,)


def test_ordered_prefix_and_final_conjunction_can_disagree() -> None:
    tracker = CompletionTracker(SEQUENCE, GEOMETRY, state(0))
    both = {Entity.BOWL: BOWL_ON_PLATE, Entity.CREAM_CHEESE: CHEESE_RIGHT_OF_PLATE}
    feed(tracker, [1, 2], {Entity.BOWL: BOWL_ON_PLATE}, BOWL_PLATE)
    feed(tracker, [3, 4], both, BOWL_PLATE)
    # Subtask 0's goal is undone at the end (the bowl is back at its start).
    feed(tracker, [5, 6], {Entity.CREAM_CHEESE: CHEESE_RIGHT_OF_PLATE})
    summary = tracker.summary()
    assert summary.completion_order == (0, 1)
    assert summary.ordered_prefix == 2
    assert [v.ok for v in summary.final_goals] == [False, True]
    assert not summary.all_final
    assert summary.to_dict()["completed_steps"] == [2, 4]


def test_out_of_order_completion_breaks_the_prefix() -> None:
    tracker = CompletionTracker(SEQUENCE, GEOMETRY, state(0))
    feed(tracker, [1, 2], {Entity.CREAM_CHEESE: CHEESE_RIGHT_OF_PLATE})
    feed(tracker, [3, 4], {Entity.CREAM_CHEESE: CHEESE_RIGHT_OF_PLATE,
                           Entity.BOWL: BOWL_ON_PLATE}, BOWL_PLATE)
    summary = tracker.summary()
    assert summary.completion_order == (1, 0)
    assert summary.ordered_prefix == 0
    assert summary.all_final


def test_rotation_reference_follows_the_active_subtask() -> None:
    cheese = Entity.CREAM_CHEESE
    tracker = CompletionTracker([subtask("Rotate the cream cheese right.")], GEOMETRY, state(0))
    tracker.update(state(1, quats={cheese: yaw_quat(0.7)}))
    assert not tracker.holds(0) and "still moving or turning" in tracker.verdict(0).reason
    turned = state(2, quats={cheese: yaw_quat(0.7)})
    tracker.update(turned)  # at rest now
    assert tracker.holds(0)
    tracker.start_subtask(0, turned)  # judged relative to a new start: no longer turned
    tracker.update(state(3, quats={cheese: yaw_quat(0.7)}))
    assert not tracker.holds(0)
    assert tracker.verdict(0).values["yaw"] == pytest.approx(0.0, abs=1e-9)


def test_rejects_a_bad_hold() -> None:
    with pytest.raises(ValueError, match="hold_steps"):
        CompletionTracker(SEQUENCE, GEOMETRY, state(0), hold_steps=0)


def test_sequence_acsr_needs_each_goal_met_when_its_segment_ended() -> None:
    """A token put declared done (SS), its patient pushed into place during the next subtask:
    the final conjunction holds and the action checker passed the token put, yet the subtask's
    goal did not hold when its segment ended, so the sequence is no ACSR success."""
    from comani.checkers import Verdict
    from comani.checkers.completion import CompletionSummary
    from comani.checkers.consistency import EpisodeVerdict
    from comani.evaluation.rollout import episode_outcome
    from comani.tasks import Suite, all_tasks

    task = next(t for t in all_tasks() if t.suite is Suite.SEQ)
    ok, missed = Verdict(True, "ok"), Verdict(False, "not there yet")
    honest = [EpisodeVerdict(True, ok, ok, "ok")] * 3
    token = [EpisodeVerdict(False, missed, ok, "goal not met"), *honest[1:]]
    summary = CompletionSummary((1, 2, 3), (1, 2, 3), (0, 1, 2), 3, (ok, ok, ok))
    assert episode_outcome(task, summary, honest) == (True, True)
    assert episode_outcome(task, summary, token) == (True, False)
