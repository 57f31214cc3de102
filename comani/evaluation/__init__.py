"""Evaluation: the single-episode rollout (``rollout.run_episode``) and the runner built on it."""

from comani.evaluation.rollout import EpisodeResult, Switch, run_episode, step_budget

__all__ = ["EpisodeResult", "Switch", "run_episode", "step_budget"]
