"""Training provenance and the leakage guard: checkpoints record the subtask graphs they were
trained on, and evaluating an OOD composition that was trained on is refused by name."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from comani.evaluation import fakes
from comani.tasks import get_task, parse_task_list, suite_tasks
from comani.tasks.ids import PaperIndex
from comani.tasks.leakage import (
    LeakageError,
    find_leakage,
    merge_provenance,
    ood_elsewhere,
    registry_provenance,
    trained_tasks_from_demos,
)
from comani.tasks.vocabulary import Suite
from policies.common.dataset import WindowDataset, write_synthetic_dataset
from policies.common.provenance import (
    checkpoint_provenance,
    dataset_provenance,
    guard,
    sidecar_path,
    training_leakage_warnings,
    write_sidecar,
)
from policies.common.training import TrainConfig, load_checkpoint, train_loop
from policies.graphpoint import MOD_ACT_CHECKPOINT

MOD_ACT_ID = registry_provenance([("mod", "id"), ("act", "id")], "test")
FAKE_POLICY = "comani.evaluation.fakes:make_policy"


def _messages(provenance: dict, suite: str, split: str | None = None) -> list[str]:
    return [str(o) for o in find_leakage(provenance, suite_tasks(suite, split))]


def test_mod_plus_act_training_leaks_into_every_suites_ood() -> None:
    assert _messages(MOD_ACT_ID, "mod") == [
        "Act ID 1 = Mod OOD 13: trained on put/right bowl → stove"]
    assert _messages(MOD_ACT_ID, "act") == [
        "Mod ID 7 = Act OOD 7: trained on put/right cream cheese → stove"]
    assert _messages(MOD_ACT_ID, "seq") == [
        "Act ID 1 = Seq OOD 5 step 2 (Mod OOD 13): trained on put/right bowl → stove"]


def test_one_model_per_suite_is_clean_and_graphs_not_numbers_decide() -> None:
    mod_only = registry_provenance([("mod", "id")], "test")
    assert _messages(mod_only, "mod") == [] and _messages(mod_only, "seq") == []
    act_only = registry_provenance([("act", "id")], "test")
    assert _messages(act_only, "act") == []
    assert _messages(act_only, "mod", "ood") == [
        "Act ID 1 = Mod OOD 13: trained on put/right bowl → stove"]
    # Training on a suite's own OOD task is named without a second label.
    own = {"trained_tasks": registry_provenance([("mod", "ood")], "x")["trained_tasks"][:1]}
    assert _messages(own, "mod") == ["Mod OOD 12: trained on put/on bowl → plate"]


def test_trained_tasks_come_from_the_demo_metadata(tmp_path: Path) -> None:
    tasks = parse_task_list("0,1,3", Suite.ACT)
    path = write_synthetic_dataset(tmp_path / "act.hdf5", tasks, demos_per_task=5, length=12)
    dataset = WindowDataset(path, obs_keys=("actor_points",), n_obs=2, horizon=2)
    entries = trained_tasks_from_demos(dataset.demos)
    assert [(e["suite"], e["paper_index"], e["demos"]) for e in entries] == [
        ("act", 0, 4), ("act", 1, 4), ("act", 3, 4)]  # the train mask keeps 4 of 5
    assert entries[2]["action"] == "rotate" and entries[2]["target"] is None
    # A metadata dict whose graph disagrees with the registry is judged by its graph.
    meta = {"suite": "mod", "paper_index": 0,
            "subtask": {"action": "put", "modifier": "right", "patient": "bowl",
                        "target": "stove"}}
    (entry,) = trained_tasks_from_demos([meta, meta])
    assert entry["modifier"] == "right" and entry["demos"] == 2
    assert _messages({"trained_tasks": [entry]}, "mod", "ood") == [
        "Mod ID 0 = Mod OOD 13: trained on put/right bowl → stove"]


def test_warm_start_inherits_the_earlier_training_data() -> None:
    act = registry_provenance([("act", "id")], "x")
    mod = {"trained_tasks": registry_provenance([("mod", "id")], "x")["trained_tasks"],
           "datasets": [{"path": "mod.hdf5", "sha256": "ab"}]}
    merged = merge_provenance({**act, "datasets": []}, mod)
    assert len(merged["trained_tasks"]) == 12 + 7
    assert merged["datasets"] == mod["datasets"]
    unknown = merge_provenance({**act, "datasets": []}, None)
    assert "unknown" in unknown["incomplete"]


def test_train_warns_about_tasks_that_are_ood_elsewhere(tmp_path: Path) -> None:
    act = write_synthetic_dataset(tmp_path / "act.hdf5", parse_task_list("0,1,8", Suite.ACT),
                                  demos_per_task=1, length=4)
    (warning,) = training_leakage_warnings([act])  # OOD Act 8 is skipped, as the loader does
    assert warning == "Act ID 1 = Mod OOD 13, Seq OOD 5 step 2 (put/right bowl → stove)"
    mod = write_synthetic_dataset(tmp_path / "mod.hdf5", suite_tasks("mod", "id"),
                                  demos_per_task=1, length=4)
    assert training_leakage_warnings([mod]) == [
        "Mod ID 7 = Act OOD 7 (put/right cream cheese → stove)"]
    assert ood_elsewhere(registry_provenance([("act", "id")], "x"))[0].startswith("Act ID 1")


class _Regression(torch.nn.Module):
    code_version = 1

    def __init__(self) -> None:
        super().__init__()
        self.linear = torch.nn.Linear(1, 1)

    def compute_loss(self, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        loss = (self.linear(batch["x"]) - 1).pow(2).mean()
        return loss, {}


class _DemoDataset(torch.utils.data.Dataset):
    """Toy samples over a real dataset's demo list (what the provenance hook reads)."""

    def __init__(self, path: Path) -> None:
        window = WindowDataset(path, obs_keys=("actor_points",), n_obs=2, horizon=2)
        self.demos, self.paths = window.demos, window.paths
        self.source_datasets = window.source_datasets

    def __len__(self) -> int:
        return 8

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {"x": torch.ones(1)}


