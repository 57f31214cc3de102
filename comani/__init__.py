"""CoMani: a benchmark for compositional robot manipulation (does the policy follow the
instruction, or a visual shortcut?)."""

import os as _os
import sys as _sys

__version__ = "0.1.0"

# Headless rendering by default on Linux (Mesa EGL works on CPU-only machines). MuJoCo and
# robosuite read MUJOCO_GL when they are first imported, so it is set here, before either can
# be; a value the user set is kept.
if _sys.platform.startswith("linux"):
    _os.environ.setdefault("MUJOCO_GL", "egl")


def source_revision() -> str | None:
    """The git commit of this checkout, with ``-dirty`` for uncommitted changes to tracked
    files, so a benchmark result says which code it measured (None outside a git checkout)."""
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():  # an installed copy, not this checkout
        return None
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], check=True,
                                capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "diff", "--quiet", "HEAD"],
                               capture_output=True).returncode != 0
    except (OSError, subprocess.CalledProcessError):
        return None
    return commit + ("-dirty" if dirty else "")
