"""Why episodes failed: each class from hand-built checker verdicts, and `comani failures`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from comani.episode_records import EpisodeRecord
from comani.metrics import classify_failure, failure_counts, load_runs, top_reasons
from comani.metrics.failures import (
    MISSED,
    NOT_JUDGED,
    NOT_LIFTED,
    UNDONE,
    UNTOUCHED,
    WRONG_ACTION,
    reason_pattern,
)
from comani.metrics.synthetic import write_run
from comani.tasks import get_task
from comani.tasks.ids import PaperIndex
from comani.tasks.vocabulary import Suite

MISS = "bowl is 0.220 m in front of/behind the plate (max 0.08): not level with it"


def _subtask(goal_ok: bool, goal_reason: str, action_ok: bool, action_reason: str,
             **values: float) -> dict[str, Any]:
    return {"success": goal_ok and action_ok, "sr": goal_ok, "completed_step": None,
            "goal_at_end": goal_ok, "reason": goal_reason,
            "goal": {"ok": goal_ok, "reason": goal_reason, "values": {}},
            "action": {"ok": action_ok, "reason": action_reason, "values": values}}


def _result(*subtasks: dict[str, Any], success: bool | None = None,
            acsr: bool | None = None) -> dict[str, Any]:
    every = all(s["success"] for s in subtasks)
    return {"success": every if success is None else success,
            "acsr": every if acsr is None else acsr, "subtasks": list(subtasks),
            "thresholds": {"patient_min_displacement": 0.03, "turn_noise": 0.05,
                           "put_min_lift": 0.03}}


def test_each_failure_class_from_the_checkers_measurements() -> None:
    put = {"carried": 0.0, "slide": 0.0}
    untouched = _result(_subtask(False, MISS, False, "bowl not lifted", path=0.004,
                                 max_rise=0.0, **put))
    assert classify_failure(untouched) == (
        UNTOUCHED, "bowl is # m in front of/behind the plate (max #): not level with it")
    pushed = _result(_subtask(False, MISS, False, "not lifted", path=0.25, max_rise=0.01, **put))
    assert classify_failure(pushed)[0] == NOT_LIFTED
    missed = _result(_subtask(False, MISS, True, "lifted", path=0.4, max_rise=0.09, **put))
    assert classify_failure(missed)[0] == MISSED
    swept = _result(_subtask(False, MISS, True, "swept", path=0.3, max_rise=0.002, pushed=0.3))
    assert classify_failure(swept)[0] == MISSED  # a sweep is not meant to lift
    wrong = _result(_subtask(True, "bowl rests on the plate", False,
                             "goal met but not by a put: lifted 0.012 m", path=0.3),
                    success=True, acsr=False)
    assert classify_failure(wrong) == (WRONG_ACTION, "goal met but not by a put: lifted # m")
    knob = _result(_subtask(False, "knob at -0.000 rad", False, "not turned", turned=0.01))
    assert classify_failure(knob)[0] == UNTOUCHED
    turned_a_bit = _result(_subtask(False, "yaw +0.30 rad, needs >= 0.5", True, "turned",
                                    yaw=0.3, max_translation=0.004))
    assert classify_failure(turned_a_bit)[0] == MISSED
    clean = _result(_subtask(True, "bowl rests on the plate", True, "lifted", path=0.4))
    assert classify_failure(clean) == (None, "")


def test_a_sequence_names_the_first_step_that_failed_and_goals_undone_later() -> None:
    done = _subtask(True, "wine bottle rests on the stove", True, "lifted", path=0.3)
    failed = _subtask(False, "cream cheese bottom is 0.218 m below the wooden cabinet top",
                      True, "lifted", path=0.3, max_rise=0.1, carried=0.2)
    assert classify_failure(_result(done, done, failed)) == (
        MISSED, "step 3: cream cheese bottom is # m below the wooden cabinet top")
    undone = _result(done, done, done, success=False)
    undone["reason"] = "goal 1 no longer holds: wine bottle is 0.05 m off the stove"
    assert classify_failure(undone) == (
        UNDONE, "goal # no longer holds: wine bottle is # m off the stove")
    assert classify_failure({"success": False, "acsr": False,
                             "subtasks": [{"completed_step": None}]})[0] == NOT_JUDGED


def test_reason_patterns_group_alike_misses() -> None:
    assert reason_pattern(MISS) == reason_pattern(MISS.replace("0.220", "0.398"))
    assert reason_pattern("tilted 1.5e-02 deg") == "tilted # deg"


def test_comani_failures_counts_classes_by_split(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    from cli.main import main

    put = {"carried": 0.0, "max_rise": 0.0}
    outcomes = [  # (paper index, result): Mod 0-11 are ID, 12-17 OOD
        (0, _result(_subtask(False, MISS, False, "x", path=0.001, **put))),
        (1, _result(_subtask(False, MISS, False, "x", path=0.002, **put))),
        (13, _result(_subtask(False, MISS, False, "x", path=0.0, **put))),
        (13, _result(_subtask(True, "ok", True, "ok", path=0.3))),
        (2, _result(_subtask(True, "ok", False, "goal met but not by a put", path=0.3),
                    success=True, acsr=False)),
    ]
    records = [EpisodeRecord.for_task(get_task("mod", PaperIndex(Suite.MOD, index)), init,
                                      policy="toy", result=result)
               for init, (index, result) in enumerate(outcomes)]
    run = write_run(tmp_path / "run", records)
    episodes = load_runs([run])
    counts = failure_counts(episodes).set_index("failure")
    assert counts.loc[UNTOUCHED, ["id", "ood", "episodes"]].tolist() == [2, 1, 5]
    assert counts.loc[WRONG_ACTION, "id"] == 1 and MISSED not in counts.index
    (top,) = top_reasons(episodes, per_class=1).query("failure == @UNTOUCHED")["tasks"]
    assert top == [0, 1, 13]
    assert main(["failures", str(run)]) == 0
    out = capsys.readouterr().out
    assert "patient never moved" in out and "goal met by another action" in out
