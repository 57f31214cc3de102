"""CoMani: a benchmark for compositional robot manipulation (does the policy follow the
instruction, or a visual shortcut?)."""

__version__ = "0.1.0"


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
