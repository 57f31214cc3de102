"""Metrics: record validation, SR_k under both definitions, task-weighted means, Wilson, McNemar,
and the paper's reference rows (recomputed means must match the printed ones)."""

from __future__ import annotations

import math
from dataclasses import replace

import pandas as pd
import pytest

from comani import metrics
from comani.episode_records import EpisodeRecord, record_line
from comani.tasks import CodeId, PaperIndex, Suite, get_task, suite_tasks

SEQ_0 = get_task(Suite.SEQ, PaperIndex(Suite.SEQ, 0))


def _load(tmp_path, records, name="run"):
    return metrics.load_run(metrics.write_run(tmp_path / name, records))


# --------------------------------------------------------------------------------------------
# Wilson and McNemar known values
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("successes", "n", "low", "high"),
    [
        (0, 10, 0.0, 0.2775),  # upper bound z^2 / (n + z^2)
        (5, 10, 0.2366, 0.7634),
        (10, 10, 0.7225, 1.0),
        (1, 30, 0.0059, 0.1667),
    ],
)
def test_wilson_interval_known_values(successes, n, low, high):
    got_low, got_high = metrics.wilson_interval(successes, n)
    assert got_low == pytest.approx(low, abs=1e-4)
    assert got_high == pytest.approx(high, abs=1e-4)


def test_wilson_interval_refuses_impossible_counts():
    with pytest.raises(ValueError, match="at least one episode"):
        metrics.wilson_interval(0, 0)
    with pytest.raises(ValueError, match="between 0 and n"):
        metrics.wilson_interval(11, 10)


@pytest.mark.parametrize(
    ("only_a", "only_b", "p"),
    [
        (1, 6, 0.125),  # 2 * (1 + 7) / 2**7
        (0, 5, 0.0625),  # 2 / 2**5
        (2, 10, 158 / 4096),  # 2 * (1 + 12 + 66) / 2**12
        (3, 3, 1.0),
        (0, 0, 1.0),
        (1, 0, 1.0),  # one episode apart: no evidence at all
    ],
)
def test_mcnemar_exact_known_values(only_a, only_b, p):
    assert metrics.mcnemar_exact(only_a, only_b) == pytest.approx(p)
    assert metrics.mcnemar_exact(only_b, only_a) == pytest.approx(p)


def test_paired_comparison_matches_on_init_state_not_on_order(tmp_path):
    task = get_task(Suite.MOD, PaperIndex(Suite.MOD, 3))
    wins_a = [True] * 8 + [False] * 2
    wins_b = [True, False] * 5
    a = [metrics.synthetic_episode(task, i, policy="a", success=w) for i, w in enumerate(wins_a)]
    b = [metrics.synthetic_episode(task, i, policy="b", success=w) for i, w in enumerate(wins_b)]
    b.append(metrics.synthetic_episode(task, 99, policy="b"))  # no partner in run a
    episodes_a = _load(tmp_path, a, "a")
    episodes_b = _load(tmp_path, list(reversed(b)), "b")
    result = metrics.paired_comparison(episodes_a, episodes_b)
    assert (result.pairs, result.both, result.only_a, result.only_b, result.neither) == (
        10, 4, 4, 1, 1)
    assert (result.unmatched_a, result.unmatched_b) == (0, 1)
    assert result.p_value == pytest.approx(metrics.mcnemar_exact(4, 1))
    assert result.rate_a == pytest.approx(0.8)
    assert result.rate_b == pytest.approx(0.5)


def test_paired_comparison_refuses_runs_without_shared_states(tmp_path):
    mod = _load(tmp_path, metrics.synthetic_run(Suite.MOD, 0.5, episodes_per_task=2), "m")
    act = _load(tmp_path, metrics.synthetic_run(Suite.ACT, 0.5, episodes_per_task=2), "a")
    with pytest.raises(ValueError, match="share no"):
        metrics.paired_comparison(mod, act)


# --------------------------------------------------------------------------------------------
# SR_k: ordered prefix versus final-goal conjunction
# --------------------------------------------------------------------------------------------


