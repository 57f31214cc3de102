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
    checkout when inside it (so a shipped file does not name the trainer's home), else relative
    to the working directory when inside that (an installed CoMani run from a project folder,
    or another checkout's code run from this one); absolute otherwise. Runs are identified by
    the files' hashes, so the path is for people."""
    if path is None:
        return None
    resolved = Path(path).resolve()
    for root in (REPO_ROOT, Path.cwd().resolve()):
        if resolved.is_relative_to(root):
            return resolved.relative_to(root).as_posix()
    return str(resolved)
