"""Guard for refactors of the record path: the scripted expert, re-run through
``comani.evaluation``, writes the same records as the committed runs, field by field.

A committed run is copied, a few of its records are removed, and the ordinary resume plays
exactly those episodes again under the run's own identity (tasks, trials, seed), so the new
records must equal the removed ones. Only the fields in :data:`MACHINE_DEPENDENT` may differ.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest

from comani.evaluation.records import EPISODES_FILE, EpisodeKey, read_episodes

REPO = Path(__file__).resolve().parents[1]
#: Record fields (at any depth) that legitimately differ between two plays of one episode:
#: ``wall_time`` (top level and ``result.wall_time``) is a measured duration. Records carry no
#: host name and no timestamp.
MACHINE_DEPENDENT = frozenset({"wall_time"})

#: (committed run, [(paper index, initial state)]): two Mod tasks and one Act task.
REPLAYED = [
    ("scripted-mod", "mod", [(0, 1), (13, 0)]),
    ("scripted-act", "act", [(0, 1)]),
]


def _differences(committed: Any, replayed: Any, path: str = "") -> list[str]:
    """``path: committed != replayed`` for every differing leaf (``MACHINE_DEPENDENT`` aside)."""
    if isinstance(committed, dict) and isinstance(replayed, dict):
        out = []
        for name in sorted(committed.keys() | replayed.keys()):
            if name in MACHINE_DEPENDENT:
                continue
            where = f"{path}.{name}" if path else name
            if name not in committed or name not in replayed:
                out.append(f"{where}: present in one record only")
            else:
                out.extend(_differences(committed[name], replayed[name], where))
        return out
    if isinstance(committed, list) and isinstance(replayed, list):
        if len(committed) != len(replayed):
            return [f"{path}: {len(committed)} items != {len(replayed)}"]
        return [line for i, (a, b) in enumerate(zip(committed, replayed, strict=True))
                for line in _differences(a, b, f"{path}[{i}]")]
    same = type(committed) is type(replayed) and committed == replayed
    return [] if same else [f"{path}: {committed!r:.60} != {replayed!r:.60}"]


@pytest.mark.sim
@pytest.mark.parametrize(("run_name", "suite", "episodes"), REPLAYED,
                         ids=[name for name, _, _ in REPLAYED])
def test_scripted_records_equal_the_committed_ones(
        tmp_path: Path, run_name: str, suite: str, episodes: list[tuple[int, int]]) -> None:
    from comani.evaluation.runner import evaluate

    run = tmp_path / run_name
    shutil.copytree(REPO / "results" / "runs" / run_name, run)
    lines = (run / EPISODES_FILE).read_text(encoding="utf-8").splitlines(keepends=True)
    removed: dict[EpisodeKey, dict[str, Any]] = {}
    kept = []
    for line in lines:
        record = json.loads(line)
        if (record["paper_index"], record["init_index"]) in episodes:
            removed[EpisodeKey.of(record)] = record
        else:
            kept.append(line)
    assert len(removed) == len(episodes), "a chosen episode is not in the committed run"
    (run / EPISODES_FILE).write_text("".join(kept), encoding="utf-8")

    summary = evaluate("scripted", suite, out_dir=run, progress=False)

    assert summary.ran == len(episodes)
    replayed = {EpisodeKey.of(r): r for r in read_episodes(run / EPISODES_FILE)[len(kept):]}
    assert replayed.keys() == removed.keys()
    for key, committed in removed.items():
        differing = _differences(committed, replayed[key])
        assert not differing, f"{key}: " + "; ".join(differing[:10])
        assert list(replayed[key]) == list(committed), f"{key}: keys in another order"