def test_ordered_prefix_length():
    assert metrics.ordered_prefix_length([10, 20, 30]) == 3
    assert metrics.ordered_prefix_length([10, 10, 30]) == 3  # same step: non-decreasing
    assert metrics.ordered_prefix_length([10, None, 30]) == 1
    assert metrics.ordered_prefix_length([30, 20, 40]) == 1  # 2 completed before 1
    assert metrics.ordered_prefix_length([None, 20, 30]) == 0


def test_sr_k_definitions_differ_on_crafted_records(tmp_path):
    crafted = [
        # all three in order, but the third step knocked goal 2 over: ordered yes, final no
        ([10, 20, 30], [True, False, True]),
        # step 2 never registered as completed, yet its goal holds at the end: final yes, prefix 1
        ([10, None, 30], [True, True, True]),
        # completed out of order (2 before 1): final yes, prefix 1
        ([30, 20, 40], [True, True, True]),
        # two of three: SR_2 under both views, SR_3 under neither
        ([10, 20, None], [True, True, False]),
    ]
    records = [
        metrics.synthetic_episode(SEQ_0, i, completed_steps=steps, goals_at_end=goals)
        for i, (steps, goals) in enumerate(crafted)
    ]
    episodes = _load(tmp_path, records)
    assert list(metrics.sr_k_ordered_prefix(episodes, 2)) == [True, False, False, True]
    assert list(metrics.sr_k_ordered_prefix(episodes, 3)) == [True, False, False, False]
    assert list(metrics.sr_3_final_goals(episodes)) == [False, True, True, False]
    row = metrics.task_metrics(episodes).iloc[0]
    assert row["sr_2_ordered_prefix"] == pytest.approx(0.5)
    assert row["sr_3_ordered_prefix"] == pytest.approx(0.25)
    assert row["sr_3_final_goals"] == pytest.approx(0.5)
    assert row["pr"] == pytest.approx((3 + 1 + 1 + 2) / 12)


def test_sequence_metrics_are_nan_for_atomic_tasks(tmp_path):
    episodes = _load(tmp_path, metrics.synthetic_run(Suite.MOD, 1.0, episodes_per_task=1))
    table = metrics.task_metrics(episodes)
    assert table["sr"].eq(1.0).all()
    assert table["pr"].isna().all()


# --------------------------------------------------------------------------------------------
# Means over tasks
# --------------------------------------------------------------------------------------------


def test_id_ood_means_weight_tasks_equally(tmp_path):
    win = get_task(Suite.MOD, PaperIndex(Suite.MOD, 0))
    lose = get_task(Suite.MOD, PaperIndex(Suite.MOD, 1))
    records = [metrics.synthetic_episode(win, i) for i in range(10)]
    records += [metrics.synthetic_episode(lose, i, completed_steps=[None]) for i in range(30)]
    episodes = _load(tmp_path, records)
    means = metrics.aggregate_means(metrics.task_metrics(episodes), "sr").set_index("aggregate")
    assert means.loc["mean_id", "value"] == pytest.approx(0.5)  # pooled would be 0.25
    assert (means.loc["mean_id", "tasks"], means.loc["mean_id", "expected"]) == (2, 12)
    assert math.isnan(means.loc["mean_ood", "value"])


def test_id_ood_means_match_the_rates_per_split(tmp_path):
    rates = {i: i / 20 for i in range(18)}  # 20 episodes per task: exact
    episodes = _load(tmp_path, metrics.synthetic_run(Suite.MOD, rates, episodes_per_task=20))
    means = metrics.aggregate_means(metrics.task_metrics(episodes), "sr").set_index("aggregate")
    assert means.loc["mean_id", "value"] == pytest.approx(sum(range(12)) / 12 / 20)
    assert means.loc["mean_ood", "value"] == pytest.approx(sum(range(12, 18)) / 6 / 20)


