"""The episode record: what one line of ``episodes.jsonl`` holds, and the one reader and writer.

Every piece of code that makes, reads or writes episode records goes through this module: the
evaluation runner builds its records with :meth:`EpisodeRecord.for_task` and appends them with
:class:`EpisodeWriter`; the metrics read them with :func:`read_record_lines` and check them with
:meth:`EpisodeRecord.from_dict`; tests and demos build theirs with the same constructor. It
imports nothing heavy (no simulator), so reading results stays cheap.

A record is a JSON object, one per line, with the keys of :class:`EpisodeRecord` in field order:
the task under both numberings, the run's identity (``config``, see
:mod:`comani.evaluation.records`), the rollout's ``result`` and provenance. Lines are appended
and flushed one by one, so a crash leaves at worst an unterminated last line: the reader skips it
and the writer cuts it off before it appends.
"""

from __future__ import annotations

import errno
import json
import math
import os
from collections.abc import Callable, Iterable, Mapping
from contextlib import suppress
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from comani import __version__
from comani.errors import CoManiError
from comani.protocol import PRIVILEGED_KEYS

if TYPE_CHECKING:
    from comani.tasks import Task

#: The files of a run directory (:mod:`comani.evaluation.records` describes the layout).
RUN_FILE = "run.json"
EPISODES_FILE = "episodes.jsonl"
#: Bump when a record's fields change meaning (readers check it; a record without ``schema`` is
#: schema 1). 2: ``status``/``error`` (error records), ``checkers_version`` and the identity
#: fields in ``config``.
RECORD_SCHEMA = 2
#: ``status`` of a record for an episode that could not be evaluated (absent: evaluated).
ERROR_STATUS = "error"
#: Switching modes a record may name.
SWITCHES = ("es", "ss")
#: Keys every record has (an error record has no ``result``), and those of its result.
REQUIRED_KEYS = ("suite", "paper_index", "code_id", "instruction", "init_index", "switch",
                 "policy", "variant", "result")
REQUIRED_RESULT_KEYS = ("success", "acsr", "subtasks")
REQUIRED_SUBTASK_KEYS = ("completed_step", "goal_at_end")
#: Fields the leakage guard adds (its ``record_fields``), written together.
PROVENANCE_KEYS = ("training_data", "trained_on", "allow_leakage", "leakage")
#: Fields of an error record, written together when ``status`` is set.
STATUS_KEYS = ("status", "error", "error_type")
#: Keys every record carries, in their order on disk (the optional groups follow them).
ALWAYS_WRITTEN = ("schema", "comani_version", "checkers_version", "suite", "paper_index",
                  "code_id", "split", "instruction", "init_index", "switch", "seed", "policy",
                  "checkpoint", "checkpoint_sha256", "variant", "config", "result", "wall_time",
                  "replay")
#: Written only when true: the policy ran in a process of its own (``--isolate``). Absent in
#: in-process records and in those from before the field; never part of the identity.
ISOLATED_KEY = "policy_isolated"
#: Record fields (at any depth) that legitimately differ between two plays of one episode
#: (isolation changes where the policy runs, never a result).
VOLATILE_FIELDS = frozenset({"wall_time", ISOLATED_KEY})


#: What each registered policy read of the simulator's truth (``comani.protocol``'s privileged
#: keys) before runs recorded it: every policy was handed it then, and only the scripted expert
#: read it. A config without ``privileged`` stands for this; a run that matches it leaves the
#: field out (so those records are unchanged).
LEGACY_PRIVILEGED: dict[str, tuple[str, ...]] = {"scripted": ("object_names", "object_poses")}


def recorded_privileged(config: Mapping[str, Any], where: str = "config") -> tuple[str, ...]:
    """The privileged keys a run.json or a record's ``config`` says its policy was handed
    (sorted); for configs written before runs recorded it, :data:`LEGACY_PRIVILEGED`. Anything
    but a list of those keys is a :class:`RecordError` naming ``where``."""
    if "privileged" not in config:
        return LEGACY_PRIVILEGED.get(str(config.get("policy")), ())
    stored = config["privileged"]
    if not isinstance(stored, (list, tuple)) or not set(stored) <= PRIVILEGED_KEYS:
        raise RecordError(f"{where}: config.privileged must list some of "
                          f"{sorted(PRIVILEGED_KEYS)}, got {stored!r:.80}: the record was "
                          "edited; restore it, or delete its line and resume the run to play "
                          "the episode again")
    return tuple(sorted(stored))


