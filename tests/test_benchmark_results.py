"""Every benchmark writes its JSON through one writer, with the same context keys."""

from __future__ import annotations

import json
from pathlib import Path

from comani.benchmark_results import write_benchmark_result


def test_results_carry_the_code_time_and_load_they_were_measured_at(tmp_path: Path) -> None:
    path = write_benchmark_result("bench_x", {"ms": 1.5, "time": "kept"}, tmp_path,
                                  tag="my_pkg:make policy")
    assert path.parent == tmp_path
    assert path.name.startswith("bench_x-my_pkg_make_policy-") and path.suffix == ".json"
    written = json.loads(path.read_text())
    assert written["benchmark"] == "bench_x" and written["ms"] == 1.5
    assert written["time"] == "kept"  # the result's own keys win over the context's
    assert {"comani_version", "source_revision", "machine"} <= set(written)
    machine = written["machine"]
    assert machine["cpus"] >= 1 and len(machine["load_average"]) == 3
    named = write_benchmark_result("bench_x", {}, path=tmp_path / "deep" / "x.json")
    assert named == tmp_path / "deep" / "x.json" and named.exists()