def test_a_dataset_inside_the_checkout_is_recorded_relative_to_it(tmp_path: Path,
                                                                 monkeypatch) -> None:
    """A shipped checkpoint names its data as ``datasets/mod.hdf5``, not the trainer's absolute
    path (records name checkpoints the same way); the hash still identifies the file."""
    from comani import paths
    from comani.provenance import sha256_of

    monkeypatch.setattr(paths, "REPO_ROOT", tmp_path.resolve())
    mod = write_synthetic_dataset(tmp_path / "datasets" / "mod.hdf5",
                                  parse_task_list("6", Suite.MOD), demos_per_task=2, length=6)
    provenance = dataset_provenance(_DemoDataset(mod))
    assert provenance is not None
    assert provenance["datasets"] == [{"path": "datasets/mod.hdf5",
                                       "sha256": sha256_of(mod)}]
    from policies.common.pack import write_pack

    pack = write_pack([mod], tmp_path / "datasets" / "mod.pack.hdf5", text_encoder="fake")
    assert [s["path"] for s in pack.sources] == ["datasets/mod.hdf5"]  # the pack's header too
    assert dataset_provenance(_DemoDataset(pack.path))["datasets"] == provenance["datasets"]


def test_paths_outside_the_checkout_are_stored_relative_to_the_working_directory(
        tmp_path: Path, monkeypatch) -> None:
    """An installed CoMani (or another checkout's code) run from a project folder stores that
    folder's files as the project names them, not as the machine's absolute paths."""
    from comani.paths import portable_path

    project, elsewhere = tmp_path / "project", tmp_path / "elsewhere"
    (project / "runs").mkdir(parents=True)
    monkeypatch.chdir(project)
    assert portable_path(project / "runs" / "w.pt") == "runs/w.pt"
    assert portable_path("runs/w.pt") == "runs/w.pt"
    assert portable_path(elsewhere / "w.pt") == str((elsewhere / "w.pt").resolve())
    assert portable_path(Path(__file__)) == "tests/test_leakage.py"  # the checkout comes first


