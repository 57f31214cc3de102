"""``comani sweep``: one policy over several ``--perception`` settings, on the same initial states.

Each setting is an ordinary ``comani evaluate`` run in ``OUT/<setting>`` (resumable, with the
setting in its identity and in every record), all with the same seed, tasks and trials, so trial
k of every setting starts from matched initial state k. The clean setting (``oracle``, added
first when missing) is the reference: each other setting gets SR and ACSR with Wilson 95%
intervals and an exact McNemar test on the episodes paired by initial state. ``sweep.json`` and
``sweep.png`` (rate against the corruption level) are written to OUT.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from comani.errors import CoManiValueError
from comani.evaluation.request import EvaluationRequest
from comani.progress import ProgressFactory, resolve_progress
from comani.sim.perception_spec import DEFAULT_SPEC, PerceptionSpec, parse_perception

#: The settings swept when none are given (the issue's stress list).
DEFAULT_SWEEP = ("oracle", "noisy:erode=1", "noisy:erode=2",
                 "noisy:erode=1,dropout=0.2,jitter=0.005", "delay:steps=5")
METRICS = ("sr", "acsr")


@dataclass(frozen=True)
class SweepRow:
    """One setting's rates and its paired test against the clean run."""

    setting: str
    corruption: float
    run_dir: str
    metric: str
    successes: int
    episodes: int
    rate: float
    low: float
    high: float
    #: exact McNemar p against the clean setting on paired initial states (None for clean)
    p_value: float | None
    only_clean: int
    only_this: int


def run_slug(setting: str) -> str:
    """A directory name for a setting (``noisy:erode=1,dropout=0.2`` -> ``noisy-erode1-...``)."""
    return re.sub(r"[^A-Za-z0-9.]+", "-", setting.replace("=", "")).strip("-") or "oracle"


def sweep_specs(settings: Sequence[str]) -> list[PerceptionSpec]:
    """Parse every setting first (one bad one fails before any episode runs); clean first."""
    specs = list(dict.fromkeys(parse_perception(s) for s in settings))
    if not specs:
        example = ";".join(DEFAULT_SWEEP)
        raise CoManiValueError(f"--settings names no setting; e.g. --settings '{example}'")
    clean = [s for s in specs if s.is_default] or [parse_perception(DEFAULT_SPEC)]
    return clean + [s for s in specs if not s.is_default]


def sweep(policy: str, suite: str, settings: Sequence[str], out_dir: str | Path, *,
          evaluate: Callable[[EvaluationRequest], Any] | None = None, plot: bool = True,
          progress: bool | ProgressFactory | None = None, **request_options: Any
          ) -> list[SweepRow]:
    """Evaluate every setting (resuming what is done), then compare each with the clean run.

    ``request_options`` are :class:`EvaluationRequest`'s (checked once, before any run); each
    setting's run is that request with its own ``out_dir`` and ``perception``. ``evaluate``
    plays one request (default :func:`comani.evaluation.runner.evaluate_request`).
    """
    from comani.evaluation.runner import evaluate_request

    specs = sweep_specs(settings)
    out = Path(out_dir)
    base = EvaluationRequest(policy, suite, **request_options)
    bars = resolve_progress(progress)
    for spec in specs:
        request = replace(base, out_dir=out / run_slug(spec.name), perception=spec.name)
        if evaluate is None:
            evaluate_request(request, progress=bars)
        else:
            evaluate(request)
    rows = compare_settings(out, specs)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps([asdict(r) for r in rows], indent=1) + "\n")
    if plot:
        plot_sweep(rows, out / "sweep.png")
    return rows


def compare_settings(out: Path, specs: Sequence[PerceptionSpec]) -> list[SweepRow]:
    from comani.metrics import load_run, paired_comparison, wilson_interval

    runs = {spec.name: load_run(out / run_slug(spec.name)) for spec in specs}
    clean = runs[specs[0].name]
    rows = []
    for spec in specs:
        episodes = runs[spec.name]
        for metric in METRICS:
            hits = int(episodes["success" if metric == "sr" else "acsr"].astype(bool).sum())
            n = len(episodes)
            low, high = wilson_interval(hits, n)
            paired = None if spec is specs[0] else paired_comparison(clean, episodes, metric)
            rows.append(SweepRow(
                setting=spec.name, corruption=spec.corruption,
                run_dir=str(out / run_slug(spec.name)), metric=metric, successes=hits,
                episodes=n, rate=hits / n, low=low, high=high,
                p_value=None if paired is None else paired.p_value,
                only_clean=0 if paired is None else paired.only_a,
                only_this=0 if paired is None else paired.only_b))
    return rows


def plot_sweep(rows: Sequence[SweepRow], path: Path) -> Path:
    """SR and ACSR (Wilson 95% bars) against the corruption level, one point per setting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for offset, metric in zip((-0.04, 0.04), METRICS, strict=True):
        part = [r for r in rows if r.metric == metric]
        xs = [r.corruption + offset for r in part]
        ys = [100 * r.rate for r in part]
        errors = [[100 * (r.rate - r.low) for r in part], [100 * (r.high - r.rate) for r in part]]
        ax.errorbar(xs, ys, yerr=errors, fmt="o", capsize=3, label=metric.upper())
        for r, x, y in zip(part, xs, ys, strict=True):
            if metric == "sr":
                star = "" if r.p_value is None else f" (p={r.p_value:.2g})"
                ax.annotate(r.setting + star, (x, y), textcoords="offset points",
                            xytext=(4, 6), fontsize=7, rotation=20)
    ax.set_xlabel("corruption level (erode px + dropout + jitter cm + delay steps)")
    ax.set_ylabel("rate (%)")
    ax.set_ylim(-5, 105)
    ax.legend()
    ax.set_title("perception stress sweep (Wilson 95%; p: exact McNemar vs clean)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
