"""Uncertainty and paired tests: Wilson intervals of pooled rates, exact McNemar on shared
initial states."""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import pandas as pd

from comani.errors import CoManiValueError
from comani.metrics.rates import aggregate_groups, sr_3_final_goals, sr_k_ordered_prefix
from comani.tasks import Suite


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial rate: sane at 0/n and n/n, unlike the normal one."""
    if n <= 0:
        raise ValueError("a rate needs at least one episode (n >= 1)")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be between 0 and n={n}, got {successes}")
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / n
    denominator = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z / denominator * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


def pooled_rates(episodes: pd.DataFrame, metric: str = "sr") -> pd.DataFrame:
    """Per run and aggregate group: successes/episodes pooled over tasks, with a Wilson 95% CI.

    With the same number of episodes per task (the paper's protocol) the pooled rate equals the
    task-weighted mean, so the interval belongs to the numbers in the table.
    """
    flags = {"sr": episodes["success"], "acsr": episodes["acsr"],
             "sr_2_ordered_prefix": sr_k_ordered_prefix(episodes, 2),
             "sr_3_ordered_prefix": sr_k_ordered_prefix(episodes, 3),
             "sr_3_final_goals": sr_3_final_goals(episodes)}
    if metric not in flags:
        raise CoManiValueError(f"a Wilson interval needs a binary metric: {', '.join(flags)}")
    hit = flags[metric].astype(bool)
    rows = []
    for (run, suite_name), part in episodes.groupby(["run", "suite"], sort=False):
        for name, tasks in aggregate_groups(Suite(suite_name)).items():
            wanted = {t.paper_index.value for t in tasks}
            mask = part["paper_index"].isin(wanted)
            n, k = int(mask.sum()), int(hit[part.index][mask].sum())
            if n:
                low, high = wilson_interval(k, n)
                rows.append({"run": run, "suite": suite_name, "aggregate": name, "metric": metric,
                             "successes": k, "episodes": n, "rate": k / n,
                             "low": low, "high": high})
    return pd.DataFrame(rows)


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value from the discordant pair counts.

    Under the null, each discordant pair favours A or B with probability 1/2, so the p-value is
    the two-sided binomial tail of ``min(only_a, only_b)`` in ``only_a + only_b`` fair flips.
    """
    if only_a < 0 or only_b < 0:
        raise ValueError("discordant counts cannot be negative")
    n = only_a + only_b
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2**n
    return min(1.0, 2 * tail)


@dataclass(frozen=True)
class PairedComparison:
    """Outcome of two runs on the same initial states (matched on suite, code ID, init index)."""

    run_a: str
    run_b: str
    metric: str
    pairs: int
    both: int
    only_a: int
    only_b: int
    neither: int
    unmatched_a: int
    unmatched_b: int
    p_value: float

    @property
    def rate_a(self) -> float:
        return (self.both + self.only_a) / self.pairs

    @property
    def rate_b(self) -> float:
        return (self.both + self.only_b) / self.pairs

    def summary(self) -> str:
        return (
            f"{self.run_a} vs {self.run_b} ({self.metric}, {self.pairs} paired episodes): "
            f"{100 * self.rate_a:.1f}% vs {100 * self.rate_b:.1f}%; only A {self.only_a}, only B "
            f"{self.only_b}; exact McNemar p = {self.p_value:.3g}"
        )


def paired_comparison(a: pd.DataFrame, b: pd.DataFrame, metric: str = "sr") -> PairedComparison:
    """Compare two runs episode by episode on the initial states both evaluated."""
    column = {"sr": "success", "acsr": "acsr", "sr_3_final_goals": "final_goals"}.get(metric)
    prefix_k = {"sr_2_ordered_prefix": 2, "sr_3_ordered_prefix": 3}.get(metric)
    if column is None and prefix_k is None:
        raise CoManiValueError(f"cannot pair on {metric!r}; use a binary metric such as sr or acsr")
    names = []
    for frame in (a, b):
        runs = frame["run"].unique()
        if len(runs) != 1:
            raise CoManiValueError(f"paired_comparison takes one run per side, got {list(runs)}")
        names.append(str(runs[0]))
    key = ["suite", "code_id", "init_index"]
    if "scenes" in a and "scenes" in b:
        # trial k means initial state k of a scene set: episodes of two sets are not pairs
        key.append("scenes")

    def outcome(frame: pd.DataFrame) -> pd.DataFrame:
        hit = frame[column] if column else sr_k_ordered_prefix(frame, prefix_k)
        return frame[key].assign(hit=hit.astype(bool).to_numpy())

    merged = outcome(a).merge(outcome(b), on=key, how="outer", suffixes=("_a", "_b"),
                              indicator=True)
    paired = merged[merged["_merge"] == "both"]
    if paired.empty:
        sets = sorted(set(a.get("scenes", ())) | set(b.get("scenes", ())))
        shared = a[key[:3]].merge(b[key[:3]], on=key[:3])  # the same trials, other scenes?
        if len(shared) and len(sets) > 1:
            raise CoManiValueError(
                f"{names[0]!r} and {names[1]!r} started from different initial states (scene "
                f"sets {', '.join(sets)}); a paired test needs runs of the same scene set")
        raise CoManiValueError(
            f"{names[0]!r} and {names[1]!r} share no (suite, code_id, init_index) episode; "
            "compare runs evaluated on the same suite and initial states"
        )
    hit_a, hit_b = paired["hit_a"].astype(bool), paired["hit_b"].astype(bool)
    only_a, only_b = int((hit_a & ~hit_b).sum()), int((~hit_a & hit_b).sum())
    return PairedComparison(
        run_a=names[0], run_b=names[1], metric=metric, pairs=len(paired),
        both=int((hit_a & hit_b).sum()), only_a=only_a, only_b=only_b,
        neither=int((~hit_a & ~hit_b).sum()),
        unmatched_a=int((merged["_merge"] == "left_only").sum()),
        unmatched_b=int((merged["_merge"] == "right_only").sum()),
        p_value=mcnemar_exact(only_a, only_b),
    )
