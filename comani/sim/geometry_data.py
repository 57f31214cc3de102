"""The scene entities' collision boxes as package data, to judge recorded states without the
simulator.

``CoManiEnv.geometry`` (:func:`comani.sim.model_index.entity_geometry`) is the assets' and so
the same for every suite and initial state; ``comani/data/geometry.json`` holds it, so analyses
of records (:mod:`comani.metrics.instead`) can run the checkers' predicates on a record's final
state. ``python -m comani.sim.geometry_data`` rewrites the file from the simulator;
tests/test_sim.py checks that the two agree.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from functools import cache
from pathlib import Path

import numpy as np

from comani.sim.state import EntityGeometry
from comani.tasks.vocabulary import Entity

GEOMETRY_FILE = Path(__file__).resolve().parents[1] / "data" / "geometry.json"


def geometry_to_dict(geometry: Mapping[Entity, EntityGeometry]) -> dict[str, dict[str, list]]:
    return {entity.value: {"center": [float(v) for v in box.center],
                           "half_extents": [float(v) for v in box.half_extents]}
            for entity, box in geometry.items()}


@cache
def load_geometry(path: Path = GEOMETRY_FILE) -> dict[Entity, EntityGeometry]:
    """Every posed entity's box in its own body frame, as the simulator computes it."""
    data = json.loads(Path(path).read_text())
    return {Entity(name): EntityGeometry(center=np.asarray(box["center"], dtype=float),
                                         half_extents=np.asarray(box["half_extents"], dtype=float))
            for name, box in data.items()}


def main() -> None:
    from comani.sim.env import make_env

    GEOMETRY_FILE.write_text(json.dumps(geometry_to_dict(make_env("mod").geometry), indent=1)
                             + "\n")
    print(f"wrote {GEOMETRY_FILE}")


if __name__ == "__main__":
    main()
