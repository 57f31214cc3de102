"""Goal predicates, action-consistency checkers and subtask completion (see docs/checkers.md)."""

from comani.checkers.completion import CompletionSummary, CompletionTracker
from comani.checkers.consistency import EpisodeVerdict, action_consistent, judge
from comani.checkers.predicates import Verdict, goal_satisfied
from comani.checkers.thresholds import THRESHOLDS, Thresholds

__all__ = [
    "THRESHOLDS", "CompletionSummary", "CompletionTracker", "EpisodeVerdict", "Thresholds",
    "Verdict", "action_consistent", "goal_satisfied", "judge",
]
