"""What an evaluation run writes to disk, and how a rerun finds what is already done.

A run directory holds ``run.json`` (the run's identity, written by the run that played its
first episode; a later resume only widens its plan, the tasks and trials asked),
``episodes.jsonl`` (one JSON line per finished episode, appended as each one finishes) and,
while an evaluation writes to it, ``LOCK``. Records are append-only and flushed to disk one by
one, so ``kill -9`` loses at most the episode in flight and at worst leaves a truncated last
line, which the writer cuts off before it appends.

Every record carries the run's identity (:meth:`RunConfig.identity`: every setting that can
change a result). A rerun appends only when its identity equals that of run.json and of every
record already there; otherwise it is refused with the list of differences. A record whose
``status`` is ``"error"`` says the episode could not be evaluated (the policy server was lost,
a call timed out, the simulator raised): a rerun plays it again and the later record replaces
it (:func:`effective_records`).

``python -m comani.evaluation.records RUN_A RUN_B`` checks that two run directories hold the
same episodes with the same records (timings aside), e.g. a local and a Ray run, or a resumed
run and an uninterrupted one.

The record itself (its fields, the one reader and the one writer of ``episodes.jsonl``) is
:mod:`comani.episode_records`; this module adds the run around it: identity, lock, comparison.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from contextlib import AbstractContextManager
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from comani import __version__
from comani.checkers import CHECKERS_VERSION
from comani.episode_records import (
    EPISODES_FILE,
    RUN_FILE,
    VOLATILE_FIELDS,
    is_error_record,
    json_default,
    read_episodes,
    recorded_privileged,
    write_error,
)
from comani.episode_records import ERROR_STATUS as ERROR_STATUS
from comani.episode_records import RECORD_SCHEMA as RECORD_SCHEMA
from comani.episode_records import DiskFullError as DiskFullError
from comani.episode_records import EpisodeWriter as EpisodeWriter
from comani.episode_records import RecordsCorruptError as RecordsCorruptError
from comani.errors import CoManiFileNotFoundError
from comani.paths import REPO_ROOT as REPO_ROOT
from comani.paths import portable_path as portable_path
from comani.run_dir import LOCK_FILE as LOCK_FILE
from comani.run_dir import (
    RunDirConflictError,
    RunDirLockedError,
    check_same_run,
    field_differences,
    read_identity,
    write_atomically,
)
from comani.run_dir import run_lock as shared_run_lock
from comani.sim.dynamics import LEGACY_SIM_VERSION
from comani.sim.perception_spec import (
    DEFAULT_SPEC,
    LEGACY_SPEC,
    PERCEPTION_VERSION,
    recorded_perception_version,
)
from comani.sim.scene_sets import recorded_scenes

REPLAYS_DIR = "replays"
#: Where relative checkpoint paths in records start from: the checkout holding this package.


class RunConflictError(RunDirConflictError):
    """The output directory belongs to a different run (another identity)."""


class RunLockedError(RunDirLockedError):
    """Another evaluation is writing to the same run directory."""


@dataclass(frozen=True, order=True)
class EpisodeKey:
    """What makes an episode unique in a run directory (and what resume skips on)."""

    suite: str
    code_id: int
    init_index: int
    switch: str

    @classmethod
    def of(cls, record: Mapping[str, Any]) -> EpisodeKey:
        return cls(str(record["suite"]), int(record["code_id"]), int(record["init_index"]),
                   str(record["switch"]))


def identity_field(default: Any, legacy: Any = MISSING, *, write_default: bool = True,
                   recorded: Callable[[Mapping[str, Any]], Any] | None = None) -> Any:
    """A :class:`RunConfig` field that is part of the run's identity.

    ``legacy`` is the value to assume for records written before the field existed (default:
    ``default``, i.e. the field was added with the behaviour runs had before it).
    ``write_default=False`` leaves the field out of run.json and records while it has its
    default, so runs that do not use it stay byte-identical to those written before it existed.
    ``recorded(config)``, for a field whose legacy value depends on the rest of the config (the
    suite's shipped scene set, what the named policy read), is the value a stored config stands
    for, with or without the field; a run whose value is what the config would stand for
    without it leaves the field out.
    """
    return field(default=default,
                 metadata=identity_metadata(default, legacy, write_default, recorded))


def identity_metadata(default: Any, legacy: Any = MISSING, write_default: bool = True,
                      recorded: Callable[[Mapping[str, Any]], Any] | None = None
                      ) -> dict[str, Any]:
    """Field metadata marking identity (for fields that need a ``default_factory``)."""
    return {"identity": True, "legacy": default if legacy is MISSING else legacy,
            "write_default": write_default, "recorded": recorded}


@dataclass(frozen=True)
class RunConfig:
    """Everything that decides which episodes a run plays and how (written to run.json).

    Fields declared with :func:`identity_field` are the run's identity: every setting that can
    change a result. Adding one is one line here (``name: type = identity_field(default,
    legacy=...)``); resume then refuses to mix runs that differ in it, and older records are
    read with ``legacy`` (default: ``default``).
    """

    policy: str = identity_field("")
    suite: str = identity_field("")
    tasks: tuple[int, ...] = ()  # paper indices, in the order given
    task_code_ids: tuple[int, ...] = ()  # the same tasks' code IDs (records always carry both)
    trials: int = 1
    switch: str = identity_field("es")
    seed: int = identity_field(0)
    #: Path relative to the checkout when inside it (records stay valid in a clone elsewhere);
    #: the weights are identified by ``checkpoint_sha256``, the path only when there is no hash.
    checkpoint: str | None = None
    checkpoint_sha256: str | None = None
    variant: str | None = identity_field(None)
    record: str = "none"
    max_steps: int | None = identity_field(None)
    image_size: int = identity_field(128)
    #: The ``--perception`` setting (comani.sim.perception_spec); records from before it were
    #: perceived by perception v1 (shoulder camera, per-step sampling with replacement).
    perception: str = identity_field(DEFAULT_SPEC, legacy=LEGACY_SPEC)
    #: What that setting meant (:data:`PERCEPTION_VERSION`: cameras, sampling, tracking);
    #: written from version 3 on (:func:`recorded_perception_version` reads older records).
    perception_version: int = identity_field(PERCEPTION_VERSION,
                                             recorded=recorded_perception_version)
    #: The policy's declared ``point_mode`` (comani.protocol): "track" keeps entity points.
    point_mode: str = identity_field("sample", write_default=False)
    policy_kwargs: dict[str, Any] = field(default_factory=dict, metadata=identity_metadata({}))
    #: The goal predicates and action checkers that judged the episodes; records written before
    #: it was recorded were judged by version 1.
    checkers_version: str = identity_field(CHECKERS_VERSION, legacy="1")
    #: The initial states trial k starts from: the digest of the suite's scene set
    #: (:meth:`SceneSet.digest`). Written only when it is not the set shipped when the field was
    #: added (:data:`LEGACY_SCENE_DIGESTS`), which is what a record without it played; so a
    #: regenerated scene file cannot be resumed into, or paired with, runs of the shipped one.
    scenes: str | None = identity_field(None, write_default=False, recorded=recorded_scenes)
    #: An injected world (``--env-factory``) as ``"module:attribute"``; None is CoMani's
    #: simulator (written only when injected, so records of the simulator are unchanged). A
    #: resume without the injection would mix two worlds in one SR. The episode function is not
    #: identity: its plain and stepwise forms (unbatched and ``--envs-per-worker``) must write
    #: the same records.
    env_factory: str | None = identity_field(None, write_default=False)
    #: The simulator truth the policy is handed (:data:`comani.protocol.PRIVILEGED_KEYS` it
    #: declares, sorted): an oracle's run, never a perception result. Written only where it
    #: differs from what the policy read before runs recorded it (:data:`LEGACY_PRIVILEGED`),
    #: so records of the scripted expert and of every learned policy are unchanged.
    privileged: tuple[str, ...] = identity_field((), recorded=recorded_privileged)
    #: What an action does (:data:`comani.sim.dynamics.SIM_VERSION`, set by the request);
    #: written only above the legacy version 1, so older records read as version 1.
    sim_version: str = identity_field(LEGACY_SIM_VERSION, write_default=False)
    comani_version: str = __version__
    #: The device the policy was asked to run on (``--device``), written only when chosen (so
    #: records made without it stay as they were). Not identity: a run may resume on another
    #: device, and each record says where its episode ran.
    device: str | None = field(default=None, metadata={"write_default": False})

    @property
    def checkpoint_id(self) -> str | None:
        """The weights: their content hash, else the path as given (a label, a missing file)."""
        return self.checkpoint_sha256 or self.checkpoint

    def identity(self) -> dict[str, Any]:
        """What :func:`identity_of` reads back from this config's run.json (one resolution
        of the fields written only where they differ from older records)."""
        return identity_of(self.to_dict())

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["tasks"] = list(self.tasks)
        out["task_code_ids"] = list(self.task_code_ids)
        out["privileged"] = list(self.privileged)
        for f in fields(self):  # fields written only where they change what was run
            stands_for = f.metadata.get("recorded")
            if stands_for is not None and _plain(out[f.name]) == _plain(
                    stands_for({k: v for k, v in out.items() if k != f.name})):
                del out[f.name]  # what a record without the field played
            elif not f.metadata.get("write_default", True) and out[f.name] == f.default:
                del out[f.name]
        return out


def identity_of(config: Mapping[str, Any]) -> dict[str, Any]:
    """The identity stored in a run.json or a record's ``config`` (older ones: legacy values)."""
    out = {f.name: _plain(f.metadata["recorded"](config) if f.metadata.get("recorded")
                          else config.get(f.name, f.metadata["legacy"]))
           for f in fields(RunConfig) if f.metadata.get("identity")}
    out["checkpoint"] = config.get("checkpoint_sha256") or config.get("checkpoint")
    return out


