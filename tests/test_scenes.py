"""Matched initial scenes: the stored files load, are versioned, distinct and valid."""

from __future__ import annotations

import json

import numpy as np
import pytest

from comani.sim.scene_generation import DEFAULT_COUNT, _separated
from comani.sim.scene_sets import (
    SCENE_VERSION,
    SceneFileError,
    SceneSet,
    default_scene_path,
    load_scene_set,
)
from comani.tasks import SCENE_OBJECTS, Suite


@pytest.mark.parametrize("suite", list(Suite))
def test_every_suite_has_a_versioned_scene_file(suite):
    scene_set = load_scene_set(suite)
    raw = json.loads(default_scene_path(suite).read_text())
    assert raw["version"] == SCENE_VERSION and "seed" in raw and raw["count"] == len(scene_set)
    assert len(scene_set) >= DEFAULT_COUNT
    assert raw["meta"]["goal_check"] is True  # generated with the checkers' goal predicates
    first = scene_set.state(0)
    assert set(first.poses) == set(SCENE_OBJECTS)
    positions = np.array([[s.poses[e].pos for e in SCENE_OBJECTS] for s in scene_set.states])
    assert np.all(np.abs(positions[..., :2]) < 0.6)  # on the table
    assert len(np.unique(positions.round(4), axis=0)) == len(scene_set)  # all distinct
    quats = np.array([[s.poses[e].quat for e in SCENE_OBJECTS] for s in scene_set.states])
    np.testing.assert_allclose(np.linalg.norm(quats, axis=-1), 1.0, atol=1e-5)


def test_scene_set_round_trips_and_rejects_other_versions(tmp_path):
    scene_set = load_scene_set("mod")
    path = scene_set.save(tmp_path / "mod.json")
    again = load_scene_set("mod", path)
    assert again.state(4).to_dict() == scene_set.state(4).to_dict()
    data = scene_set.to_dict()
    data["version"] = SCENE_VERSION + 1
    with pytest.raises(SceneFileError, match="regenerate"):
        SceneSet.from_dict(data)
    with pytest.raises(IndexError, match="initial states 0-"):
        scene_set.state(len(scene_set))
    with pytest.raises(SceneFileError, match="comani scenes --suite act"):
        load_scene_set("act", tmp_path / "missing.json")


def test_separating_axis_test():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    assert _separated(square, square + np.array([1.5, 0]), margin=0.1)
    assert not _separated(square, square + np.array([1.05, 0]), margin=0.1)
    assert not _separated(square, square + np.array([0.5, 0.5]), margin=0.0)


@pytest.mark.sim
def test_stored_states_validate_in_the_simulator():
    from comani.sim.scene_generation import validate_scene_set
    from comani.sim.testing import shared_env

    env = shared_env("mod")
    scene_set = load_scene_set("mod")
    subset = SceneSet(scene_set.suite, scene_set.seed, scene_set.states[:4], scene_set.version)
    assert validate_scene_set(env, subset) == {}


@pytest.mark.sim
def test_generation_is_seeded_and_validated():
    from comani.sim.scene_generation import footprint_overlaps, generate_scene_set
    from comani.sim.testing import shared_env

    env = shared_env("mod")
    first = generate_scene_set(env, count=1, seed=123).states[0]
    again = generate_scene_set(env, count=1, seed=123).states[0]
    assert first.to_dict() == again.to_dict()
    assert footprint_overlaps(first.placements(), env.geometry) == []
    stored = load_scene_set("mod")
    if stored.seed == 0:  # the stored file reproduces from its seed
        regenerated = generate_scene_set(env, count=1, seed=0).states[0]
        np.testing.assert_allclose(
            regenerated.placements()[SCENE_OBJECTS[0]],
            stored.state(0).placements()[SCENE_OBJECTS[0]], atol=1e-5)


def test_scenes_and_render_commands_are_registered():
    import typer
    from typer.testing import CliRunner

    from cli.sim import register

    app = typer.Typer()
    register(app)
    for command in ("scenes", "render"):
        result = CliRunner().invoke(app, [command, "--help"])
        assert result.exit_code == 0 and "--suite" in result.output
