"""How far the scripted experts stay from every checker threshold: the measured distributions
that justify the thresholds (docs/checkers.md).

    python -m comani.experts.margins results/experts/*.verdicts.jsonl

Reads the per-subtask verdicts that ``python -m comani.experts.check`` writes and prints, per
rule, the threshold, the experts' min / median / max of the value it bounds, and the margin
between the worst expert value and the threshold.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from comani.checkers.thresholds import THRESHOLDS
from comani.tasks import Action, Entity, PaperIndex, Suite, get_task
from comani.tasks.registry import Subtask


@dataclass(frozen=True)
class Bound:
    """One threshold and the measured value it bounds."""

    action: str  # put / sweep / rotate, or "place" for the placement goals
    part: str  # "goal" or "action": where the value is recorded
    value: str
    threshold: str  # a Thresholds field
    upper: bool  # the value must stay below the threshold (else above)


BOUNDS = (
    Bound("put", "action", "max_rise_off_support", "put_min_lift", upper=False),
    Bound("put", "action", "carried", "put_min_carry", upper=False),
    Bound("put", "action", "carried_share", "put_min_carried_share", upper=False),
    Bound("put", "action", "slide", "put_max_slide", upper=True),
    Bound("put", "action", "held_share_off_support", "put_min_held_share", upper=False),
    Bound("put", "action", "held_carry_share", "put_min_held_carry_share", upper=False),
    Bound("sweep", "action", "max_rise", "sweep_max_lift", upper=True),
    Bound("sweep", "action", "pushed", "sweep_min_push", upper=False),
    Bound("sweep", "action", "support_share", "sweep_min_support_share", upper=False),
    Bound("sweep", "action", "held_share", "sweep_max_held_share", upper=True),
    Bound("sweep", "action", "pushed_share", "sweep_min_pushed_share", upper=False),
    Bound("rotate", "action", "max_translation", "rotate_max_translation", upper=True),
    Bound("rotate", "action", "max_rise", "rotate_max_lift", upper=True),
    Bound("rotate", "action", "max_tilt", "rotate_max_tilt", upper=True),
    Bound("place", "goal", "tilt", "place_max_tilt", upper=True),
    Bound("place", "goal", "speed", "rest_max_speed", upper=True),
    Bound("place", "goal", "angular_speed", "rest_max_angular_speed", upper=True),
    Bound("place", "goal", "target_shift", "target_max_displacement", upper=True),
    # Not a rule yet (Seq, measured in version 3): the bound the target rule would have if it
    # counted from the episode's start rather than the subtask's.
    Bound("place", "goal", "target_shift_since_episode_start", "target_max_displacement",
          upper=True),
    Bound("place", "goal", "patient_shift", "patient_min_displacement", upper=False),
    Bound("place", "goal", "above_target_centre", "on_min_above_target_centre", upper=False),
)


def read_verdicts(paths: Iterable[Path]) -> list[dict]:
    records = []
    for path in paths:
        with path.open() as handle:
            records += [json.loads(line) for line in handle if line.strip()]
    return records


def _subtask(record: dict) -> Subtask:
    task = get_task(Suite(record["suite"]), PaperIndex(Suite(record["suite"]),
                                                       int(record["paper_index"])))
    return task.subtasks[int(record["subtask"])]


def _applies(bound: Bound, record: dict) -> bool:
    subtask = _subtask(record)
    if bound.action == "place":
        return subtask.action in (Action.PUT, Action.SWEEP)
    if bound.action == "rotate":
        return subtask.action is Action.ROTATE and subtask.patient is not Entity.STOVE_KNOB
    return subtask.action.value == bound.action


def margin_rows(records: list[dict]) -> list[dict[str, object]]:
    """One row per bound, over the subtasks the experts completed (ACSR)."""
    rows = []
    for bound in BOUNDS:
        values = np.array([r[bound.part]["values"][bound.value] for r in records
                           if r["success"] and _applies(bound, r)
                           and bound.value in r[bound.part]["values"]])
        threshold = float(getattr(THRESHOLDS, bound.threshold))
        row: dict[str, object] = {"rule": f"{bound.action}: {bound.value}",
                                  "threshold": f"{'<=' if bound.upper else '>='} {threshold:.4g}",
                                  "n": int(values.size)}
        if values.size:
            worst = values.max() if bound.upper else values.min()
            row.update(min=float(values.min()), median=float(np.median(values)),
                       max=float(values.max()),
                       margin=float(threshold - worst if bound.upper else worst - threshold))
        rows.append(row)
    return rows


def to_markdown(rows: list[dict[str, object]]) -> str:
    lines = ["| rule: measured value | threshold | n | min | median | max | margin |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        cells = [f"{r[k]:.4f}" if k in r else "–" for k in ("min", "median", "max", "margin")]
        lines.append(f"| {r['rule']} | {r['threshold']} | {r['n']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("verdicts", nargs="+", type=Path,
                        help="*.verdicts.jsonl files written by comani.experts.check")
    args = parser.parse_args(argv)
    missing = [str(p) for p in args.verdicts if not p.is_file()]
    if missing:
        parser.error(f"no such file: {', '.join(missing)}; run python -m comani.experts.check "
                     "first (it writes <out>/<suite>.verdicts.jsonl)")
    print(to_markdown(margin_rows(read_verdicts(args.verdicts))))


if __name__ == "__main__":
    main()
