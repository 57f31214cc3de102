"""Measure the scripted experts: per-task SR and ACSR over the suite's matched initial states.

    python -m comani.experts.check --suite mod --trials 30
    python -m comani.experts.check --suite act --trials 30 --tasks 4,5,6,9

Writes ``<out>/<suite>.csv`` and ``<out>/<suite>.md`` (paper index and code ID per row, the
command that made them, and the most common failure reason per task).
"""

from __future__ import annotations

import argparse
import csv
import shlex
import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from comani.tasks import Suite, parse_task_list

DEFAULT_OUT = Path("results/experts")
#: The target the experts are held to (ACSR where it applies, else SR).
TARGET_RATE = 0.95


def measure(suite: Suite, task_list: str | None, trials: int, first_init: int = 0,
            on_row: Callable[[list[dict[str, object]]], None] | None = None
            ) -> list[dict[str, object]]:
    """Run the expert ``trials`` times per task; one summary row per task. ``on_row`` gets the
    rows so far after every task (so a long run leaves a usable partial table)."""
    from comani.evaluation import run_episode
    from comani.experts import make_policy
    from comani.sim import make_env

    tasks = parse_task_list(task_list, suite)
    env = make_env(suite)
    policy = make_policy()
    rows = []
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn())
    try:
        with Progress(*columns) as progress:
            bar = progress.add_task(suite.title, total=len(tasks) * trials)
            for task in tasks:
                sr = acsr = steps = 0
                failures: Counter[str] = Counter()
                started = time.perf_counter()
                for init in range(first_init, first_init + trials):
                    progress.update(bar, description=f"{task.label} init {init}")
                    result = run_episode(env, policy, task, init)
                    sr += result.success
                    acsr += result.acsr
                    steps += result.steps
                    if not result.acsr:
                        failures[_short(result.reason)] += 1
                    progress.advance(bar)
                rows.append({
                    "suite": suite.value, "paper_index": task.paper_index.value,
                    "code_id": task.code_id.value, "split": task.split.value,
                    "instruction": task.instruction, "trials": trials,
                    "sr": round(sr / trials, 4), "acsr": round(acsr / trials, 4),
                    "mean_steps": round(steps / trials, 1),
                    "seconds_per_episode": round((time.perf_counter() - started) / trials, 2),
                    "top_failure": failures.most_common(1)[0][0] if failures else "",
                })
                progress.console.print(f"{task.label}: SR {sr}/{trials}, ACSR {acsr}/{trials}")
                if on_row is not None:
                    on_row(rows)
    finally:
        env.close()
    return rows


def _short(reason: str) -> str:
    """A failure reason without its measured numbers, so equal causes count together."""
    return reason.split(" (")[0][:120]


def write_tables(rows: list[dict[str, object]], suite: Suite, out_dir: Path, command: str
                 ) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out_dir / f"{suite.value}.csv", out_dir / f"{suite.value}.md"
    with csv_path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = [f"# Scripted experts on {suite.title}", "",
             f"Made by `{command}` ({time.strftime('%Y-%m-%d')}). Task = paper index (Table I); "
             "code = code/evaluation ID. ACSR = final goal and the instructed action; the "
             f"target is >= {TARGET_RATE:.0%} on every task.", "",
             "| task | code | split | instruction | trials | SR | ACSR | steps | s/ep | "
             "most common failure |",
             "|---:|---:|---|---|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        lines.append(f"| {r['paper_index']} | {r['code_id']} | {r['split']} | "
                     f"{r['instruction']} | {r['trials']} | {100 * r['sr']:.1f} | "
                     f"{100 * r['acsr']:.1f} | {r['mean_steps']} | {r['seconds_per_episode']} | "
                     f"{r['top_failure']} |")
    below = [str(r["paper_index"]) for r in rows if r["acsr"] < TARGET_RATE]
    lines += ["", f"Tasks below target: {', '.join(below) if below else 'none'}."]
    md_path.write_text("\n".join(lines) + "\n")
    return csv_path, md_path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", required=True, choices=[s.value for s in Suite if
                                                          s is not Suite.SEQ])
    parser.add_argument("--trials", type=int, default=30)
    parser.add_argument("--tasks", default=None,
                        help="paper indices such as 0,2,5-7 (code IDs as code:3); default all")
    parser.add_argument("--first-init", type=int, default=0)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    suite = Suite.parse(args.suite)
    command = "python -m comani.experts.check " + shlex.join(argv if argv is not None
                                                              else sys.argv[1:])
    rows = measure(suite, args.tasks, args.trials, args.first_init,
                   on_row=lambda so_far: write_tables(so_far, suite, args.out, command))
    for path in write_tables(rows, suite, args.out, command):
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
