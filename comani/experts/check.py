"""Measure the scripted experts: per-task SR and ACSR over the suite's matched initial states.

    python -m comani.experts.check --suite mod --trials 30
    python -m comani.experts.check --suite act --trials 30 --tasks 4,5,6,9
    python -m comani.experts.check --suite seq --trials 20 --switch ss
    python -m comani.experts.check --suite mod --tasks 10-17 --first-init 10 --trials 20 --merge
    python -m comani.experts.check --from-run results/runs/scripted-mod

``--from-run`` builds the same tables from the records of a finished
``comani evaluate --policy scripted`` run instead of simulating again (the evaluator runs
episodes in parallel and resumes, and the tables then describe exactly the committed run).

Writes ``<out>/<name>.csv`` and ``<out>/<name>.md`` (paper index and code ID per row, the
command that made them, and the most common failure reason per task; ``<name>`` is the suite, or
``seq-es`` / ``seq-ss``), and ``<out>/<name>.verdicts.jsonl``: every judged subtask's measured
values, from which ``python -m comani.experts.margins`` tabulates the distributions that justify
the checkers' thresholds (docs/checkers.md). ``--merge`` pools the run into the tables already
there instead of replacing them (further initial states of a task, or tasks not yet in them).
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import shlex
import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from comani.checkers.thresholds import CHECKERS_VERSION
from comani.tasks import Suite, Task, parse_task_list

DEFAULT_OUT = Path("results/experts")
#: The target the experts are held to (ACSR where it applies, else SR).
TARGET_RATE = 0.95


def measure(suite: Suite, task_list: str | None, trials: int, first_init: int = 0,
            on_row: Callable[[list[dict[str, object]]], None] | None = None,
            switch: str = "es", verdicts: Path | None = None, append: bool = False
            ) -> list[dict[str, object]]:
    """Run the expert ``trials`` times per task; one summary row per task. ``on_row`` gets the
    rows so far after every task (so a long run leaves a usable partial table); ``verdicts``, if
    given, gets one JSON line per judged subtask (its verdict with the measured values),
    appended to what it holds if ``append``."""
    from comani.evaluation import run_episode
    from comani.experts import make_policy
    from comani.sim import make_env

    tasks = parse_task_list(task_list, suite)
    env = make_env(suite)
    policy = make_policy()
    rows = []
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn())
    if verdicts is not None:
        verdicts.parent.mkdir(parents=True, exist_ok=True)
    log = verdicts.open("a" if append else "w") if verdicts is not None else None
    try:
        with Progress(*columns) as progress:
            bar = progress.add_task(suite.title, total=len(tasks) * trials)
            for task in tasks:
                sr = acsr = steps = 0
                prefix_counts: Counter[int] = Counter()
                failures: Counter[str] = Counter()
                started = time.perf_counter()
                for init in range(first_init, first_init + trials):
                    progress.update(bar, description=f"{task.label} init {init}")
                    result = run_episode(env, policy, task, init, switch=switch)
                    sr += result.success
                    acsr += result.acsr
                    steps += result.steps
                    prefix_counts[result.ordered_prefix] += 1
                    if not result.acsr:
                        failures[_short(result.reason)] += 1
                    if log is not None:
                        for record in result.subtasks:
                            log.write(json.dumps(verdict_line(
                                suite.value, task.paper_index.value, init, switch,
                                record.index, record.verdict.to_dict())) + "\n")
                        log.flush()
                    progress.advance(bar)
                row = summary_row(task, switch, first_init, trials, sr, acsr, steps,
                                  time.perf_counter() - started, prefix_counts, failures)
                rows.append(row)
                progress.console.print(f"{task.label}: SR {sr}/{trials}, ACSR {acsr}/{trials}")
                if on_row is not None:
                    on_row(rows)
    finally:
        env.close()
        if log is not None:
            log.close()
    return rows


def summary_row(task: Task, switch: str, first_init: int, trials: int, sr: int, acsr: int,
                steps: int, seconds: float, prefix_counts: Counter[int],
                failures: Counter[str]) -> dict[str, object]:
    """One task's table row from its episode counts."""
    row: dict[str, object] = {
        "suite": task.suite.value, "paper_index": task.paper_index.value,
        "code_id": task.code_id.value, "split": task.split.value,
        "instruction": task.instruction, "trials": trials,
        "inits": f"{first_init}-{first_init + trials - 1}",
        "sr": round(sr / trials, 4), "acsr": round(acsr / trials, 4),
    }
    if task.is_sequence:
        n = len(task.subtasks)
        row["switch"] = switch
        for k in range(1, n + 1):  # SR_k: ordered prefix >= k
            done = sum(c for p, c in prefix_counts.items() if p >= k)
            row[f"sr{k}_prefix"] = round(done / trials, 4)
        row["pr"] = round(sum(p * c for p, c in prefix_counts.items()) / (n * trials), 4)
    row.update({
        "mean_steps": round(steps / trials, 1),
        "seconds_per_episode": round(seconds / trials, 2),
        "top_failure": failures.most_common(1)[0][0] if failures else "",
    })
    return row


