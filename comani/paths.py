"""How records and provenance name files: relative to the checkout when inside it, so a run
directory or a shipped checkpoint does not carry one machine's absolute paths. A leaf module
(the evaluation records and the training provenance both import it)."""

from __future__ import annotations

import os
from pathlib import Path

#: The checkout (records and provenance name files inside it relative to it).
REPO_ROOT = Path(__file__).resolve().parents[1]


def portable_path(path: str | os.PathLike[str] | None) -> str | None:
    """A checkpoint or dataset path as records and provenance store it: relative to the
    checkout when inside it (so a shipped file does not name the trainer's home)."""
    if path is None:
        return None
    resolved = Path(path).resolve()
    try:
        return resolved.relative_to(REPO_ROOT).as_posix()
    except ValueError:
        return str(resolved)