def test_every_checkpoint_records_its_training_tasks_and_data_hashes(tmp_path: Path) -> None:
    from comani.evaluation.records import sha256_of

    mod = write_synthetic_dataset(tmp_path / "mod.hdf5", parse_task_list("6,7", Suite.MOD),
                                  demos_per_task=2, length=6)
    cfg = TrainConfig(steps=2, batch_size=4, warmup_steps=0, save_every=1, log_every=1)
    first = train_loop(_Regression(), _DemoDataset(mod), cfg, tmp_path / "a", policy="toy",
                       config={}, dataset_hash="h")
    provenance = load_checkpoint(first.checkpoint)["provenance"]
    assert [(t["suite"], t["paper_index"]) for t in provenance["trained_tasks"]] == [
        ("mod", 6), ("mod", 7)]
    assert provenance["datasets"] == [{"path": str(mod.resolve()), "sha256": sha256_of(mod)}]
    assert checkpoint_provenance(tmp_path / "a") == provenance  # a run directory: its latest
    act = write_synthetic_dataset(tmp_path / "act.hdf5", parse_task_list("1", Suite.ACT),
                                  demos_per_task=2, length=6)
    warm = train_loop(_Regression(), _DemoDataset(act), cfg, tmp_path / "b", policy="toy",
                      config={}, dataset_hash="h2", init_from=load_checkpoint(first.checkpoint))
    merged = load_checkpoint(warm.checkpoint)["provenance"]
    assert {(t["suite"], t["paper_index"]) for t in merged["trained_tasks"]} == {
        ("act", 1), ("mod", 6), ("mod", 7)}
    with pytest.raises(LeakageError, match="Mod ID 7 = Act OOD 7: trained on"):
        guard("toy", warm.checkpoint, suite_tasks("act"))
    assert dataset_provenance(object()) is None  # toy datasets: training data unknown


def test_shipped_checkpoint_is_refused_on_mod_ood_with_the_overlap_named() -> None:
    with pytest.raises(LeakageError) as caught:
        guard("graphpoint", MOD_ACT_CHECKPOINT, suite_tasks("mod", "ood"))
    message = str(caught.value)
    assert "Act ID 1 = Mod OOD 13: trained on put/right bowl → stove" in message
    assert "--allow-leakage" in message and "\n" not in message
    sidecar = json.loads(sidecar_path(MOD_ACT_CHECKPOINT).read_text())
    assert "reconstructed" in sidecar["provenance"]
    assert guard("graphpoint", MOD_ACT_CHECKPOINT, suite_tasks("mod", "id"))["leakage"] == {}
    allowed = guard("graphpoint", MOD_ACT_CHECKPOINT, suite_tasks("seq"), allow_leakage=True)
    assert list(allowed["leakage"]) == ["5"] and allowed["training_data"] == "known"


def test_sidecar_only_vouches_for_the_file_it_was_written_for(tmp_path: Path) -> None:
    checkpoint = tmp_path / "weights.bin"
    checkpoint.write_bytes(b"not a torch file")
    write_sidecar(checkpoint, MOD_ACT_ID)
    assert checkpoint_provenance(checkpoint) == MOD_ACT_ID
    checkpoint.write_bytes(b"retrained")
    assert checkpoint_provenance(checkpoint) is None
    assert guard("my_pkg:make", checkpoint, suite_tasks("mod"))["training_data"] == "unknown"
    assert guard("remote", None, suite_tasks("mod"))["training_data"] == "unknown"
    assert guard("scripted", None, suite_tasks("mod"))["training_data"] == "none"


def _leaky_checkpoint(tmp_path: Path) -> Path:
    checkpoint = tmp_path / "ckpt" / "leaky.pt"
    checkpoint.parent.mkdir()
    shutil.copyfile(__file__, checkpoint)  # any bytes: the fake policy ignores them
    write_sidecar(checkpoint, MOD_ACT_ID)
    return checkpoint


def test_evaluate_refuses_before_the_first_episode_and_marks_allowed_runs(
        tmp_path: Path) -> None:
    from comani.evaluation.runner import evaluate

    checkpoint = _leaky_checkpoint(tmp_path)
    common = {"tasks": "12,13", "trials": 1, "checkpoint": str(checkpoint), "progress": False,
              "env_factory": fakes.make_env, "episode_fn": fakes.run_episode}
    with pytest.raises(LeakageError, match="Act ID 1 = Mod OOD 13"):
        evaluate(FAKE_POLICY, "mod", out_dir=tmp_path / "refused", **common)
    assert not (tmp_path / "refused").exists()
    evaluate(FAKE_POLICY, "mod", out_dir=tmp_path / "run", allow_leakage=True, **common)
    records = [json.loads(line) for line in (tmp_path / "run" / "episodes.jsonl").open()]
    leak = {r["paper_index"]: r["leakage"] for r in records}
    assert leak == {12: [], 13: ["Act ID 1 = Mod OOD 13: trained on put/right bowl → stove"]}
    assert all(r["allow_leakage"] and r["training_data"] == "known" for r in records)
    trained_on = records[0]["trained_on"]
    assert trained_on["tasks"][:2] == ["mod:0", "mod:1"] and "act:1" in trained_on["tasks"]
    assert trained_on["reconstructed"] is True