def test_seq_groups_by_ood_count_from_the_registry(tmp_path):
    # paper seq 0-1 have 0 OOD subtasks, 2-4 have 1, 5 has 2 (Table IV's grouping)
    assert [t.ood_count for t in suite_tasks(Suite.SEQ)] == [0, 0, 1, 1, 1, 2]
    rates = {0: 1.0, 1: 0.5, 2: 0.25, 3: 0.5, 4: 0.75, 5: 0.1}
    episodes = _load(tmp_path, metrics.synthetic_run(Suite.SEQ, rates, episodes_per_task=20))
    means = metrics.aggregate_means(metrics.task_metrics(episodes), "sr_3_ordered_prefix")
    got = dict(zip(means["aggregate"], means["value"], strict=True))
    assert got == pytest.approx({"all": sum(rates.values()) / 6, "ood_0": 0.75, "ood_1": 0.5,
                                 "ood_2": 0.1})


def test_pooled_rates_carry_wilson_intervals(tmp_path):
    episodes = _load(tmp_path, metrics.synthetic_run(Suite.ACT, 0.5, episodes_per_task=10))
    pooled = metrics.pooled_rates(episodes, "acsr").set_index("aggregate")
    assert (pooled.loc["mean_id", "successes"], pooled.loc["mean_id", "episodes"]) == (35, 70)
    low, high = metrics.wilson_interval(15, 30)
    assert (pooled.loc["mean_ood", "low"], pooled.loc["mean_ood", "high"]) == pytest.approx(
        (low, high))


# --------------------------------------------------------------------------------------------
# Records: validation and numbering
# --------------------------------------------------------------------------------------------


def test_record_with_mixed_numbering_is_refused(tmp_path):
    task = get_task(Suite.MOD, PaperIndex(Suite.MOD, 0))  # paper 0 is code 1
    good = metrics.synthetic_episode(task, 0)
    bad = replace(good, code_id=task.paper_index.value)  # the paper index written as the code ID
    with pytest.raises(metrics.RecordError, match=r"episodes.jsonl:2: .*mixes the two numberings"):
        _load(tmp_path, [good, bad])


def test_registry_refuses_bare_integers():
    with pytest.raises(TypeError):
        get_task(Suite.MOD, 3)
    assert PaperIndex(Suite.MOD, 3) != CodeId(Suite.MOD, 3)


def test_records_keep_both_numberings(tmp_path):
    task = get_task(Suite.ACT, CodeId(Suite.ACT, 3))
    episodes = _load(tmp_path, [metrics.synthetic_episode(task, 0)])
    assert (episodes.loc[0, "paper_index"], episodes.loc[0, "code_id"]) == (7, 3)
    assert episodes.loc[0, "split"] == "ood"


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda r: r.pop("init_index"), "lacks required key.*init_index"),
        (lambda r: r["result"].pop("acsr"), "result lacks required key.*acsr"),
        (lambda r: r["result"]["subtasks"].pop(), "must list 3 subtask"),
        (lambda r: r["result"]["subtasks"][0].pop("goal_at_end"), r"subtasks\[0\] lacks"),
        (lambda r: r.update(switch="oracle"), "switch must be 'es' or 'ss'"),
        (lambda r: r.update(paper_index=6), "no task seq:6"),
        (lambda r: r["result"].update(success=1), "success must be true or false"),
    ],
)
def test_invalid_records_name_file_line_and_problem(tmp_path, mutate, message):
    record = metrics.synthetic_episode(SEQ_0, 0).to_dict()  # a broken line is a plain dict
    mutate(record)
    records = [metrics.synthetic_episode(SEQ_0, 1), record]
    with pytest.raises(metrics.RecordError, match=rf"episodes.jsonl:2: .*{message}"):
        _load(tmp_path, records)


def test_extra_keys_are_tolerated(tmp_path):
    record = replace(metrics.synthetic_episode(SEQ_0, 0), extra={"host_note": "lab 2"})
    record.result["acsr_detail"] = {"put": True}
    record.result["subtasks"][0]["progress_trace"] = [0.1, 0.9]
    assert len(_load(tmp_path, [record])) == 1


