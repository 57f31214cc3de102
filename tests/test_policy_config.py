"""One configuration family for every policy: GraphPoint's and the baselines' configs share a
base (dict form, named presets, one name for the observed frame count), and checkpoints written
before they did (GraphPoint's ``n_obs``) still load and still resume."""

from __future__ import annotations

import json
from dataclasses import FrozenInstanceError, fields

import pytest

from policies.baselines.spec import BASELINE_PACKAGES, get_spec
from policies.common.config import PolicyConfig, pick_config, upgrade_field_names
from policies.common.training import CheckpointMismatchError, check_compatible
from policies.graphpoint import MOD_ACT_CHECKPOINT, GraphPointConfig, get_config
from policies.graphpoint import PRESETS as GRAPHPOINT_PRESETS


def every_family() -> dict[str, tuple[type[PolicyConfig], dict[str, PolicyConfig]]]:
    families = {"graphpoint": (GraphPointConfig, dict(GRAPHPOINT_PRESETS))}
    for name in BASELINE_PACKAGES:
        spec = get_spec(name)
        families[name] = (spec.config_class(), dict(spec.presets()))
    return families


@pytest.mark.parametrize("policy", ["graphpoint", *BASELINE_PACKAGES])
def test_every_config_is_one_family(policy: str) -> None:
    config_class, presets = every_family()[policy]
    assert issubclass(config_class, PolicyConfig)
    names = {f.name for f in fields(config_class)}
    assert {"n_obs_steps", "obs_stride", "horizon"} <= names and "n_obs" not in names
    for preset in presets.values():
        with pytest.raises(FrozenInstanceError):
            preset.horizon = 3  # type: ignore[misc]
        # what a checkpoint stores (through JSON too: tuples come back as lists)
        stored = json.loads(json.dumps(preset.to_dict()))
        assert config_class.from_dict(stored) == preset
    first = next(iter(presets))
    assert pick_config(presets, first, horizon=7) == pick_config(presets, presets[first],
                                                                 horizon=7)
    with pytest.raises(ValueError, match=rf"unknown {config_class.label()} config 'huge'; "
                                         "choose one of: "):
        pick_config(presets, "huge")
    with pytest.raises(ValueError, match="fields \\['no_such_field'\\]: the checkpoint comes "
                                         "from other code"):
        config_class.from_dict({**presets[first].to_dict(), "no_such_field": 1})


def test_the_shipped_checkpoint_config_reads_under_todays_names() -> None:
    torch = pytest.importorskip("torch")
    stored = torch.load(MOD_ACT_CHECKPOINT, map_location="cpu", weights_only=True)["config"]
    assert "n_obs" in stored and "n_obs_steps" not in stored  # written before the rename
    config = GraphPointConfig.from_dict(stored)
    assert config.n_obs_steps == stored["n_obs"] == 10
    assert config.to_dict() == upgrade_field_names(stored)
    assert get_config("tiny", n_obs=3).n_obs_steps == 3  # old overrides keep working


def test_a_checkpoint_with_the_old_field_name_still_resumes() -> None:
    """``--init-from`` and resume compare the stored config with today's: the rename is not a
    difference, a different value still is."""
    config = get_config("tiny").to_dict()
    old = {k: v for k, v in config.items() if k != "n_obs_steps"} | {"n_obs": 4}
    state = {"policy": "graphpoint", "code_version": "v", "config": old, "path": "old.pt"}
    check_compatible(state, policy="graphpoint", version="v", config=config)
    with pytest.raises(CheckpointMismatchError, match=r"config\.n_obs_steps: checkpoint 5, now 4"):
        check_compatible({**state, "config": {**old, "n_obs": 5}}, policy="graphpoint",
                         version="v", config=config)
