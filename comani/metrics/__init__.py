"""CoMani metrics: episode records in, per-task rates, ID/OOD means and paired tests out.

Conventions, all as in the paper: rates are fractions in [0, 1] (tables turn them into
percentages); a mean over tasks weights every task equally (not every episode); CoMani-Seq's two
SR_3 definitions are kept apart by name (:func:`sr_k_ordered_prefix`, :func:`sr_3_final_goals`).

The package's parts: :mod:`~comani.metrics.loading` (records to validated rows),
:mod:`~comani.metrics.rates` (per-episode definitions, per-task rates, means over tasks),
:mod:`~comani.metrics.statistics` (Wilson intervals, exact McNemar),
:mod:`~comani.metrics.failures` (why episodes failed, from the checkers' verdicts),
:mod:`~comani.metrics.reference` (the paper's published tables, package data) and
:mod:`~comani.metrics.synthetic` (runs with exact rates for tests and demos). The record format
itself is :mod:`comani.episode_records`.
"""

from comani.episode_records import RecordError
from comani.metrics.failures import classify_failure, failure_counts, top_reasons
from comani.metrics.loading import (
    ERROR_COLUMNS,
    PROTOCOL_BUDGET,
    PROTOCOL_WORLD,
    load_error_records,
    load_records,
    load_run,
    load_runs,
    parse_error_record,
    parse_record,
    run_label,
)
from comani.metrics.rates import (
    ATOMIC_AGGREGATES,
    BINARY_METRICS,
    SEQ_AGGREGATES,
    SWITCH_OUTCOMES,
    TASK_METRICS,
    aggregate_groups,
    aggregate_means,
    aggregate_names,
    classify_switches,
    ordered_prefix_length,
    prefix_disagreements,
    progress,
    sr_3_final_goals,
    sr_k_ordered_prefix,
    switch_audit,
    task_metrics,
)
from comani.metrics.reference import load_reference
from comani.metrics.statistics import (
    PairedComparison,
    mcnemar_exact,
    paired_comparison,
    pooled_rates,
    wilson_interval,
)
from comani.metrics.synthetic import synthetic_episode, synthetic_run, write_run

__all__ = [
    "ATOMIC_AGGREGATES", "BINARY_METRICS", "ERROR_COLUMNS", "PROTOCOL_BUDGET", "PROTOCOL_WORLD",
    "SEQ_AGGREGATES", "SWITCH_OUTCOMES",
    "TASK_METRICS", "PairedComparison", "RecordError", "aggregate_groups", "aggregate_means",
    "aggregate_names", "classify_failure", "classify_switches", "failure_counts",
    "load_error_records", "load_records",
    "load_reference", "load_run", "load_runs", "mcnemar_exact", "ordered_prefix_length",
    "paired_comparison", "parse_error_record", "parse_record", "pooled_rates",
    "prefix_disagreements", "progress", "run_label", "sr_3_final_goals", "sr_k_ordered_prefix",
    "switch_audit", "synthetic_episode", "synthetic_run", "task_metrics", "top_reasons",
    "wilson_interval",
    "write_run",
]