def test_a_record_survives_reading_and_rewriting(tmp_path):
    record = replace(metrics.synthetic_episode(SEQ_0, 3, switch="ss"), seed=7,
                     extra={"host_note": "lab 2"})
    line = record_line(record)
    (read,) = metrics.write_run(tmp_path / "r", [record]).joinpath("episodes.jsonl").open()
    assert read.rstrip("\n") == line
    again = EpisodeRecord.from_dict(record.to_dict(), "here")
    assert again == record and record_line(again) == line
    assert "host_note" in line and '"seed": 7' in line


def test_bad_json_is_located_but_a_cut_off_last_line_is_skipped(tmp_path):
    good = record_line(metrics.synthetic_episode(SEQ_0, 0))
    cut = record_line(metrics.synthetic_episode(SEQ_0, 1))[:40]
    path = tmp_path / "episodes.jsonl"
    path.write_text(f"{good}\n{cut}")  # killed mid-write
    with pytest.warns(UserWarning, match=r"episodes.jsonl:2: skipping a cut-off last record"):
        assert len(metrics.load_records(path)) == 1
    path.write_text(f"{good}\n{cut}\n{good}\n")
    with pytest.raises(metrics.RecordError, match=r"episodes.jsonl:2: not valid JSON"):
        metrics.load_records(path)


def test_records_from_a_newer_schema_are_refused(tmp_path):
    record = replace(metrics.synthetic_episode(SEQ_0, 0), schema=99)
    with pytest.raises(metrics.RecordError, match="schema 99 is newer"):
        _load(tmp_path, [record])


def test_runner_prefix_disagreements_are_found(tmp_path):
    # subtask 3's goal first held between the completions of 1 and 2: the runner, counting
    # completion order (1, 3, 2), records a prefix of 1; the completed steps give 2
    record = metrics.synthetic_episode(SEQ_0, 0, completed_steps=[10, 30, 20])
    record.result["ordered_prefix"] = 1
    agreeing = metrics.synthetic_episode(SEQ_0, 1)
    agreeing.result["ordered_prefix"] = 3
    episodes = _load(tmp_path, [record, agreeing])
    assert list(episodes["ordered_prefix"]) == [2, 3]
    assert list(metrics.prefix_disagreements(episodes)["init_index"]) == [0]


def test_duplicate_initial_states_are_refused(tmp_path):
    records = [metrics.synthetic_episode(SEQ_0, 4), metrics.synthetic_episode(SEQ_0, 4)]
    with pytest.raises(metrics.RecordError, match="more than once"):
        _load(tmp_path, records)


def test_runs_with_the_same_label_stay_apart(tmp_path):
    a = metrics.write_run(tmp_path / "ckpt_a", metrics.synthetic_run(Suite.ACT, 1.0,
                                                                      episodes_per_task=1))
    b = metrics.write_run(tmp_path / "ckpt_b", metrics.synthetic_run(Suite.ACT, 0.0,
                                                                      episodes_per_task=1))
    episodes = metrics.load_runs([a, b])
    assert set(episodes["run"]) == {"synthetic ES [ckpt_a]", "synthetic ES [ckpt_b]"}


# --------------------------------------------------------------------------------------------
# The paper's reference rows
# --------------------------------------------------------------------------------------------


def _recomputed_means(reference: pd.DataFrame) -> list[tuple[str, str, float, float]]:
    """(row, aggregate, printed, recomputed from the per-task cells) for every printed mean."""
    out = []
    keys = ["table", "method", "variant", "switch", "metric"]
    for key, part in reference.groupby(keys, sort=False):
        suite = Suite(part["suite"].iloc[0])
        cells = part.dropna(subset=["paper_index"]).set_index("paper_index")["value"]
        for aggregate, tasks in metrics.aggregate_groups(suite).items():
            printed = part[part["aggregate"] == aggregate]["value"]
            recomputed = sum(cells[t.paper_index.value] for t in tasks) / len(tasks)
            out.append((" ".join(map(str, key)), aggregate, float(printed.iloc[0]), recomputed))
    return out