class RecordError(CoManiError, ValueError):
    """An episode record that cannot be read; the message names the file, line and fix."""


class RecordsCorruptError(RecordError):
    """An ``episodes.jsonl`` line other than an unterminated last one is not JSON."""


class DiskFullError(CoManiError, ValueError):
    """A record could not be written for lack of space (what was written before is kept)."""


@dataclass
class EpisodeRecord:
    """One episode's record. Field order is the key order on disk.

    Optional groups are written only when present: the provenance fields when ``training_data``
    is set, the error fields when ``status`` is, ``policy_isolated`` when true. Keys this
    version does not know are kept in ``extra`` (written last), so reading and rewriting a
    record loses nothing.
    """

    suite: str
    paper_index: int
    code_id: int
    instruction: str
    init_index: int
    switch: str
    policy: str
    variant: str | None
    #: The rollout's result (comani.evaluation.rollout); None in an error record.
    result: dict[str, Any] | None
    schema: int = RECORD_SCHEMA
    comani_version: str | None = None
    checkers_version: str | None = None
    split: str | None = None
    seed: int | None = None
    checkpoint: str | None = None
    checkpoint_sha256: str | None = None
    #: The run's configuration (RunConfig.to_dict), identity included.
    config: dict[str, Any] | None = None
    wall_time: float | None = None
    replay: str | None = None
    training_data: str | None = None
    trained_on: Any = None
    allow_leakage: bool = False
    leakage: list[Any] = field(default_factory=list)
    status: str | None = None
    error: str | None = None
    error_type: str | None = None
    policy_isolated: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def for_task(cls, task: Task, init_index: int, *, policy: str, switch: str = "es",
                 variant: str | None = None, result: Mapping[str, Any] | None = None,
                 **fields_: Any) -> EpisodeRecord:
        """A record of ``task`` (both numberings, split and instruction from the registry), made
        by this version of CoMani unless ``comani_version`` says otherwise."""
        fields_.setdefault("comani_version", __version__)
        return cls(suite=task.suite.value, paper_index=task.paper_index.value,
                   code_id=task.code_id.value, split=task.split.value,
                   instruction=task.instruction, init_index=init_index, switch=switch,
                   policy=policy, variant=variant,
                   result=None if result is None else dict(result), **fields_)

    @property
    def is_error(self) -> bool:
        """Whether the episode could not be evaluated (a rerun plays it again)."""
        return self.status == ERROR_STATUS

    def to_dict(self) -> dict[str, Any]:
        """The JSON object written to ``episodes.jsonl``."""
        out = {name: getattr(self, name) for name in ALWAYS_WRITTEN}
        if self.training_data is not None:
            out.update((name, getattr(self, name)) for name in PROVENANCE_KEYS)
        if self.status:
            out.update((name, getattr(self, name)) for name in STATUS_KEYS)
        if self.policy_isolated:
            out[ISOLATED_KEY] = True
        out.update(self.extra)
        return out

    @classmethod
    def from_dict(cls, raw: Any, where: str) -> EpisodeRecord:
        """Check one parsed line against the schema; errors name ``where`` (``file:line``).

        Extra keys are kept in ``extra``; the task's existence is the registry's to check
        (comani.metrics).
        """
        error_record = isinstance(raw, Mapping) and raw.get("status") == ERROR_STATUS
        required = [k for k in REQUIRED_KEYS if not (error_record and k == "result")]
        _need(raw, required, "the record", where)
        schema = raw.get("schema", 1)
        if not isinstance(schema, int) or schema > RECORD_SCHEMA:
            raise RecordError(f"{where}: record schema {schema!r} is newer than this reader "
                              f"({RECORD_SCHEMA}); update CoMani to read it")
        for key in ("paper_index", "code_id"):
            _integer(raw[key], key, where)
        if not error_record:
            _check_result(raw, where)
        known = {f.name for f in fields(cls)} - {"extra"}
        values = {key: value for key, value in raw.items() if key in known}
        values.setdefault("schema", 1)  # records from before the field were schema 1
        values.setdefault("result", None)  # an error record may leave it out
        return cls(**values, extra={k: v for k, v in raw.items() if k not in known})


