"""One writer for ``benchmarks/results/<name>[-<tag>]-<time>.json``.

This project's machines drift in speed (the same code measured 35% apart within a session), so
a timing is comparable only with its context: which code (git revision), when, and how busy the
machine was. Every benchmark writes through :func:`write_benchmark_result`, which adds that
context under the same keys everywhere (:func:`machine_context`), so results can be read side
by side without knowing which script made them.
"""

from __future__ import annotations

import json
import os
import platform
import re
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from comani.paths import REPO_ROOT

#: Where ``comani bench`` and the scripts in benchmarks/ write by default.
RESULTS_DIR = REPO_ROOT / "benchmarks" / "results"


def machine_context() -> dict[str, Any]:
    """The code, time and machine a measurement was taken on (the keys every result has)."""
    from comani import __version__, source_revision

    return {"comani_version": __version__, "source_revision": source_revision(),
            "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "machine": {"cpus": os.cpu_count(),
                        "load_average": [round(v, 2) for v in os.getloadavg()],
                        "processor": platform.processor() or platform.machine(),
                        "platform": platform.platform(),
                        "python": platform.python_version()}}


def write_benchmark_result(name: str, result: Mapping[str, Any],
                           out_dir: str | Path | None = None, *, tag: str | None = None,
                           path: str | Path | None = None) -> Path:
    """Write ``result`` with ``benchmark: name`` and :func:`machine_context` added (keys the
    result already has win) to ``out_dir/<name>[-<tag>]-<UTC time>.json``, or to ``path``."""
    record = {"benchmark": name, **machine_context(), **dict(result)}
    if path is None:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        label = f"{name}-{_safe(tag)}" if tag else name
        path = Path(out_dir if out_dir is not None else RESULTS_DIR) / f"{label}-{stamp}.json"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=2) + "\n")
    return path


def _safe(text: str) -> str:
    """A file-name-safe form of a tag (a policy may be ``module:function``)."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)