def test_reference_tables_have_every_cell():
    reference = metrics.load_reference()
    sizes = reference.groupby(["table", "method", "variant", "switch", "metric"]).size()
    expected = {"II": 20, "III": 12, "IV": 10, "V": 20}  # means + tasks per metric
    for (table, *_), size in sizes.items():
        assert size == expected[table]
    assert set(reference["table"]) == set(expected)


@pytest.mark.parametrize("table", ["II", "III", "V"])
def test_reference_atomic_means_match_the_cells(table):
    # The paper copied these means from its CSV instead of re-averaging the rounded cells, so a
    # recomputed mean may differ by up to 0.05 (cell rounding) + 0.05 (mean rounding).
    for row, aggregate, printed, recomputed in _recomputed_means(metrics.load_reference(table)):
        assert recomputed == pytest.approx(printed, abs=0.1 + 1e-9), (row, aggregate)


def test_reference_sequence_means_match_the_cells():
    for row, aggregate, printed, recomputed in _recomputed_means(metrics.load_reference("IV")):
        assert recomputed == pytest.approx(printed, abs=0.05 + 1e-9), (row, aggregate)


def test_reference_columns_are_paper_indices():
    act = metrics.load_reference("III")
    gp = act[(act["method"] == "GraphPoint") & (act["paper_index"] == 7)]
    assert gp["value"].tolist() == [40.0]  # "OOD-7 (paper 7 / code task 3)": 12/30
    assert "SAM3" in gp["note"].iloc[0]


def test_reference_sr3_definitions_differ_only_for_graphpoint():
    seq = metrics.load_reference("IV")
    cells = seq.pivot_table(index=["method", "switch", "paper_index"], columns="metric",
                            values="value")
    differs = cells[cells["sr_3_final_goals"] != cells["sr_3_ordered_prefix"]]
    assert set(differs.index.get_level_values("method")) == {"GraphPoint"}
    totals = seq[(seq["method"] == "GraphPoint") & (seq["aggregate"] == "all")]
    got = totals.set_index(["switch", "metric"])["value"]
    assert got[("es", "sr_3_final_goals")] == pytest.approx(100 * 61 / 120, abs=0.05)
    assert got[("es", "sr_3_ordered_prefix")] == pytest.approx(100 * 63 / 120, abs=0.05)
    assert got[("ss", "sr_3_final_goals")] == pytest.approx(100 * 46 / 120, abs=0.05)
    assert got[("ss", "sr_3_ordered_prefix")] == pytest.approx(100 * 53 / 120, abs=0.05)


# --------------------------------------------------------------------------------------------
# Switch audit (did self-switching advance too early?)
# --------------------------------------------------------------------------------------------


def test_switch_audit_separates_on_time_early_and_stalled_progress_switches(tmp_path):
    ss = metrics.synthetic_episode(SEQ_0, 0, switch="ss", completed_steps=[90, None, None])
    subtasks = ss.result["subtasks"]
    subtasks[1]["action"] = {"ok": True}  # lifted and carried, goal not reached yet
    subtasks[2]["action"] = {"ok": False}  # never picked up
    ss.result["switch_events"] = [
        {"step": 100, "subtask": 0, "cause": "progress"},
        {"step": 200, "subtask": 1, "cause": "progress"},
        {"step": 300, "subtask": 2, "cause": "progress"},
    ]
    es = metrics.synthetic_episode(SEQ_0, 0, completed_steps=[100, None, None])
    es.result["switch_events"] = [{"step": 100, "subtask": 0, "cause": "goal"},
                                     {"step": 400, "subtask": 1, "cause": "budget"}]
    mod = metrics.synthetic_episode(suite_tasks(Suite.MOD)[0], 0)
    episodes = pd.concat([_load(tmp_path, [ss], "ss"), _load(tmp_path, [es, mod], "es")])
    audit = metrics.switch_audit(episodes).set_index("run")
    assert audit.loc["synthetic SS", ["on time", "early, acting", "early, stalled"]].tolist() \
        == [1, 1, 1]
    assert audit.loc["synthetic ES", ["goal (ES)", "budget", "on time"]].tolist() == [1, 1, 0]
    assert audit.loc["synthetic ES", "episodes"] == 1  # the Mod episode is not a sequence
