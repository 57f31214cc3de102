"""What an evaluation run writes to disk, and how a rerun finds what is already done.

A run directory holds ``run.json`` (the run's identity and its latest configuration) and
``episodes.jsonl`` (one JSON line per finished episode, appended as each one finishes). Records
are append-only and flushed to disk one by one, so ``kill -9`` loses at most the episode in
flight and at worst leaves a truncated last line, which the writer cuts off before it appends.

``python -m comani.evaluation.records RUN_A RUN_B`` checks that two run directories hold the
same episodes with the same records (timings aside), e.g. a local and a Ray run, or a resumed
run and an uninterrupted one.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from comani import __version__

RUN_FILE = "run.json"
EPISODES_FILE = "episodes.jsonl"
REPLAYS_DIR = "replays"
#: Bump when a record's fields change meaning (readers check it).
RECORD_SCHEMA = 1
#: run.json fields that must agree before a rerun may append to a directory.
IDENTITY_FIELDS = ("policy", "checkpoint", "checkpoint_sha256", "variant", "suite")
#: Record fields (at any depth) that legitimately differ between two plays of one episode.
VOLATILE_FIELDS = frozenset({"wall_time"})


class RunConflictError(ValueError):
    """The output directory belongs to a different run (policy, checkpoint or suite)."""


class RecordsCorruptError(ValueError):
    """An ``episodes.jsonl`` line other than the last one cannot be read."""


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


@dataclass(frozen=True)
class RunConfig:
    """Everything that decides which episodes a run plays and how (written to run.json)."""

    policy: str
    suite: str
    tasks: tuple[int, ...]  # paper indices, in the order given
    task_code_ids: tuple[int, ...]  # the same tasks' code IDs (records always carry both)
    trials: int
    switch: str
    seed: int
    checkpoint: str | None = None
    checkpoint_sha256: str | None = None
    variant: str | None = None
    record: str = "none"
    max_steps: int | None = None
    policy_kwargs: dict[str, Any] = field(default_factory=dict)
    comani_version: str = __version__

    def identity(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in IDENTITY_FIELDS}

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["tasks"] = list(self.tasks)
        out["task_code_ids"] = list(self.task_code_ids)
        return out


def sha256_of(path: str | os.PathLike[str] | None) -> str | None:
    """Content hash of a checkpoint file, or of every file under a checkpoint directory.

    Records carry it so a result can be traced to the exact weights even if the file at that
    path is later overwritten by a retraining.
    """
    if path is None:
        return None
    root = Path(path)
    if not root.exists():
        raise FileNotFoundError(f"checkpoint {str(root)!r} does not exist; check --checkpoint")
    digest = hashlib.sha256()
    files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
    for file in files:
        if root.is_dir():
            digest.update(file.relative_to(root).as_posix().encode() + b"\0")
        with open(file, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def prepare_run_dir(out_dir: Path, config: RunConfig) -> None:
    """Create ``out_dir`` or check that it holds the same run; then (re)write run.json.

    Appending episodes of another policy or checkpoint would silently mix two methods' results
    in one table, so a mismatch is an error rather than a warning.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    run_file = out_dir / RUN_FILE
    if run_file.exists():
        previous = json.loads(run_file.read_text())
        before = {name: previous.get(name) for name in IDENTITY_FIELDS}
        now = config.identity()
        differing = [name for name in IDENTITY_FIELDS if before[name] != now[name]]
        if differing:
            detail = "; ".join(f"{n}: {before[n]!r} there, {now[n]!r} now" for n in differing)
            raise RunConflictError(
                f"{out_dir} holds a different run ({detail}); pass another --out to start a new "
                "run, or repeat the original options to resume it"
            )
    tmp = run_file.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    tmp.replace(run_file)


def read_episodes(path: Path) -> list[dict[str, Any]]:
    """All complete records; a truncated last line (a crash mid-write) is ignored."""
    if not path.exists():
        return []
    lines = path.read_bytes().split(b"\n")
    records = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if number == len(lines):  # the unterminated tail a crash leaves behind
                continue
            raise RecordsCorruptError(
                f"{path}:{number} is not a JSON record; remove that line to resume the run"
            ) from None
    return records


def done_keys(records: Iterable[Mapping[str, Any]]) -> set[EpisodeKey]:
    return {EpisodeKey.of(r) for r in records}


class EpisodeWriter:
    """Appends one record per line and makes it durable before the next episode starts."""

    def __init__(self, path: Path) -> None:
        self.path = path
        _drop_unterminated_tail(path)
        self._handle = open(path, "a", encoding="utf-8")  # noqa: SIM115 - lives with the writer

    def append(self, record: Mapping[str, Any]) -> None:
        line = json.dumps(_finite(record), allow_nan=False, default=_json_default)
        self._handle.write(line + "\n")
        self._handle.flush()
        os.fsync(self._handle.fileno())

    def close(self) -> None:
        self._handle.close()

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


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


def _json_default(value: Any) -> Any:
    """numpy scalars and arrays, enums and paths, which EpisodeResult dicts may contain."""
    if hasattr(value, "tolist"):
        return _finite(value.tolist())
    if hasattr(value, "value"):
        return value.value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"cannot write {type(value).__name__} to a JSON record")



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
        keyed: dict[EpisodeKey, Any] = {}
        for record in read_episodes(run / EPISODES_FILE):
            key = EpisodeKey.of(record)
            if key in keyed:
                problems.append(f"{run}: {_describe(key)} is recorded more than once")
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


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python -m comani.evaluation.records RUN_A RUN_B")
    found = compare_runs(sys.argv[1], sys.argv[2])
    for line in found:
        print(line)
    count = len(read_episodes(Path(sys.argv[1], EPISODES_FILE)))
    print(f"{len(found)} differences" if found else f"{count} episodes agree (timings aside)")
    sys.exit(1 if found else 0)
