"""Episode records in, one validated table row per episode out.

Records are read with the record's own reader and checked against its schema
(:mod:`comani.episode_records`); this module adds what needs the task registry. Every record
names its task twice, by paper index and by code ID; the two are looked up in the registry with
typed IDs and must name the same task, so a file written under the wrong numbering fails to load
instead of silently moving numbers between table columns.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import pandas as pd

from comani.episode_records import (
    EPISODES_FILE,
    RUN_FILE,
    EpisodeRecord,
    RecordError,
    is_error_record,
    read_record_lines,
    recorded_privileged,
    shortfall,
)
from comani.errors import CoManiFileNotFoundError, CoManiValueError
from comani.metrics.failures import classify_failure
from comani.metrics.rates import classify_switches, ordered_prefix_length
from comani.sim.dynamics import LEGACY_SIM_VERSION
from comani.sim.perception_spec import LEGACY_SPEC, recorded_perception_version
from comani.sim.scene_sets import recorded_scenes
from comani.tasks import CodeId, PaperIndex, Suite, Task, get_task


def run_label(policy: str, variant: str | None, switch: str) -> str:
    """One table row per run: policy name, variant (if any) and switching mode.

    A policy given as an import path (``my_pkg.policies:make_policy``) is shown by its last
    module name (``policies:make_policy``) to keep table rows short.
    """
    module, colon, attr = policy.rpartition(":")
    if colon:
        policy = f"{module.rpartition('.')[2]}:{attr}"
    parts = [policy, variant or "", switch.upper()]
    return " ".join(p for p in parts if p)


def _task_of(record: EpisodeRecord, where: str) -> Task:
    """Resolve the record's task through both typed IDs and insist they agree."""
    try:
        suite = Suite.parse(record.suite)
    except ValueError as exc:
        raise RecordError(f"{where}: {exc}") from None
    try:
        by_paper = get_task(suite, PaperIndex(suite, record.paper_index))
        by_code = get_task(suite, CodeId(suite, record.code_id))
    except KeyError as exc:
        raise RecordError(f"{where}: {exc.args[0]}") from None
    if by_paper is not by_code:
        raise RecordError(
            f"{where}: paper_index {record.paper_index} and code_id {record.code_id} name "
            f"different {suite.title} tasks (paper {by_paper.paper_index.value} is "
            f"code:{by_paper.code_id.value}; code:{by_code.code_id.value} is paper "
            f"{by_code.paper_index.value}). The record mixes the two numberings; write both from "
            "the registry's Task (EpisodeRecord.for_task)."
        )
    return by_paper


def parse_record(raw: Any, where: str) -> dict[str, Any]:
    """Validate one episode record and flatten it into a table row (extra keys are ignored)."""
    record = EpisodeRecord.from_dict(raw, where)
    task = _task_of(record, where)
    result = record.result or {}
    subtasks = result["subtasks"]
    if len(subtasks) != len(task.subtasks):
        raise RecordError(
            f"{where}: result.subtasks must list {len(task.subtasks)} subtask(s) for "
            f"{task.label}, got {subtasks!r:.80}"
        )
    steps: list[int | None] = [sub["completed_step"] for sub in subtasks]
    switch = record.switch.lower()
    variant = record.variant or None
    recorded_prefix = result.get("ordered_prefix")
    failure, failure_reason = classify_failure(result)
    return {
        "run": run_label(str(record.policy), variant, switch),
        "suite": task.suite.value,
        "paper_index": task.paper_index.value,
        "code_id": task.code_id.value,
        "task": task.label,
        "split": task.split.value,
        "ood_count": task.ood_count,
        "instruction": record.instruction,
        "init_index": record.init_index,
        "switch": switch,
        "policy": str(record.policy),
        "variant": variant,
        "success": result["success"],
        "acsr": result["acsr"],
        "n_subtasks": len(steps),
        "ordered_prefix": ordered_prefix_length(steps),
        # the runner's own count (from completion order), kept to flag disagreements
        "recorded_prefix": recorded_prefix if isinstance(recorded_prefix, int) else None,
        "final_goals": all(sub["goal_at_end"] for sub in subtasks),
        "error": result.get("error"),
        # the leakage guard's verdict (comani.provenance); absent in older records
        "leaked": bool(record.leakage),
        # which rules judged it and how it was perceived (older records: the legacy values),
        # so tables can say when the runs they put side by side differ in either
        "checkers_version": str(record.checkers_version or "1"),
        "perception": str((record.config or {}).get("perception", LEGACY_SPEC)),
        "perception_version": str(recorded_perception_version(record.config or {})),
        # the step budget and the world played in (CoMani's protocol: the suite's budget on
        # its simulator), so a table can say when a run was not played under the protocol
        "budget": protocol_budget((record.config or {}).get("max_steps")),
        "world": injected_world(record.config or {}),
        "image_size": int((record.config or {}).get("image_size", 128)),
        "sim_version": str((record.config or {}).get("sim_version", LEGACY_SIM_VERSION)),
        # which initial states trial k started from (a paired test needs the same ones)
        "scenes": recorded_scenes({**(record.config or {}), "suite": task.suite.value}),
        # the simulator truth the policy was handed ("" when none: it had to perceive)
        "privileged": ", ".join(recorded_privileged({**(record.config or {}),
                                                      "policy": str(record.policy)}, where)),
        "training_data": str(record.training_data or "unrecorded"),
        # why the model counts as under-trained ("" when it does not, or nothing says)
        "under_trained": shortfall(record.trained_on) or "",
        "switches": classify_switches(result),
        # why it failed (comani.metrics.failures): None for an ACSR success
        "failure": failure,
        "failure_reason": failure_reason,
        "steps": result.get("steps"),
        # where things ended (comani.metrics.instead re-judges it by neighbouring goals)
        "final_world": result.get("final_world"),
        "wall_time": result.get("wall_time"),
        "source": where,
    }


