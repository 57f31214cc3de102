"""benchmarks/closed_loop_following.py: the slope says whether a policy closes where the patient
is (1) or in one place whatever the scene (0)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from closed_loop_following import Close, closed_loop_following, following_slope


def _closes(patients: np.ndarray, tcps: list[np.ndarray | None]) -> list[Close]:
    return [Close(np.array([*p, 0.8]), None if t is None else np.array([*t, 0.85]), True)
            for p, t in zip(patients, tcps, strict=True)]


def test_a_follower_scores_one_and_a_fixed_path_zero() -> None:
    rng = np.random.default_rng(0)
    task_a, task_b = rng.uniform(-0.2, 0.2, (6, 2)), rng.uniform(-0.2, 0.2, (5, 2)) + 1.0
    offset = np.array([0.01, 0.0])  # a constant offset from the patient is still following
    follower = [_closes(task_a, list(task_a + offset)), _closes(task_b, list(task_b))]
    fixed = [_closes(task_a, [np.array([0.3, 0.1])] * 6), _closes(task_b, [np.zeros(2)] * 5)]
    followed, ignored = following_slope(follower), following_slope(fixed)
    assert followed["slope"] == pytest.approx(1.0) and followed["residual_m"] < 1e-9
    # each task is centred on its own means: its fixed point differing between tasks (and
    # task_b's patients standing 1 m away) is not a slope
    assert ignored["slope"] == pytest.approx(0.0) and ignored["episodes"] == 11
    assert ignored["patient_spread_m"] == pytest.approx(followed["patient_spread_m"])
    assert followed["patient_spread_m"] > 0.05


def test_episodes_that_never_closed_are_left_out_of_the_fit() -> None:
    patients = np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.1]])
    half = following_slope([_closes(patients, [patients[0] / 2, patients[1] / 2, None])])
    assert half["slope"] == pytest.approx(0.5) and half["episodes"] == 2
    assert following_slope([_closes(patients, [None, None, patients[2]])])["slope"] is None


@pytest.mark.sim
def test_the_scripted_expert_follows_the_patient() -> None:
    pytest.importorskip("mujoco")
    from comani.policy_registry import make_policy
    from comani.tasks import PaperIndex, Suite, get_task

    task = get_task(Suite.MOD, PaperIndex(Suite.MOD, 4))  # the cream cheese, the smallest
    result = closed_loop_following(make_policy("scripted"), [task], inits=3)
    expert = result["following"]["policy"]
    assert expert["never_closed"] == 0 and expert["episodes"] == 3
    assert expert["slope"] == pytest.approx(1.0, abs=0.1)
    assert expert["residual_m"] < 0.01
