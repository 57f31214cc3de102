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


def _bowl_on_the_stove(init_index: int) -> dict[str, Any]:
    """A final world of Mod OOD 13's scene with the bowl resting on the stove's top (its
    initial state otherwise), as a record stores it."""
    from comani.sim.geometry_data import load_geometry
    from comani.sim.scene_sets import load_scene_set
    from comani.tasks import Entity

    scene = load_scene_set("mod").state(init_index)
    poses = {entity: pose.to_list() for entity, pose in scene.poses.items()}
    boxes = load_geometry()
    stove, bowl = scene.poses[Entity.STOVE], boxes[Entity.BOWL]
    top = stove.pos[2] + boxes[Entity.STOVE].center[2] + boxes[Entity.STOVE].half_extents[2]
    centre = stove.pos[:2] + boxes[Entity.STOVE].center[:2] - bowl.center[:2]
    bottom = bowl.center[2] - bowl.half_extents[2]
    poses["bowl"] = [*centre, top - bottom + 0.001, *scene.poses[Entity.BOWL].quat]
    return {"step": 500, "poses": poses, "knob_angle": scene.knob_angle,
            "eef": [0.0, 0.0, 1.2, 1.0, 0.0, 0.0, 0.0], "gripper_opening": 0.08,
            "contacts": [["bowl", "stove"]], "pinched": []}


def test_failures_say_which_neighbouring_instruction_a_failed_put_met_instead(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Told to put the bowl to the right of the stove (Mod OOD 13), it put it on the stove:
    the other modifier's goal, the visual shortcut; an unmoved bowl meets no neighbour's."""
    from cli.main import main
    from comani.metrics.instead import NEITHER, OTHER_MODIFIER, instead_counts, instead_rows
    from comani.sim.scene_sets import load_scene_set

    ood_13 = get_task("mod", PaperIndex(Suite.MOD, 13))
    scenes = load_scene_set("mod")
    failed = _result(_subtask(False, MISS, True, "lifted", path=0.3, max_rise=0.1, carried=0.2))
    records = []
    for init in (0, 1):
        records.append(EpisodeRecord.for_task(
            ood_13, init, policy="toy", result={**failed, "final_world": _bowl_on_the_stove(init)},
            config={"scenes": scenes.digest()}))
    unmoved = _bowl_on_the_stove(2)
    unmoved["poses"]["bowl"] = scenes.state(2).poses[ood_13.subtasks[0].patient].to_list()
    unmoved["contacts"] = [["bowl", "table"]]
    records.append(EpisodeRecord.for_task(ood_13, 2, policy="toy",
                                          result={**failed, "final_world": unmoved},
                                          config={"scenes": scenes.digest()}))
    run = write_run(tmp_path / "run", records)
    rows = instead_rows(load_runs([run]))
    assert rows["kind"].tolist() == [OTHER_MODIFIER, OTHER_MODIFIER, NEITHER]
    assert rows["met"].tolist()[:2] == ["put/on bowl → stove"] * 2
    counts = instead_counts(rows).set_index("kind")
    assert counts.loc[OTHER_MODIFIER, "ood"] == 2 and counts.loc[NEITHER, "ood"] == 1

    assert main(["failures", str(run)]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "what the failed puts and sweeps ended up doing instead" in out
    assert "put/right bowl → stove: put/on bowl → stove x2" in out
