"""Stored scene sets: the matched initial states of each suite, their file format and loading.

State k is one scene (object poses + knob angle) used by *every* task of the suite, so two
trials with the same k differ only in the instruction. The sets are stored as small JSON files in
``comani/data/scenes/``; :meth:`CoManiEnv.reset` loads state k from there. A file records its
format version, seed, generator settings and which validations ran. Loading needs no simulator;
drawing and validating new sets is :mod:`comani.sim.scene_generation`.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from comani.errors import CoManiError
from comani.sim.state import Pose
from comani.tasks.vocabulary import Entity, Suite

#: Bump when the file format or the generator changes what a state means.
SCENE_VERSION = 1

#: The scene sets every run played before runs recorded theirs (``RunConfig.scenes``): the
#: files shipped since 2026-12-13, unchanged since. Hard-coded, not read from today's files, so
#: a regenerated file cannot make an old record claim the new states.
LEGACY_SCENE_DIGESTS = {"mod": "9e84b62c957a5cc3", "act": "aba1365e8020cf49",
                        "seq": "8651a13b2ffa7fb8"}


class SceneFileError(CoManiError, RuntimeError):
    """A scene file is missing, from another format version, or does not validate."""


@dataclass(frozen=True)
class SceneState:
    """One matched initial state: where every object rests, and the knob angle."""

    index: int
    poses: dict[Entity, Pose]
    knob_angle: float

    def placements(self) -> dict[Entity, np.ndarray]:
        return {e: np.concatenate([p.pos, p.quat]) for e, p in self.poses.items()}

    def to_dict(self) -> dict[str, object]:
        return {
            "index": self.index,
            "poses": {e.value: [round(v, 6) for v in p.to_list()] for e, p in self.poses.items()},
            "knob_angle": round(float(self.knob_angle), 6),
        }

    @classmethod
    def from_dict(cls, data: dict) -> SceneState:
        return cls(
            index=int(data["index"]),
            poses={Entity(k): Pose.from_list(v) for k, v in data["poses"].items()},
            knob_angle=float(data["knob_angle"]),
        )


@dataclass(frozen=True)
class SceneSet:
    """All initial states of one suite, with how they were made."""

    suite: Suite
    seed: int
    states: tuple[SceneState, ...]
    version: int = SCENE_VERSION
    meta: dict[str, object] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.states)

    def state(self, index: int) -> SceneState:
        if isinstance(index, bool) or not isinstance(index, int | np.integer):
            raise TypeError(f"init index must be an int, got {index!r}")
        if not 0 <= index < len(self.states):
            raise IndexError(
                f"{self.suite.title} has initial states 0-{len(self.states) - 1}, not {index}; "
                f"regenerate with `comani scenes --suite {self.suite.value} --count N` for more"
            )
        return self.states[int(index)]

    def digest(self) -> str:
        """A short content hash of the states (not of the file's metadata): two runs whose
        digests agree started trial k from the same initial state, so they may be paired."""
        content = {"version": self.version, "suite": self.suite.value,
                   "states": [s.to_dict() for s in self.states]}
        blob = json.dumps(content, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def to_dict(self) -> dict[str, object]:
        return {
            "format": "comani-scenes",
            "version": self.version,
            "suite": self.suite.value,
            "seed": self.seed,
            "count": len(self.states),
            "meta": self.meta,
            "states": [s.to_dict() for s in self.states],
        }

    @classmethod
    def from_dict(cls, data: dict) -> SceneSet:
        if data.get("format") != "comani-scenes":
            raise SceneFileError("not a CoMani scene file (no 'format': 'comani-scenes')")
        if int(data["version"]) != SCENE_VERSION:
            raise SceneFileError(
                f"scene file version {data['version']} != supported {SCENE_VERSION}; "
                f"regenerate it with `comani scenes --suite {data.get('suite', 'S')}`"
            )
        states = tuple(SceneState.from_dict(s) for s in data["states"])
        for k, state in enumerate(states):
            if state.index != k:
                raise SceneFileError(f"state {k} is stored with index {state.index}")
        return cls(Suite.parse(data["suite"]), int(data["seed"]), states,
                   int(data["version"]), dict(data.get("meta", {})))

    def save(self, path: Path | None = None) -> Path:
        path = Path(path) if path else default_scene_path(self.suite)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return path


def default_scene_path(suite: Suite | str) -> Path:
    """Where the repo keeps the suite's scene file (inside the ``comani`` package data)."""
    package = Path(str(resources.files("comani")))
    return package / "data" / "scenes" / f"{Suite.parse(suite).value}.json"


_CACHE: dict[Path, SceneSet] = {}


def load_scene_set(suite: Suite | str, path: Path | None = None) -> SceneSet:
    """The suite's stored initial states (cached per file)."""
    suite = Suite.parse(suite)
    path = Path(path) if path else default_scene_path(suite)
    if path not in _CACHE:
        if not path.is_file():
            raise SceneFileError(
                f"no initial scenes for {suite.title} at {path}; "
                f"generate them with `comani scenes --suite {suite.value}`"
            )
        scene_set = SceneSet.from_dict(json.loads(path.read_text()))
        if scene_set.suite is not suite:
            raise SceneFileError(f"{path} holds {scene_set.suite.title} scenes, not {suite.title}")
        _CACHE[path] = scene_set
    return _CACHE[path]


def recorded_scenes(config: Mapping[str, object]) -> str:
    """The scene-set digest a run.json or a record's ``config`` names; for records written
    before runs recorded it, the digest of the suite's file shipped then
    (:data:`LEGACY_SCENE_DIGESTS`)."""
    stored = config.get("scenes")
    if stored:
        return str(stored)
    return LEGACY_SCENE_DIGESTS.get(str(config.get("suite")), "unrecorded")