#: The ``budget`` and ``world`` of a run played under CoMani's protocol.
PROTOCOL_BUDGET = "the suite's"
PROTOCOL_WORLD = "CoMani's simulator"


def protocol_budget(max_steps: Any) -> str:
    """``--max-steps`` as a table names it (None: the suite's budget)."""
    return PROTOCOL_BUDGET if max_steps is None else f"{int(max_steps)} steps"


def injected_world(config: Mapping[str, Any]) -> str:
    """The injected ``--env-factory`` of a record's config, or the protocol's simulator."""
    return str(config.get("env_factory") or PROTOCOL_WORLD)


def parse_error_record(raw: Any, where: str) -> dict[str, Any]:
    """An error record (the episode could not be evaluated) as a row of its own kind: it has no
    result, so it can never be counted as a success or a failure."""
    record = EpisodeRecord.from_dict(raw, where)
    task = _task_of(record, where)
    switch = str(record.switch).lower()
    return {
        "run": run_label(str(record.policy), record.variant or None, switch),
        "suite": task.suite.value, "paper_index": task.paper_index.value,
        "code_id": task.code_id.value, "task": task.label, "init_index": record.init_index,
        "switch": switch, "error_type": record.error_type or "error",
        "error": record.error, "source": where,
    }


def _warn_cut_off(where: str, json_error: str) -> None:
    warnings.warn(f"{where}: skipping a cut-off last record ({json_error})", stacklevel=4)