def shortfall(trained_on: Any) -> str | None:
    """Why a record's model counts as under-trained, from ``trained_on["training"]``
    (comani.provenance.training_length): its last run stopped before its planned steps, or
    the lineage trained fewer steps than the named config's recipe. None when it trained to
    length or the record does not say (older records, unknown training data)."""
    training = trained_on.get("training") if isinstance(trained_on, Mapping) else None
    if not isinstance(training, Mapping):
        return None
    step, run_steps = training.get("step"), training.get("run_steps")
    if isinstance(step, int) and isinstance(run_steps, int) and step < run_steps:
        return f"its training stopped at step {step:,} of {run_steps:,}"
    steps, recipe_steps = training.get("steps"), training.get("recipe_steps")
    if isinstance(steps, int) and isinstance(recipe_steps, int) and steps < recipe_steps:
        return (f"trained {steps:,} steps, {training.get('config') or 'its config'}'s recipe "
                f"is {recipe_steps:,}")
    return None


def _need(mapping: Any, keys: Iterable[str], what: str, where: str) -> None:
    if not isinstance(mapping, Mapping):
        raise RecordError(f"{where}: {what} must be a JSON object, got {type(mapping).__name__}")
    missing = [k for k in keys if k not in mapping]
    if missing:
        raise RecordError(f"{where}: {what} lacks required key(s) {', '.join(missing)}")


