"""The world a run played in is part of its identity: the scene set (trial k means initial
state k of one scene file; a regenerated ``comani/data/scenes/*.json`` is another) and the
simulator's dynamics version. A run, a resume and a paired test never mix two of them, and
records of the shipped scenes at simulator version 1 stay byte-identical to those written
before runs recorded either. (An injected ``--env-factory``: tests/test_reliability.py.)"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

from comani.errors import CoManiValueError
from comani.evaluation import fakes
from comani.evaluation.records import (
    EPISODES_FILE,
    RUN_FILE,
    RunConfig,
    RunConflictError,
    identity_of,
    read_episodes,
)
from comani.evaluation.runner import evaluate
from comani.metrics import load_run, paired_comparison
from comani.sim import scene_sets
from comani.sim.scene_sets import LEGACY_SCENE_DIGESTS, SceneSet, load_scene_set
from comani.tables import differing_settings

FAKE_POLICY = "comani.evaluation.fakes:make_policy"


def run_fake(out: Path, **options: Any):
    kwargs: dict[str, Any] = dict(tasks="0-2", trials=2, out_dir=out, progress=False,
                                  env_factory=fakes.make_env, episode_fn=fakes.run_episode)
    kwargs.update(options)
    return evaluate(FAKE_POLICY, "mod", **kwargs)


def regenerated(suite: str = "mod") -> SceneSet:
    """The shipped set with state 0's knob turned: what a regenerated file looks like."""
    shipped = load_scene_set(suite)
    first = dataclasses.replace(shipped.states[0], knob_angle=shipped.states[0].knob_angle + 0.1)
    return dataclasses.replace(shipped, states=(first, *shipped.states[1:]))


@pytest.fixture
def other_scenes(monkeypatch: pytest.MonkeyPatch) -> SceneSet:
    """Evaluations in this test load a regenerated Mod scene file."""
    other = regenerated()
    monkeypatch.setattr("comani.evaluation.request.load_scene_set", lambda suite: other)
    return other


def test_the_shipped_files_are_the_ones_records_without_a_digest_played() -> None:
    """If this fails, a shipped scene file changed: keep LEGACY_SCENE_DIGESTS as it is (it
    describes the records made before digests were recorded) and change this test."""
    for suite, digest in LEGACY_SCENE_DIGESTS.items():
        assert load_scene_set(suite).digest() == digest, suite


def test_the_digest_follows_the_states_not_the_metadata() -> None:
    shipped = load_scene_set("mod")
    assert dataclasses.replace(shipped, meta={"note": "x"}).digest() == shipped.digest()
    assert regenerated().digest() != shipped.digest()
    assert SceneSet.from_dict(shipped.to_dict()).digest() == shipped.digest()  # survives a save


def test_runs_of_the_shipped_scenes_write_no_digest(tmp_path: Path) -> None:
    run_fake(tmp_path)
    assert "scenes" not in json.loads((tmp_path / RUN_FILE).read_text())
    assert all("scenes" not in r["config"] for r in read_episodes(tmp_path / EPISODES_FILE))
    assert identity_of(json.loads((tmp_path / RUN_FILE).read_text()))["scenes"] == \
        LEGACY_SCENE_DIGESTS["mod"]
    assert RunConfig(policy="p", suite="mod").identity()["scenes"] == LEGACY_SCENE_DIGESTS["mod"]


def test_a_run_of_another_scene_file_records_its_digest(tmp_path: Path,
                                                          other_scenes: SceneSet) -> None:
    run_fake(tmp_path)
    assert json.loads((tmp_path / RUN_FILE).read_text())["scenes"] == other_scenes.digest()
    assert {r["config"]["scenes"] for r in read_episodes(tmp_path / EPISODES_FILE)} == \
        {other_scenes.digest()}


