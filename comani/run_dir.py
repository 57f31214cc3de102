"""The run-directory machinery that ``comani generate``, ``evaluate`` and ``train`` share.

A resumable run keeps its state in a directory: a ``LOCK`` (one writer at a time), an identity
file (the settings that decide its result: ``run.json``, a dataset's ``plan.json``) and its
finished work (records, part files, checkpoints). A rerun takes the lock, checks that its own
identity equals the stored one field by field, and plays only what is not done yet. Each tool
keeps its own file names and formats; this module owns how they are locked, written, compared
and resumed, so the three behave and word their refusals alike.
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, TypeVar

from comani.errors import CoManiError
from comani.processes import pid_alive

LOCK_FILE = "LOCK"
Item = TypeVar("Item")


class RunDirLockedError(CoManiError, ValueError):
    """Another process is writing to the same run directory."""


class RunDirConflictError(CoManiError, ValueError):
    """The directory holds a run with another identity."""


# ------------------------------------------------------------------------------------------
# The lock
# ------------------------------------------------------------------------------------------


@contextmanager
def run_lock(directory: Path, *, tool: str, error: type[Exception] = RunDirLockedError,
             lock_name: str = LOCK_FILE,
             open_error: Callable[[OSError, Path], Exception] | None = None) -> Iterator[None]:
    """One writer per run directory: a second one would redo (and race on) the same work.

    An advisory ``flock`` on ``directory/LOCK``, which holds the owner's pid for the message
    (``tool`` names the command, e.g. ``comani evaluate``). The kernel drops the lock when its
    owner dies, so a LOCK left by ``kill -9`` never blocks the rerun. ``directory`` must exist;
    ``open_error`` turns a LOCK that cannot be created (a read-only or full disk) into the
    tool's own error.
    """
    path = directory / lock_name
    for _ in range(3):  # the holder unlinks LOCK on release: lock the file that is there now
        handle = _take_lock(path, directory, tool, error, open_error)
        try:
            if os.stat(path).st_ino == os.fstat(handle.fileno()).st_ino:
                break
        except FileNotFoundError:
            pass
        handle.close()
    else:
        raise error(f"another `{tool}` keeps taking {path}; rerun later")
    try:
        handle.seek(0)
        handle.truncate()
        handle.write(str(os.getpid()))
        handle.flush()
        yield
    finally:
        path.unlink(missing_ok=True)
        handle.close()


def _take_lock(path: Path, directory: Path, tool: str, error: type[Exception],
               open_error: Callable[[OSError, Path], Exception] | None) -> IO[str]:
    """Open ``path`` and take its lock, or raise ``error`` naming the holder and the fix."""
    try:
        handle = open(path, "a+", encoding="utf-8")  # noqa: SIM115 - held for the whole run
    except OSError as exc:
        if open_error is None:
            raise
        raise open_error(exc, path) from None
    handle.seek(0)
    text = handle.read().strip()
    owner = int(text) if text.isdigit() else -1
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        held_elsewhere = False
    except BlockingIOError:
        held_elsewhere = True
    except OSError:  # a filesystem without flock (some NFS): trust the recorded pid
        held_elsewhere = owner > 0 and owner != os.getpid() and pid_alive(owner)
    if held_elsewhere:
        handle.close()
        if owner > 0 and not pid_alive(owner):  # a child it forked (a data loader) outlives it
            raise error(f"{path} is still held by a process left by `{tool}` (pid {owner}, "
                        "now gone); wait a few seconds for it to exit, then rerun")
        who = f" (pid {owner})" if owner > 0 else ""
        raise error(f"another `{tool}`{who} is writing {directory}; wait for it to finish, or "
                    "stop it, then rerun")
    return handle


# ------------------------------------------------------------------------------------------
# The identity file
# ------------------------------------------------------------------------------------------


def write_atomically(path: Path, text: str) -> None:
    """Write ``path`` through ``<name>.tmp`` and a rename: a crash leaves the old file or the
    new one, never half of one (a torn identity file would refuse every rerun)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text)
        tmp.replace(path)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise


def read_identity(path: Path, *, error: type[Exception] = RunDirConflictError,
                  fix: str = "move the directory aside or pass another --out"
                  ) -> dict[str, Any] | None:
    """The stored identity (None when there is no file); an unreadable one is ``error``."""
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise error(f"{path} cannot be read ({exc}); {fix}") from None


@dataclass(frozen=True)
class Difference:
    """One identity field that differs between the stored run and this one."""

    name: str
    before: Any
    now: Any

    def __str__(self) -> str:
        return f"{self.name}: {self.before!r} there, {self.now!r} now"


def field_differences(before: Mapping[str, Any], now: Mapping[str, Any],
                      ignore: Iterable[str] = ()) -> list[Difference]:
    """Every field (``now``'s order, then those only stored) whose values differ; a field
    missing on one side reads as None, and fields in ``ignore`` may change freely."""
    skipped = set(ignore)
    names = [*now, *sorted(set(before) - set(now))]
    return [Difference(name, before.get(name), now.get(name)) for name in names
            if name not in skipped and before.get(name) != now.get(name)]


def check_same_run(where: Path | str, before: Mapping[str, Any], now: Mapping[str, Any], *,
                   fix: str, error: type[Exception] = RunDirConflictError,
                   source: str | None = None, ignore: Iterable[str] = ()) -> None:
    """Refuse to add to ``where`` unless the stored identity ``before`` equals ``now``.

    The message names every differing field (``seed: 0 there, 7 now``), where the stored value
    was read (``source``) and ``fix`` (a new --out, or the option that differs).
    """
    differing = field_differences(before, now, ignore)
    if differing:
        found = f"; in {source}" if source else ""
        raise error(f"{where} holds a different run ({'; '.join(map(str, differing))}{found}); "
                    f"{fix}")


# ------------------------------------------------------------------------------------------
# The resume point
# ------------------------------------------------------------------------------------------


def remaining(planned: Iterable[Item], is_done: Callable[[Item], bool]) -> list[Item]:
    """The planned work a rerun still has to do, in plan order (what resume starts from)."""
    return [item for item in planned if not is_done(item)]