def verdict_line(suite: str, paper_index: int, init: int, switch: str, subtask: int,
                 verdict: dict[str, object]) -> dict[str, object]:
    """One judged subtask as ``<name>.verdicts.jsonl`` stores it (what the margins read)."""
    return {"suite": suite, "paper_index": paper_index, "init": init, "switch": switch,
            "subtask": subtask, **verdict}


class RunError(ValueError):
    """A run directory that cannot be tabulated as the experts' (named, with the fix)."""


def from_run(run: Path) -> tuple[Suite, str, list[dict[str, object]], list[dict[str, object]]]:
    """(suite, switch, rows, verdict lines) of a finished scripted-expert evaluation run.

    Refuses a run of another policy, one judged by other checkers, one with episodes that
    could not be evaluated, and one whose tasks have unequal or non-contiguous initial states.
    """
    from comani.evaluation.records import (
        EPISODES_FILE,
        effective_records,
        is_error_record,
        read_episodes,
    )
    from comani.tasks import PaperIndex, get_task

    path = run / EPISODES_FILE
    if not path.is_file():
        raise RunError(f"{run} holds no {EPISODES_FILE}; run `comani evaluate --policy scripted "
                       f"--out {run}` first")
    records = list(effective_records(read_episodes(path)).values())
    if not records:
        raise RunError(f"{path} is empty; run `comani evaluate --policy scripted --out {run}`")
    policies = {r.get("policy") for r in records}
    versions = {r.get("checkers_version", "1") for r in records}
    errors = [r for r in records if is_error_record(r)]
    if policies != {"scripted"}:
        raise RunError(f"{run} is a run of {sorted(map(str, policies))}, not the scripted expert")
    if versions != {CHECKERS_VERSION}:
        raise RunError(f"{run} was judged by checkers {sorted(versions)}, these are "
                       f"{CHECKERS_VERSION}; re-run it into a fresh directory")
    if errors:
        raise RunError(f"{run} has {len(errors)} episodes that could not be evaluated; resume "
                       "the run (`comani evaluate` with the same --out) first")
    suite = Suite(records[0]["suite"])
    switches = {r["switch"] for r in records}
    if len(switches) != 1:
        raise RunError(f"{run} mixes switching modes {sorted(switches)}")
    (switch,) = switches
    by_task: dict[int, list[dict[str, Any]]] = {}
    for record in records:
        by_task.setdefault(int(record["paper_index"]), []).append(record)
    rows, lines = [], []
    for index in sorted(by_task, key=lambda i: by_task[i][0]["config"]["tasks"].index(i)):
        task = get_task(suite, PaperIndex(suite, index))
        episodes = sorted(by_task[index], key=lambda r: int(r["init_index"]))
        inits = [int(r["init_index"]) for r in episodes]
        if inits != list(range(inits[0], inits[0] + len(inits))):
            raise RunError(f"{run}: {task.label} has initial states {inits[0]}..{inits[-1]} "
                           f"with gaps ({len(inits)} episodes); resume the run first")
        results = [r["result"] for r in episodes]
        prefix_counts = Counter(int(r["ordered_prefix"]) for r in results)
        failures = Counter(_short(r["reason"]) for r in results if not r["acsr"])
        rows.append(summary_row(
            task, switch, inits[0], len(inits), sum(bool(r["success"]) for r in results),
            sum(bool(r["acsr"]) for r in results), sum(int(r["steps"]) for r in results),
            sum(float(r["wall_time"]) for r in results), prefix_counts, failures))
        for init, result in zip(inits, results, strict=True):
            for sub in result["subtasks"]:
                if sub.get("executed", True) and "goal" in sub:
                    verdict = {k: sub[k] for k in ("success", "sr", "reason", "goal", "action")}
                    lines.append(verdict_line(suite.value, index, init, switch, sub["index"],
                                              verdict))
    return suite, switch, rows, lines


def gate_rate(row: dict[str, object]) -> float:
    """The rate a row is held to: SR_n by the ordered prefix for a sequence, else ACSR."""
    for key in ("sr3_prefix", "sr2_prefix"):
        if key in row:
            return float(row[key])  # type: ignore[arg-type]
    return float(row["acsr"])  # type: ignore[arg-type]


