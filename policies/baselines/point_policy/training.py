"""Point Policy's trainer: the shared baseline loop, on track-mode entity points only.

Its tokens are point tracks: ``patient_points`` / ``target_points`` must be the same surface
points frame after frame (``comani dataset add-obs --point-mode track``), as the evaluator gives
it. Freshly sampled points would train it on correspondences that do not exist.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from comani.datagen.observations import dataset_point_mode
from comani.errors import CoManiError
from policies.baselines.point_policy import POINT_MODE


class UntrackedDataError(CoManiError, ValueError):
    """A training set whose entity points are not the tracks Point Policy reads."""


def check_track_points(paths: Sequence[str | Path]) -> None:
    """Refuse, in one line naming the command that adds them, data without track points."""
    for path in paths:
        mode = dataset_point_mode(path)
        if mode != POINT_MODE:
            raise UntrackedDataError(
                f"{path} has {mode}-mode entity points, Point Policy trains on track-mode "
                f"ones; add them with `comani dataset add-obs {path} --point-mode track "
                "--out TRACKED.hdf5` and train on that copy")


def train_on_tracks(policy: str, model_cls: type, presets: Any, data: Any,
                    *args: Any, **kwargs: Any) -> Any:
    """``train_baseline`` after :func:`check_track_points` (same arguments)."""
    from policies.baselines.base import train_baseline

    check_track_points([data] if isinstance(data, str | Path) else list(data))
    return train_baseline(policy, model_cls, presets, data, *args, **kwargs)
