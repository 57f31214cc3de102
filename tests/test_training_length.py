"""A model trained shorter than planned is named so wherever its numbers appear: checkpoints
record the named config they followed, every evaluation record the length trained (warm starts
added up), and tables label the row and say why it is not a result."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from comani.episode_records import shortfall
from comani.evaluation import fakes
from comani.provenance import training_length
from comani.tasks import PaperIndex, Suite, get_task
from policies.baselines.spec import get_spec
from policies.common.dataset import write_synthetic_dataset

FAKE_POLICY = "comani.evaluation.fakes:make_policy"


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tasks = [get_task(Suite.MOD, PaperIndex(Suite.MOD, i)) for i in (0, 2)]
    path = tmp_path_factory.mktemp("training_length") / "synthetic.hdf5"
    return write_synthetic_dataset(path, tasks, demos_per_task=2, length=24)


def test_the_recipe_is_recorded_and_warm_starts_add_up(dataset_path: Path, tmp_path: Path) -> None:
    spec = get_spec("cbf")
    recipe = spec.presets()["tiny"].steps
    first = spec.train(dataset_path, config="tiny", steps=2, out_dir=tmp_path / "first")
    assert torch.load(first, weights_only=True)["recipe"] == {"config": "tiny", "steps": recipe}
    assert json.loads((tmp_path / "first" / "run.json").read_text())["recipe"]["steps"] == recipe
    length = training_length(tmp_path / "first")  # a run directory: its latest checkpoint
    assert length == {"steps": 2, "step": 2, "run_steps": 2, "config": "tiny",
                      "recipe_steps": recipe}
    assert shortfall({"training": length}) == f"trained 2 steps, tiny's recipe is {recipe}"

    second = spec.train(dataset_path, config="tiny", steps=recipe - 2, out_dir=tmp_path / "second",
                        init_from=first)
    assert training_length(second)["steps"] == recipe  # 2 + (recipe - 2): trained to length
    assert shortfall({"training": training_length(second)}) is None


def test_a_run_that_stopped_before_its_planned_steps_is_under_trained(tmp_path: Path) -> None:
    cut = tmp_path / "step_000300.pt"  # what a killed or time-limited run leaves behind
    torch.save({"step": 300, "train_config": {"steps": 1000}, "init_from": None}, cut)
    assert shortfall({"training": training_length(cut)}) == (
        "its training stopped at step 300 of 1,000")
    assert training_length(tmp_path / "missing.pt") is None
    assert shortfall(None) is None and shortfall({"tasks": []}) is None  # records that say nothing


def test_records_and_tables_say_under_trained(dataset_path: Path, tmp_path: Path) -> None:
    from comani import metrics, tables
    from comani.evaluation.runner import evaluate

    short = get_spec("cbf").train(dataset_path, config="tiny", steps=3, out_dir=tmp_path / "run")
    evaluate(FAKE_POLICY, "mod", tasks="0,2", trials=1, checkpoint=str(short), progress=False,
             out_dir=tmp_path / "eval", env_factory=fakes.make_env, episode_fn=fakes.run_episode)
    records = [json.loads(line) for line in (tmp_path / "eval" / "episodes.jsonl").open()]
    assert {r["trained_on"]["training"]["steps"] for r in records} == {3}

    full = [replace(record, training_data="known", trained_on={"training": {
        "steps": 20, "step": 20, "run_steps": 20, "config": "tiny", "recipe_steps": 20}})
        for record in metrics.synthetic_run("mod", 1.0, episodes_per_task=1, policy="cbf")]
    episodes = metrics.load_runs([tmp_path / "eval", metrics.write_run(tmp_path / "full", full)])
    table = tables.build_table(episodes, Suite.MOD)
    short_row, full_row = table.rows
    assert short_row.label.endswith("(under-trained)") and "under-trained" not in full_row.label
    (note,) = [n for n in table.notes if "(under-trained)" in n]
    assert "trained 3 steps, tiny's recipe is 20" in note and "not a result" in note
    assert note in tables.to_latex(table).replace(r"\par ", "")


def test_evaluate_says_so_when_it_starts_from_a_short_model(
        dataset_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cli.main import main

    short = get_spec("cbf").train(dataset_path, config="tiny", steps=3, out_dir=tmp_path / "run")
    code = main(["evaluate", "--policy", FAKE_POLICY, "--suite", "mod", "--tasks", "0", "-n", "1",
                 "--checkpoint", str(short), "--out", str(tmp_path / "eval"), "--no-progress",
                 "--env-factory", "comani.evaluation.fakes:make_env",
                 "--episode-fn", "comani.evaluation.fakes:run_episode"])
    out = " ".join(capsys.readouterr().out.split())
    assert code == 0 and "under-trained: trained 3 steps, tiny's recipe is 20" in out