#: Row values that are per-episode rates or means, pooled by trials when rows are merged.
_POOLED = ("sr", "acsr", "sr1_prefix", "sr2_prefix", "sr3_prefix", "pr", "mean_steps",
           "seconds_per_episode")


def _init_range(row: dict[str, object]) -> tuple[int, int]:
    """A row's initial states (first, last); rows written before the column existed began at 0."""
    trials = int(str(row["trials"]))
    first, _, last = str(row.get("inits") or f"0-{trials - 1}").partition("-")
    return int(first), int(last)


def merge_rows(old: list[dict[str, object]], new: list[dict[str, object]]
               ) -> list[dict[str, object]]:
    """Pool ``new`` into ``old``: a task in both, measured on the next initial states, gets one
    row with the trials summed and the rates and means weighted by trials (its most common
    failure is the one of the part with more failed episodes); re-measured from the same first
    initial state, the new row replaces the old; other tasks are added, in task order.
    Overlapping or non-adjacent initial states are refused (they would count an episode twice
    or leave a gap)."""
    by_task = {int(str(r["paper_index"])): {**r, "inits": "-".join(map(str, _init_range(r)))}
               for r in old}
    for row in new:
        task = int(str(row["paper_index"]))
        before = by_task.get(task)
        (a_first, a_last), (b_first, b_last) = _init_range(before or row), _init_range(row)
        if before is None or b_first == a_first:
            by_task[task] = dict(row)
            continue
        if b_first != a_last + 1:
            raise ValueError(f"task {task}: the table holds inits {a_first}-{a_last}, the run "
                             f"{b_first}-{b_last}; merge the next inits (--first-init "
                             f"{a_last + 1})")
        n_a, n_b = int(str(before["trials"])), int(str(row["trials"]))
        merged = {**before, "trials": n_a + n_b, "inits": f"{a_first}-{b_last}"}
        for key in _POOLED:
            if key in before and key in row:
                total = float(str(before[key])) * n_a + float(str(row[key])) * n_b
                merged[key] = round(total / (n_a + n_b), 4)
        failed_a = n_a * (1 - gate_rate(before))
        failed_b = n_b * (1 - gate_rate(row))
        merged["top_failure"] = before["top_failure"] if failed_a >= failed_b else row[
            "top_failure"]
        if failed_a + failed_b < 0.5:
            merged["top_failure"] = ""
        by_task[task] = merged
    return [by_task[t] for t in sorted(by_task)]


def read_rows(csv_path: Path) -> list[dict[str, object]]:
    """The rows of a table written by :func:`write_tables` (numbers as numbers)."""
    def value(text: str) -> object:
        for kind in (int, float):
            try:
                return kind(text)
            except ValueError:
                pass
        return text
    with csv_path.open(newline="") as handle:
        return [{k: (v if k in ("instruction", "top_failure", "inits", "switch", "split",
                                "suite") else value(v)) for k, v in row.items()}
                for row in csv.DictReader(handle)]


def _drop_verdicts(path: Path, tasks: set[int], inits: range) -> None:
    """Remove the verdicts of the episodes a merged run measures again (a replaced row's)."""
    if not path.exists():
        return
    kept = [line for line in path.read_text().splitlines(keepends=True)
            if not (json.loads(line)["paper_index"] in tasks
                    and json.loads(line)["init"] in inits)]
    path.write_text("".join(kept))


def _short(reason: str) -> str:
    """A failure reason without its measured numbers, so equal causes count together."""
    return reason.split(" (")[0][:120]