def _integer(value: Any, key: str, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise RecordError(f"{where}: {key} must be an integer, got {value!r}")
    return value


def _bool(value: Any, key: str, where: str) -> bool:
    if not isinstance(value, bool):
        raise RecordError(f"{where}: {key} must be true or false, got {value!r}")
    return value


def _check_result(raw: Mapping[str, Any], where: str) -> None:
    """The parts of an evaluated record the metrics rely on: switch, initial state, result."""
    result = raw["result"]
    _need(result, REQUIRED_RESULT_KEYS, "result", where)
    if str(raw["switch"]).lower() not in SWITCHES:
        raise RecordError(f"{where}: switch must be 'es' or 'ss', got {raw['switch']!r}")
    _integer(raw["init_index"], "init_index", where)
    subtasks = result["subtasks"]
    if not isinstance(subtasks, list):
        raise RecordError(f"{where}: result.subtasks must be a list, got {subtasks!r:.80}")
    for i, sub in enumerate(subtasks):
        _need(sub, REQUIRED_SUBTASK_KEYS, f"result.subtasks[{i}]", where)
        step = sub["completed_step"]
        if step is not None and (isinstance(step, bool) or not isinstance(step, int)):
            raise RecordError(f"{where}: subtasks[{i}].completed_step must be an int or null")
        _bool(sub["goal_at_end"], f"subtasks[{i}].goal_at_end", where)
    _bool(result["success"], "result.success", where)
    _bool(result["acsr"], "result.acsr", where)


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


def read_record_lines(path: Path, on_cut_off: Callable[[str, str], None] | None = None
                      ) -> list[tuple[int, Any]]:
    """``(line number, parsed JSON)`` of every complete line of an ``episodes.jsonl``.

    An unterminated last line that is not JSON (what a crash mid-write leaves) is skipped, after
    ``on_cut_off(where, json_error)`` if given; a bad line anywhere else raises
    :class:`RecordsCorruptError` naming it. A missing file holds no records.
    """
    if not path.exists():
        return []
    lines = path.read_bytes().split(b"\n")
    out = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            out.append((number, json.loads(line)))
        except json.JSONDecodeError as exc:
            if number == len(lines):  # the unterminated tail a crash leaves behind
                if on_cut_off is not None:
                    on_cut_off(f"{path}:{number}", exc.msg)
                continue
            raise RecordsCorruptError(
                f"{path}:{number}: not valid JSON ({exc.msg}); remove or repair that line"
            ) from None
    return out


def read_episodes(path: Path) -> list[dict[str, Any]]:
    """All complete records as plain dicts, in file order (see :func:`read_record_lines`)."""
    return [raw for _, raw in read_record_lines(path)]


def is_error_record(record: EpisodeRecord | Mapping[str, Any]) -> bool:
    """Whether ``record`` says the episode could not be evaluated (a rerun plays it again)."""
    if isinstance(record, EpisodeRecord):
        return record.is_error
    return record.get("status") == ERROR_STATUS


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def record_line(record: EpisodeRecord | Mapping[str, Any]) -> str:
    """One record as its ``episodes.jsonl`` line (strict JSON: NaN and inf become null)."""
    data = record.to_dict() if isinstance(record, EpisodeRecord) else record
    return json.dumps(_finite(data), allow_nan=False, default=json_default)


class EpisodeWriter:
    """Appends one record per line and, when ``durable``, makes it reach the disk before the
    next episode starts (``kill -9`` then loses at most the episode in flight)."""

    def __init__(self, path: Path, durable: bool = True) -> None:
        self.path = path
        self.durable = durable
        try:
            _drop_unterminated_tail(path)
            self._handle = _open_for_append(path)
        except OSError as exc:
            raise write_error(exc, path) from None
        self.written = 0

    def append(self, record: EpisodeRecord | Mapping[str, Any]) -> None:
        """Write one line, or raise :class:`DiskFullError` leaving the file as it was."""
        line = record_line(record)
        size = os.fstat(self._handle.fileno()).st_size
        try:
            self._handle.write(line + "\n")
            self._handle.flush()
            if self.durable:
                os.fsync(self._handle.fileno())
        except OSError as exc:
            self._cut_back_to(size)
            raise write_error(exc, self.path, self.written) from None
        self.written += 1

    def _cut_back_to(self, size: int) -> None:
        """Drop a partly written line (and anything buffered), so the file ends on a record."""
        with suppress(OSError):  # the buffered rest of the line is what we are dropping
            self._handle.close()
        with open(self.path, "r+b") as handle:
            handle.truncate(size)
        self._handle = _open_for_append(self.path)

    def close(self) -> None:
        self._handle.close()

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_records(path: Path, records: Iterable[EpisodeRecord | Mapping[str, Any]]) -> Path:
    """Replace ``path`` with these records (fixtures, demos, rewritten runs)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)
    with EpisodeWriter(path, durable=False) as writer:
        for record in records:
            writer.append(record)
    return path


def _open_for_append(path: Path) -> IO[str]:
    return open(path, "a", encoding="utf-8")


def write_error(exc: OSError, path: Path, written: int | None = None) -> ValueError | OSError:
    """A full disk or a read-only directory as one line naming the path; others unchanged."""
    kept = ("" if written is None else
            f"; the {written} episode(s) recorded before are kept, rerun the same command to "
            "resume")
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return DiskFullError(f"no space left on {path.parent} (writing {path.name}); free some "
                             f"space{kept or ', then rerun'}")
    if exc.errno in (errno.EACCES, errno.EROFS, errno.EPERM):
        return PermissionError(f"cannot write {path} ({exc.strerror}); pass another --out")
    return exc


def _drop_unterminated_tail(path: Path) -> None:
    """Cut a partial last line off, so the next record does not get glued onto it."""
    if not path.exists() or path.stat().st_size == 0:
        return
    data = path.read_bytes()
    if data.endswith(b"\n"):
        return
    with open(path, "r+b") as handle:
        handle.truncate(data.rfind(b"\n") + 1)


def _finite(value: Any) -> Any:
    """NaN and inf become null: strict JSON, readable by every tool (a NaN policy's progress)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {key: _finite(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(item) for item in value]
    return value


def json_default(value: Any) -> Any:
    """numpy scalars and arrays, enums and paths, which EpisodeResult dicts may contain."""
    if hasattr(value, "tolist"):
        return _finite(value.tolist())
    if hasattr(value, "value"):
        return value.value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"cannot write {type(value).__name__} to a JSON record")