def _read_run_file(path: str | Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Rows of the evaluated episodes, and of the error records no later result replaced."""
    path = Path(path)
    if not path.is_file():
        raise CoManiFileNotFoundError(f"no episode records at {path} (expected {EPISODES_FILE})")
    rows: list[dict[str, Any]] = []
    errors: dict[tuple[Any, ...], dict[str, Any]] = {}
    for number, raw in read_record_lines(path, on_cut_off=_warn_cut_off):
        where = f"{path}:{number}"
        if isinstance(raw, Mapping) and is_error_record(raw):
            row = parse_error_record(raw, where)
            errors[_episode_key(row)] = row  # the latest error of an episode stands for it
        else:
            rows.append(parse_record(raw, where))
    evaluated = {_episode_key(row) for row in rows}
    return rows, [row for key, row in errors.items() if key not in evaluated]


def _episode_key(row: Mapping[str, Any]) -> tuple[Any, ...]:
    return row["run"], row["suite"], row["code_id"], row["init_index"]


def load_records(path: str | Path) -> pd.DataFrame:
    """Read ``episodes.jsonl`` into one row per evaluated episode; errors name the file and line.

    A cut-off last line (an evaluation killed mid-write) is skipped with a warning; a bad line
    anywhere else is an error. Error records (episodes that could not be evaluated) are not
    rows here: :func:`load_error_records` lists them.
    """
    rows, errors = _read_run_file(path)
    if not rows:
        pending = (f" ({len(errors)} could not be evaluated; rerun the same `comani evaluate` "
                   "to play them)" if errors else "")
        raise RecordError(f"{path}: no evaluated episode records{pending}")
    frame = pd.DataFrame(rows)
    _refuse_other_suites(frame, Path(path).parent / RUN_FILE)
    _refuse_duplicates(frame)
    return frame


def _refuse_other_suites(episodes: pd.DataFrame, run_file: Path) -> None:
    """An evaluation run (its run.json names the suite) holds one suite: a record of another
    would silently add a table of its own."""
    try:
        suite = json.loads(run_file.read_text(encoding="utf-8")).get("suite")
    except (OSError, ValueError, AttributeError):
        return  # no run.json (a hand-made or synthetic file): nothing to hold the records to
    odd = episodes[episodes["suite"] != suite]
    if suite and not odd.empty:
        first = odd.iloc[0]
        raise RecordError(f"{first['source']}: a {first['suite']} record in a {suite} run "
                          f"({run_file}); one run directory holds one suite: remove the line or "
                          "move it to a run of its own")


ERROR_COLUMNS = ("run", "suite", "paper_index", "code_id", "task", "init_index", "switch",
                 "error_type", "error", "source")


def load_error_records(paths: Iterable[str | Path]) -> pd.DataFrame:
    """Episodes of these runs that could not be evaluated and were not played again since."""
    rows = []
    for path in paths:
        path = Path(path)
        file = path / EPISODES_FILE if path.is_dir() else path
        rows.extend(_read_run_file(file)[1])
    return pd.DataFrame(rows, columns=list(ERROR_COLUMNS))


def _refuse_duplicates(episodes: pd.DataFrame) -> None:
    """The same initial state twice in one run would be counted twice and break pairing."""
    key = ["run", "suite", "code_id", "init_index"]
    dup = episodes[episodes.duplicated(key, keep=False)]
    if not dup.empty:
        first = dup.iloc[0]
        lines = ", ".join(dup[(dup[key] == first[key]).all(axis=1)]["source"])
        raise RecordError(
            f"episode {first['task']} init {first['init_index']} of run {first['run']!r} appears "
            f"more than once ({lines}); a resumed evaluation must skip finished episodes"
        )


def load_run(path: str | Path) -> pd.DataFrame:
    """Episodes of one run: a run directory (with ``episodes.jsonl``) or the JSONL file itself.

    The run directory is kept in column ``run_dir`` so that two runs with the same label (say,
    two checkpoints of one policy) can be told apart by :func:`load_runs`.
    """
    path = Path(path)
    file = path / EPISODES_FILE if path.is_dir() else path
    frame = load_records(file)
    return frame.assign(run_dir=str(file.parent))


def load_runs(paths: Iterable[str | Path]) -> pd.DataFrame:
    """Episodes of several runs, with a unique ``run`` label per (directory, label).

    A run given twice (the same directory by two paths, a symlink, or the directory and its
    ``episodes.jsonl``) is refused: it would count every episode twice and pair a run with
    itself. Runs sharing a label are told apart by the shortest tail of their paths that
    differs (``a/run`` and ``b/run`` show as ``[a/run]`` and ``[b/run]``, not both ``[run]``).
    """
    frames = [load_run(p) for p in paths]
    if not frames:
        raise CoManiValueError("give at least one run directory or episodes.jsonl file")
    seen: dict[str, str] = {}
    for frame in frames:
        given = str(frame["run_dir"].iloc[0])
        real = str(Path(given).resolve())
        if real in seen:
            raise CoManiValueError(f"{given} is the run {seen[real]} again (both are {real}); "
                                   "give each run once")
        seen[real] = given
    episodes = pd.concat(frames, ignore_index=True)
    owners = episodes.groupby("run")["run_dir"].unique()
    names: dict[tuple[str, str], str] = {}
    for run, dirs in owners.items():
        if len(dirs) > 1:
            names.update({(run, d): f"{run} [{tail}]"
                          for d, tail in zip(dirs, _distinct_tails(list(dirs)), strict=True)})
    if names:
        labels = [names.get((run, d), run)
                  for run, d in zip(episodes["run"], episodes["run_dir"], strict=True)]
        episodes = episodes.assign(run=labels)
    return episodes


def _distinct_tails(dirs: list[str]) -> list[str]:
    """The shortest trailing parts of each path that tell them all apart."""
    parts = [Path(d).resolve().parts for d in dirs]
    for n in range(1, max(len(p) for p in parts) + 1):
        tails = ["/".join(p[-n:]) for p in parts]
        if len(set(tails)) == len(tails):
            return tails
    return [str(Path(d).resolve()) for d in dirs]