def write_tables(rows: list[dict[str, object]], name: str, title: str, out_dir: Path,
                 command: str) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out_dir / f"{name}.csv", out_dir / f"{name}.md"
    with csv_path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(dict.fromkeys(k for r in rows
                                                                     for k in r)))
        writer.writeheader()
        writer.writerows(rows)
    sequence = "sr3_prefix" in rows[0]
    lines = [f"# Scripted experts on {title}", "",
             f"Made by `{command}` ({time.strftime('%Y-%m-%d')}; checkers version "
             f"{CHECKERS_VERSION}). Task = paper index (Table I); code = code/evaluation ID. "
             "ACSR = final goal and the instructed action."]
    if sequence:
        lines[-1] += (" SR = every goal holds at the end (final-goal conjunction); SR_k = the "
                      "first k subtasks completed in order (ordered prefix); PR = mean ordered "
                      f"prefix / 3. The target is SR_3 >= {TARGET_RATE:.0%} per sequence.")
        lines += ["", "| seq | code | sequence | switch | trials | SR_1 | SR_2 | SR_3 | SR | "
                  "ACSR | PR | steps | s/ep | most common failure |",
                  "|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
        for r in rows:
            lines.append(
                f"| {r['paper_index']} | {r['code_id']} | {r['instruction']} | {r['switch']} | "
                f"{r['trials']} | {100 * r['sr1_prefix']:.1f} | {100 * r['sr2_prefix']:.1f} | "
                f"{100 * r['sr3_prefix']:.1f} | {100 * r['sr']:.1f} | {100 * r['acsr']:.1f} | "
                f"{100 * r['pr']:.1f} | {r['mean_steps']} | {r['seconds_per_episode']} | "
                f"{r['top_failure']} |")
    else:
        lines[-1] += f" The target is ACSR >= {TARGET_RATE:.0%} on every task."
        lines += ["", "| task | code | split | instruction | trials | SR | ACSR | steps | s/ep | "
                  "most common failure |",
                  "|---:|---:|---|---|---:|---:|---:|---:|---:|---|"]
        for r in rows:
            lines.append(f"| {r['paper_index']} | {r['code_id']} | {r['split']} | "
                         f"{r['instruction']} | {r['trials']} | {100 * r['sr']:.1f} | "
                         f"{100 * r['acsr']:.1f} | {r['mean_steps']} | "
                         f"{r['seconds_per_episode']} | {r['top_failure']} |")
    below = [str(r["paper_index"]) for r in rows if gate_rate(r) < TARGET_RATE]
    lines += ["", f"Below target: {', '.join(below) if below else 'none'}."]
    md_path.write_text("\n".join(lines) + "\n")
    return csv_path, md_path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", choices=[s.value for s in Suite],
                        help="the suite to simulate (required unless --from-run)")
    parser.add_argument("--from-run", type=Path, default=None,
                        help="tabulate a finished `comani evaluate --policy scripted` run "
                             "instead of simulating")
    parser.add_argument("--trials", type=int, default=None,
                        help="initial states per task (default 30; 20 for seq)")
    parser.add_argument("--tasks", default=None,
                        help="paper indices such as 0,2,5-7 (code IDs as code:3); default all")
    parser.add_argument("--first-init", type=int, default=0)
    parser.add_argument("--switch", choices=("es", "ss"), default="es",
                        help="subtask switching for seq (environment- or self-switching)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--merge", action="store_true",
                        help="pool into the tables in --out (next initial states, more "
                             "tasks; a task re-run from the same first init is replaced)")
    args = parser.parse_args(argv)
    command = "python -m comani.experts.check " + shlex.join(argv if argv is not None
                                                              else sys.argv[1:])
    if args.from_run is not None:
        try:
            suite, switch, rows, lines = from_run(args.from_run)
        except RunError as exc:
            parser.exit(2, f"error: {exc}\n")
        name = f"seq-{switch}" if suite is Suite.SEQ else suite.value
        title = f"{suite.title} ({switch.upper()})" if suite is Suite.SEQ else suite.title
        args.out.mkdir(parents=True, exist_ok=True)
        with (args.out / f"{name}.verdicts.jsonl").open("w") as handle:
            handle.writelines(json.dumps(line) + "\n" for line in lines)
        for path in (*write_tables(rows, name, title, args.out, command),
                     args.out / f"{name}.verdicts.jsonl"):
            print(f"wrote {path}")
        return
    if args.suite is None:
        parser.error("give --suite (to simulate) or --from-run RUN")
    suite = Suite.parse(args.suite)
    trials = args.trials or (20 if suite is Suite.SEQ else 30)
    if trials < 1:
        parser.error(f"--trials must be >= 1, got {trials}")
    name = f"seq-{args.switch}" if suite is Suite.SEQ else suite.value
    title = f"{suite.title} ({args.switch.upper()})" if suite is Suite.SEQ else suite.title
    earlier: list[dict[str, object]] = []
    if args.merge:
        csv_path = args.out / f"{name}.csv"
        if not csv_path.exists():
            parser.error(f"--merge: no {csv_path} to merge into; run without --merge first")
        earlier = read_rows(csv_path)
        _drop_verdicts(args.out / f"{name}.verdicts.jsonl",
                       {t.paper_index.value for t in parse_task_list(args.tasks, suite)},
                       range(args.first_init, args.first_init + trials))
        made_by = re.search(r"Made by `(.*?)`", (args.out / f"{name}.md").read_text())
        command = f"{made_by.group(1) if made_by else 'an earlier run'} + {command}"

    def write(so_far: list[dict[str, object]]) -> tuple[Path, Path]:
        return write_tables(merge_rows(earlier, so_far), name, title, args.out, command)

    rows = measure(suite, args.tasks, trials, args.first_init, on_row=write,
                   switch=args.switch, verdicts=args.out / f"{name}.verdicts.jsonl",
                   append=args.merge)
    for path in write(rows):
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