def test_a_regenerated_scene_file_is_not_resumed_into(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    run_fake(tmp_path, trials=1)
    before = (tmp_path / EPISODES_FILE).read_bytes()
    other = regenerated()
    monkeypatch.setattr("comani.evaluation.request.load_scene_set", lambda suite: other)
    with pytest.raises(RunConflictError) as info:
        run_fake(tmp_path, trials=2)
    message = str(info.value)
    assert f"scenes: '{LEGACY_SCENE_DIGESTS['mod']}' there, '{other.digest()}' now" in message
    assert "git checkout comani/data/scenes" in message
    assert (tmp_path / EPISODES_FILE).read_bytes() == before


def test_runs_of_two_scene_sets_are_never_paired(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    run_fake(tmp_path / "shipped")
    other = regenerated()
    monkeypatch.setattr("comani.evaluation.request.load_scene_set", lambda suite: other)
    run_fake(tmp_path / "regenerated")
    a, b = load_run(tmp_path / "shipped"), load_run(tmp_path / "regenerated")
    b = b.assign(run="other")
    with pytest.raises(CoManiValueError, match="started from different initial states"):
        paired_comparison(a, b, "sr")
    notes = differing_settings(pd.concat([a, b]))
    assert any("initial states (scene set)" in note for note in notes), notes
    assert paired_comparison(a, a.assign(run="again"), "sr").pairs == len(a)  # same set: pairs


def test_table_compare_names_the_scene_sets_instead_of_a_p_value(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from cli.main import main

    run_fake(tmp_path / "a")
    other = regenerated()
    monkeypatch.setattr("comani.evaluation.request.load_scene_set", lambda suite: other)
    run_fake(tmp_path / "b")
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        main(["table", str(tmp_path / "a"), str(tmp_path / "b"), "--compare"])
    printed = " ".join(out.getvalue().split())
    assert "started from different initial states" in printed, printed
    assert "McNemar" not in printed


def test_records_without_a_digest_read_as_the_shipped_set_of_their_suite() -> None:
    assert scene_sets.recorded_scenes({"suite": "act"}) == LEGACY_SCENE_DIGESTS["act"]
    assert scene_sets.recorded_scenes({"suite": "act", "scenes": "abc"}) == "abc"


def test_a_run_under_another_simulator_version_is_not_resumed_and_is_named_in_tables(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run_fake(tmp_path / "v1", trials=1)
    assert "sim_version" not in json.loads((tmp_path / "v1" / RUN_FILE).read_text())
    monkeypatch.setattr("comani.evaluation.request.SIM_VERSION", "2")
    with pytest.raises(RunConflictError, match="sim_version: '1' there, '2' now"):
        run_fake(tmp_path / "v1", trials=2)
    run_fake(tmp_path / "v2", trials=1)
    assert json.loads((tmp_path / "v2" / RUN_FILE).read_text())["sim_version"] == "2"
    a, b = load_run(tmp_path / "v1"), load_run(tmp_path / "v2").assign(run="other")
    notes = differing_settings(pd.concat([a, b]))
    assert any("simulator version" in note for note in notes), notes


def test_a_run_under_another_perception_version_is_not_resumed_and_is_named_in_tables(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``--perception oracle`` names a setting, not what a perception version makes of it: a
    resume after the default changes must not append the new version's episodes to the old."""
    run_fake(tmp_path / "v2", trials=1)
    assert "perception_version" not in json.loads((tmp_path / "v2" / RUN_FILE).read_text())
    monkeypatch.setattr("comani.evaluation.request.PERCEPTION_VERSION", 3)
    with pytest.raises(RunConflictError, match="perception_version: 2 there, 3 now"):
        run_fake(tmp_path / "v2", trials=2)
    run_fake(tmp_path / "v3", trials=1)
    assert json.loads((tmp_path / "v3" / RUN_FILE).read_text())["perception_version"] == 3
    a, b = load_run(tmp_path / "v2"), load_run(tmp_path / "v3").assign(run="other")
    notes = differing_settings(pd.concat([a, b]))
    assert any("perception version" in note for note in notes), notes


def test_records_without_a_perception_version_read_as_v1_or_v2() -> None:
    from comani.sim.perception_spec import recorded_perception_version

    assert recorded_perception_version({}) == 1  # before --perception existed
    assert recorded_perception_version({"perception": "oracle"}) == 2
    assert recorded_perception_version({"perception": "oracle", "perception_version": 3}) == 3
