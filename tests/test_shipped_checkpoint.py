"""The GraphPoint checkpoint that ships in the package loads and drives the simulator."""

from pathlib import Path

import numpy as np
import pytest

from policies.graphpoint import SHIPPED_CHECKPOINT, SHIPPED_CHECKPOINTS, make_policy


@pytest.mark.parametrize("suite", ["mod", "act"])
def test_each_suite_ships_a_small_model_trained_on_its_own_id_tasks_only(suite):
    """... less the one composition another suite holds out (the project's rule)."""
    from comani.provenance import checkpoint_provenance
    from comani.tasks import suite_tasks
    from comani.tasks.leakage import ood_elsewhere

    path = SHIPPED_CHECKPOINTS[suite]
    assert path.exists(), "rebuild it as docs/graphpoint.md describes"
    assert path.stat().st_size < 8e6
    policy = make_policy(path)
    assert policy.model.config.name == "small"
    assert not policy.model.training
    provenance = checkpoint_provenance(path)
    trained = {(t["suite"], t["paper_index"]) for t in provenance["trained_tasks"]}
    # --exclude-ood-anywhere: Mod ID 7 is Act OOD 7, Act ID 1 is Mod OOD 13
    left_out = {"mod": {7}, "act": {1}}[suite]
    assert trained == {(suite, t.paper_index.value) for t in suite_tasks(suite, "id")
                       if t.paper_index.value not in left_out}
    assert ood_elsewhere(provenance) == []


def test_without_a_checkpoint_each_suite_gets_its_own_model_and_seq_the_mod_one():
    from comani.policy_registry import default_checkpoint

    assert SHIPPED_CHECKPOINTS["seq"] == SHIPPED_CHECKPOINTS["mod"] == SHIPPED_CHECKPOINT
    for suite in ("mod", "act", "seq"):
        assert default_checkpoint("graphpoint", suite=suite) == str(SHIPPED_CHECKPOINTS[suite])
    assert default_checkpoint("graphpoint") == str(SHIPPED_CHECKPOINT)
    assert make_policy().model.config.name == "small"  # no suite named: the Mod model


def test_variant_without_checkpoint_is_a_clear_error():
    with pytest.raises(ValueError, match="no checkpoint ships for variant 'no_rpc'"):
        make_policy(variant="no_rpc")


def test_a_run_without_checkpoint_records_the_shipped_one_and_its_hash():
    from comani.evaluation.records import portable_path, sha256_of
    from comani.evaluation.request import EvaluationRequest

    def recorded(variant=None, **policy_kwargs):
        request = EvaluationRequest("graphpoint", "mod", tasks="0", trials=1, variant=variant,
                                    policy_kwargs=policy_kwargs)
        config, _, _ = request.run_config()
        return config.checkpoint, config.checkpoint_sha256

    shipped = portable_path(SHIPPED_CHECKPOINT.resolve())
    assert not Path(shipped).is_absolute()  # records stay valid in a clone elsewhere
    assert recorded() == (shipped, sha256_of(SHIPPED_CHECKPOINT))
    act = SHIPPED_CHECKPOINTS["act"]
    act_config, _, _ = EvaluationRequest("graphpoint", "act", tasks="0", trials=1).run_config()
    assert (act_config.checkpoint, act_config.checkpoint_sha256) == (
        portable_path(act.resolve()), sha256_of(act))
    assert recorded(variant="no_rpc") == (None, None)  # nothing ships: make_policy says so
    assert recorded(config="tiny") == (None, None)  # an untrained model was asked for


@pytest.mark.sim
def test_shipped_checkpoint_acts_in_the_simulator():
    from comani.evaluation import run_episode
    from comani.sim import make_env
    from comani.tasks import parse_task_ref

    policy = make_policy()
    task = parse_task_ref("0", "mod")
    env = make_env("mod", camera=True)
    try:
        start = env.reset(task, 0)["eef_pos"].copy()
        result = run_episode(env, policy, task, 0, max_steps=30)
    finally:
        env.close()
    assert result.error is None, result.error
    assert result.steps == 30
    # a trained policy moves the arm (an untrained or broken one typically does not, or NaNs)
    assert np.linalg.norm(result.final_world.eef.pos - start) > 0.01