def identity_differences(before: Mapping[str, Any], now: Mapping[str, Any]) -> list[str]:
    """``name: X there, Y now`` for every identity field that differs."""
    return [str(d) for d in field_differences(before, now)]


def _plain(value: Any) -> Any:
    """JSON's view of a value (tuples are lists), so run.json and live configs compare equal."""
    return json.loads(json.dumps(value, default=json_default))


def sha256_of(path: str | os.PathLike[str] | None) -> str | None:
    """Content hash of a checkpoint file, or of every file under a checkpoint directory.

    Records carry it so a result can be traced to the exact weights even if the file at that
    path is later overwritten by a retraining.
    """
    if path is None:
        return None
    root = Path(path)
    if not root.exists():
        raise CoManiFileNotFoundError(
            f"checkpoint {str(root)!r} does not exist; check --checkpoint"
        )
    digest = hashlib.sha256()
    files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
    for file in files:
        if root.is_dir():
            digest.update(file.relative_to(root).as_posix().encode() + b"\0")
        with open(file, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


#: How a refused rerun is fixed (the message of every identity conflict ends with it).
IDENTITY_FIX = "pass another --out to start a new run, or repeat the original options to resume it"


def check_run_identity(out_dir: Path, config: RunConfig,
                       records: Iterable[Mapping[str, Any]]) -> None:
    """Refuse to add to ``out_dir`` unless run.json and every record there are this run.

    Appending episodes of another policy, checkpoint, seed or budget would silently mix two
    results in one table, so a mismatch is an error listing the differences. A run.json with no
    records (a start that failed before its first episode) binds nothing.
    """
    now = config.identity()
    records = list(records)
    run_file = out_dir / RUN_FILE
    sources: list[tuple[str, Mapping[str, Any]]] = []
    if records:
        stored = read_identity(run_file, error=RunConflictError)
        if stored is not None:
            sources.append((str(run_file), stored))
    for number, record in enumerate(records, start=1):
        sources.append((f"{out_dir / EPISODES_FILE} record {number}",
                        record.get("config") or record))
    for where, stored in sources:
        before = identity_of(stored)
        fix = IDENTITY_FIX
        if before["scenes"] != now["scenes"]:
            fix = (f"the {now['suite']} scene file is not the one this run started from: restore "
                   "it (`git checkout comani/data/scenes`) to resume, or pass another --out to "
                   "start a new run")
        check_same_run(out_dir, before, now, fix=fix, error=RunConflictError, source=where)


def write_run_file(out_dir: Path, config: RunConfig) -> None:
    """Write run.json for a run whose first episode is about to be recorded.

    One that already describes recorded episodes keeps every field as written (they were
    checked to be this run) except the plan: a resume that asks for more tasks or trials widens
    ``tasks``/``task_code_ids``/``trials`` to the widest plan asked, so run.json never describes
    a smaller run than its directory holds.
    """
    run_file = out_dir / RUN_FILE
    content = config.to_dict()
    if run_file.exists() and read_episodes(out_dir / EPISODES_FILE):
        stored = read_identity(run_file, error=RunConflictError)
        content = widened_plan(stored, content) if stored is not None else None
        if content is None:
            return
    try:
        write_atomically(run_file, json.dumps(content, indent=2) + "\n")
    except OSError as exc:
        raise write_error(exc, run_file) from None


def widened_plan(stored: Mapping[str, Any], now: Mapping[str, Any]) -> dict[str, Any] | None:
    """``stored`` with the tasks and trials of ``now`` added (the tasks in the order first
    asked, ``trials`` the most asked of any); None when ``now`` asks for nothing more."""
    tasks = list(stored.get("tasks") or [])
    code_ids = list(stored.get("task_code_ids") or [])
    for task, code_id in zip(now.get("tasks") or [], now.get("task_code_ids") or [],
                             strict=True):
        if task not in tasks:
            tasks.append(task)
            code_ids.append(code_id)
    trials = max(int(stored.get("trials") or 0), int(now.get("trials") or 0))
    if tasks == list(stored.get("tasks") or []) and trials == stored.get("trials"):
        return None
    return {**stored, "tasks": tasks, "task_code_ids": code_ids, "trials": trials}


def run_lock(out_dir: Path) -> AbstractContextManager[None]:
    """One evaluation per run directory: a second one would play the same episodes again
    (:func:`comani.run_dir.run_lock`: a ``flock`` that ``kill -9`` never leaves behind)."""
    return shared_run_lock(out_dir, tool="comani evaluate", error=RunLockedError,
                           lock_name=LOCK_FILE, open_error=write_error)


def effective_records(records: Iterable[Mapping[str, Any]]) -> dict[EpisodeKey, Any]:
    """The record that counts for each episode: its first evaluated record, else (no episode
    evaluated yet) its latest error record. Later error records never replace a result."""
    chosen: dict[EpisodeKey, Any] = {}
    for record in records:
        key = EpisodeKey.of(record)
        held = chosen.get(key)
        if held is None or (is_error_record(held)):
            chosen[key] = record
    return chosen


def done_keys(records: Iterable[Mapping[str, Any]]) -> set[EpisodeKey]:
    """Episodes that have a result (error records are not done: a rerun plays them)."""
    return {key for key, record in effective_records(records).items()
            if not is_error_record(record)}


def comparable(record: Any, ignore: frozenset[str] = VOLATILE_FIELDS) -> Any:
    """A record without the fields in ``ignore`` at any depth (by default its timings)."""
    if isinstance(record, Mapping):
        return {k: comparable(v, ignore) for k, v in record.items() if k not in ignore}
    if isinstance(record, list):
        return [comparable(v, ignore) for v in record]
    return record


def compare_runs(run_a: str | os.PathLike[str], run_b: str | os.PathLike[str],
                 ignore: frozenset[str] = VOLATILE_FIELDS) -> list[str]:
    """How two run directories' ``episodes.jsonl`` differ, one line per problem; ``[]`` when
    both hold the same set of episodes, each once, with equal records (``ignore`` aside).

    Records are matched by :class:`EpisodeKey`, so their order (completion order with several
    workers) does not matter.
    """
    problems: list[str] = []
    runs = []
    for run in (Path(run_a), Path(run_b)):
        if not (run / EPISODES_FILE).is_file():
            raise CoManiFileNotFoundError(
                f"{run} holds no {EPISODES_FILE}; give two run directories"
            )
        records = read_episodes(run / EPISODES_FILE)
        evaluated = Counter(EpisodeKey.of(r) for r in records if not is_error_record(r))
        problems.extend(f"{run}: {_describe(key)} is recorded more than once"
                        for key, count in sorted(evaluated.items()) if count > 1)
        keyed: dict[EpisodeKey, Any] = {}
        for key, record in effective_records(records).items():
            if is_error_record(record):
                problems.append(f"{run}: {_describe(key)} could not be evaluated "
                                f"({record.get('error')}); rerun it")
            keyed[key] = comparable(record, ignore)
        runs.append(keyed)
    a, b = runs
    for key in sorted(a.keys() - b.keys()):
        problems.append(f"{_describe(key)} only in {run_a}")
    for key in sorted(b.keys() - a.keys()):
        problems.append(f"{_describe(key)} only in {run_b}")
    for key in sorted(a.keys() & b.keys()):
        problems.extend(f"{_describe(key)}: {path}" for path in _differences(a[key], b[key]))
    return problems


def _describe(key: EpisodeKey) -> str:
    return f"{key.suite} code:{key.code_id} init {key.init_index} {key.switch}"


def _differences(a: Any, b: Any, path: str = "") -> list[str]:
    """Where two JSON values differ, as ``path: a != b`` lines."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for name in sorted(a.keys() | b.keys()):
            where = f"{path}.{name}" if path else name
            if name not in a or name not in b:
                out.append(f"{where} present in one run only")
            else:
                out.extend(_differences(a[name], b[name], where))
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [line for i, (x, y) in enumerate(zip(a, b, strict=True))
                for line in _differences(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {_short(a)} != {_short(b)}"]


def _short(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 60 else text[:57] + "..."


def main(argv: list[str]) -> int:
    """``python -m comani.evaluation.records RUN_A RUN_B``: 0 when they agree, else 1; bad
    directories are one line and exit code 2."""
    if len(argv) != 2:
        print("usage: python -m comani.evaluation.records RUN_A RUN_B", file=sys.stderr)
        return 2
    try:
        found = compare_runs(argv[0], argv[1])
        count = len(effective_records(read_episodes(Path(argv[0], EPISODES_FILE))))
    except (ValueError, OSError, KeyError, TypeError) as exc:
        print(f"Error: {exc}", file=sys.stderr)
        return 2
    for line in found:
        print(line)
    print(f"{len(found)} differences" if found else f"{count} episodes agree (timings aside)")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