def test_cli_prints_the_refusal_as_one_line(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    from cli.main import main

    code = main(["evaluate", "--policy", FAKE_POLICY, "--suite", "seq", "--tasks", "5",
                 "-n", "1", "--checkpoint", str(_leaky_checkpoint(tmp_path)),
                 "--out", str(tmp_path / "run"), "--no-progress",
                 "--env-factory", "comani.evaluation.fakes:make_env",
                 "--episode-fn", "comani.evaluation.fakes:run_episode"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert err.startswith("Error: refusing to evaluate OOD tasks") and "Seq OOD 5 step 2" in err
    assert get_task("seq", PaperIndex(Suite.SEQ, 5)).ood_count == 2


def test_tables_mark_leaked_cells_and_label_unknown_training_data(tmp_path: Path) -> None:
    from comani import metrics, tables

    leaky = [replace(record, training_data="known", allow_leakage=True,
                     leakage=["Act ID 1 = Mod OOD 13: trained on put/right bowl → stove"]
                     if record.paper_index == 13 else [])
             for record in metrics.synthetic_run("mod", 1.0, episodes_per_task=2,
                                                 policy="graphpoint")]
    remote = [replace(record, training_data="unknown", allow_leakage=False, leakage=[])
              for record in metrics.synthetic_run("mod", 0.5, episodes_per_task=2,
                                                  policy="remote")]
    episodes = metrics.load_runs([metrics.write_run(tmp_path / "a", leaky),
                                  metrics.write_run(tmp_path / "b", remote)])
    table = tables.build_table(episodes, Suite.MOD)
    ours, theirs = table.rows
    by_key = {(c.paper_index, c.aggregate): cell
              for c, cell in zip(table.columns, ours.cells, strict=True)}
    marked = {key for key, cell in by_key.items() if cell.leaked}
    assert marked == {(13, None), (None, "mean_ood")}
    assert by_key[(13, None)].text() == "100.0†" and by_key[(12, None)].text() == "100.0"
    assert tables.LEAKAGE_FOOTNOTE in table.notes
    assert theirs.label.endswith("(training data unknown)") and not any(
        c.leaked for c in theirs.cells)
    latex = tables.to_latex(table)
    assert r"100.0$^{\dagger}$" in latex and r"\par $^{\dagger}$ run with --allow-leakage" in latex
    assert "(training data unknown)" in latex
    (terminal,) = tables.to_rich(table)
    assert terminal.row_count == 2


def test_comani_train_warns_and_its_checkpoint_carries_provenance(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cli.main import main

    data = write_synthetic_dataset(tmp_path / "act.hdf5", parse_task_list("1,3", Suite.ACT),
                                   demos_per_task=2, length=12)
    code = main(["train", "--policy", "graphpoint", "--data", str(data), "--config", "tiny",
                 "--steps", "1", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "warning: the data trains Act ID 1 = Mod OOD 13, Seq OOD 5 step 2" in err
    with pytest.raises(LeakageError, match="Act ID 1 = Mod OOD 13"):
        guard("graphpoint", tmp_path / "run", suite_tasks("mod", "ood"))


def test_exclude_ood_anywhere_trains_a_model_every_suite_can_evaluate(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The paper's per-suite models each train on a composition another suite holds out;
    ``--exclude-ood-anywhere`` leaves exactly those demos out, and the guard then passes."""
    from cli.main import main
    from policies.common.dataset import WindowDataset

    data = write_synthetic_dataset(tmp_path / "act.hdf5", parse_task_list("0,1,3", Suite.ACT),
                                   demos_per_task=2, length=12)
    kept = WindowDataset(data, obs_keys=(), split=None, exclude_ood_anywhere=True)
    assert sorted({d.paper_index for d in kept.demos}) == [0, 3]
    assert {d.paper_index for d in kept.excluded} == {1} and len(kept.excluded) == 2
    assert len(WindowDataset(data, obs_keys=(), split=None).demos) == 6
    code = main(["train", "--policy", "graphpoint", "--data", str(data), "--config", "tiny",
                 "--steps", "1", "--out", str(tmp_path / "run"), "--exclude-ood-anywhere"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "leaving out Act ID 1 = Mod OOD 13" in err and "warning" not in err
    guard("graphpoint", tmp_path / "run", suite_tasks("mod", "ood"))  # no overlap: no refusal
    from comani.provenance import checkpoint_provenance
    trained = checkpoint_provenance(tmp_path / "run")["trained_tasks"]
    assert sorted(e["paper_index"] for e in trained) == [0, 3]


# -- perception version: a model's points must mean what this CoMani's perception makes ----------

def _perceived_by(path: Path, version: int, spec: str = "oracle") -> Path:
    """``path`` (a synthetic dataset) marked as perceived by perception ``version``, ``spec``."""
    import h5py

    with h5py.File(path, "r+") as handle:
        env_args = json.loads(handle["data"].attrs["env_args"])
        handle["data"].attrs["env_args"] = json.dumps(
            {**env_args, "perception": {"version": version, "spec": spec}})
    return path


def test_a_model_trained_on_another_perceptions_points_is_refused(tmp_path: Path) -> None:
    from comani.provenance import PerceptionMismatchError
    from comani.sim.perception_spec import PERCEPTION_VERSION

    cfg = TrainConfig(steps=1, batch_size=4, warmup_steps=0, save_every=1, log_every=1)

    def trained(name: str, version: int) -> Path:
        data = _perceived_by(write_synthetic_dataset(
            tmp_path / f"{name}.hdf5", parse_task_list("0", Suite.MOD), demos_per_task=2,
            length=6), version)
        return train_loop(_Regression(), _DemoDataset(data), cfg, tmp_path / name,
                          policy="toy", config={}, dataset_hash=name).checkpoint

    current = trained("current", PERCEPTION_VERSION)
    stale = trained("stale", PERCEPTION_VERSION - 1)
    entry = load_checkpoint(current)["provenance"]["datasets"][0]
    assert entry["perception_version"] == PERCEPTION_VERSION
    assert "perception_mismatch" not in guard("toy", current, suite_tasks("mod"))["trained_on"]
    with pytest.raises(PerceptionMismatchError) as caught:
        guard("toy", stale, suite_tasks("mod", "id"))
    message = str(caught.value)
    assert f"perception v{PERCEPTION_VERSION - 1}, this CoMani perceives with " \
           f"v{PERCEPTION_VERSION}" in message
    assert "--allow-perception-mismatch" in message and "\n" not in message
    allowed = guard("toy", stale, suite_tasks("mod", "id"), allow_perception_mismatch=True)
    assert f"perception v{PERCEPTION_VERSION - 1}" in allowed["trained_on"]["perception_mismatch"]
    # a file that does not say (perception v1 data, synthetic data) passes unremarked
    unknown = write_synthetic_dataset(tmp_path / "unknown.hdf5", parse_task_list("0", Suite.MOD),
                                      demos_per_task=2, length=6)
    assert "perception_version" not in dataset_provenance(_DemoDataset(unknown))["datasets"][0]


def test_packs_keep_the_perception_version_and_train_warns_about_stale_files(
        tmp_path: Path) -> None:
    from comani.sim.perception_spec import PERCEPTION_VERSION
    from policies.common.pack import write_pack
    from policies.common.provenance import training_perception_warnings

    def dataset(name: str, version: int) -> Path:
        return _perceived_by(write_synthetic_dataset(
            tmp_path / f"{name}.hdf5", parse_task_list("0,1", Suite.MOD), demos_per_task=3,
            length=12), version)

    stale = dataset("stale", PERCEPTION_VERSION - 1)
    current = dataset("current", PERCEPTION_VERSION)
    pack = write_pack([stale], tmp_path / "stale.pack.hdf5", text_encoder="fake").path
    sources = WindowDataset(pack, obs_keys=("actor_points",), n_obs=2,
                            horizon=2).source_datasets()
    assert [s["perception_version"] for s in sources] == [PERCEPTION_VERSION - 1]
    assert training_perception_warnings([current]) == []
    for path in (stale, pack):
        (line,) = training_perception_warnings([path])
        assert line.startswith(str(path)) and f"perception v{PERCEPTION_VERSION - 1}" in line


def test_points_perceived_every_k_steps_are_recorded_and_train_warns(tmp_path: Path) -> None:
    """``comani generate --points-every K`` carries points between perceived steps: the file
    says so (only then), packs and checkpoints keep it, and training warns once per file."""
    import h5py

    from comani.datagen.simgen import env_args
    from comani.sim.perception_spec import PERCEPTION_VERSION
    from policies.common.pack import write_pack
    from policies.common.provenance import training_cadence_warnings

    assert "perceived_every" not in env_args(Suite.MOD, 128)["perception"]
    assert env_args(Suite.MOD, 128, points_every=5)["perception"]["perceived_every"] == 5
    every, exact = (write_synthetic_dataset(tmp_path / f"{name}.hdf5",
                                            parse_task_list("0,1", Suite.MOD), demos_per_task=3,
                                            length=12) for name in ("every5", "exact"))
    for path, k in ((every, 5), (exact, 1)):
        with h5py.File(path, "r+") as handle:
            handle["data"].attrs["env_args"] = json.dumps(
                env_args(Suite.MOD, 128, points_every=k))
    pack = write_pack([every], tmp_path / "every5.pack.hdf5", text_encoder="fake").path
    sources = WindowDataset(pack, obs_keys=("actor_points",), n_obs=2,
                            horizon=2).source_datasets()
    assert [s["perceived_every"] for s in sources] == [5]
    assert [s["perception_version"] for s in sources] == [PERCEPTION_VERSION]
    assert training_cadence_warnings([exact]) == []
    for path in (every, pack):
        (line,) = training_cadence_warnings([path])
        assert line.startswith(str(path)) and "every 5 steps" in line


def test_cli_refuses_a_stale_perception_checkpoint_in_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cli.main import main

    checkpoint = tmp_path / "old.pt"
    shutil.copyfile(__file__, checkpoint)  # any bytes: the fake policy ignores them
    write_sidecar(checkpoint, {**registry_provenance([("mod", "id")], "test"),
                               "datasets": [{"path": "datasets/mod.hdf5", "sha256": "0" * 64,
                                             "perception_version": 1}]})
    args = ["evaluate", "--policy", FAKE_POLICY, "--suite", "mod", "--tasks", "0", "-n", "1",
            "--checkpoint", str(checkpoint), "--no-progress",
            "--env-factory", "comani.evaluation.fakes:make_env",
            "--episode-fn", "comani.evaluation.fakes:run_episode"]
    assert main([*args, "--out", str(tmp_path / "refused")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "perception v1" in err
    assert not (tmp_path / "refused").exists()
    assert main([*args, "--out", str(tmp_path / "run"), "--allow-perception-mismatch"]) == 0
    (record,) = [json.loads(line) for line in (tmp_path / "run" / "episodes.jsonl").open()]
    assert "perception v1" in record["trained_on"]["perception_mismatch"]


def _episode_perceived(env, policy, task, init_index, *, perception=None, **kwargs):
    """The fake rollout, taking the ``--perception`` setting the real one installs."""
    return fakes.run_episode(env, policy, task, init_index, **kwargs)


def test_a_model_is_evaluated_as_its_training_points_were_perceived(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Data generated with ``--perception`` says so; the model carries it; ``comani evaluate``
    perceives with it unless told otherwise, and refuses to guess between two."""
    from cli.main import main
    from comani.sim.perception_spec import PERCEPTION_VERSION

    cfg = TrainConfig(steps=1, batch_size=4, warmup_steps=0, save_every=1, log_every=1)
    spec = "refresh:share=0.5 decimate:mm=1"

    def dataset(name: str, perceived: str) -> Path:
        return _perceived_by(write_synthetic_dataset(
            tmp_path / f"{name}.hdf5", parse_task_list("0", Suite.MOD), demos_per_task=2,
            length=6), PERCEPTION_VERSION, perceived)

    checkpoint = train_loop(_Regression(), _DemoDataset(dataset("v3", spec)), cfg,
                            tmp_path / "train", policy="toy", config={},
                            dataset_hash="v3").checkpoint
    (entry,) = load_checkpoint(checkpoint)["provenance"]["datasets"]
    assert entry["perception_spec"] == spec

    def evaluate(name: str, *extra: str) -> int:
        return main(["evaluate", "--policy", FAKE_POLICY, "--suite", "mod", "--tasks", "0",
                     "-n", "1", "--checkpoint", str(checkpoint), "--no-progress",
                     "--env-factory", "comani.evaluation.fakes:make_env",
                     "--episode-fn", "tests.test_leakage:_episode_perceived",
                     "--out", str(tmp_path / name), *extra])

    def perceived(name: str) -> str:
        return json.loads((tmp_path / name / "run.json").read_text())["perception"]

    assert evaluate("as-trained") == 0 and perceived("as-trained") == spec
    assert evaluate("stressed", "--perception", "oracle") == 0
    assert perceived("stressed") == "oracle"
    # two files perceived differently: the evaluator does not pick one
    write_sidecar(checkpoint, {**checkpoint_provenance(checkpoint), "datasets": [
        dict(entry), {**entry, "path": "other.hdf5", "perception_spec": "oracle"}]})
    capsys.readouterr()
    assert evaluate("mixed") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--perception" in err and repr(spec) in err
    assert not (tmp_path / "mixed").exists()
