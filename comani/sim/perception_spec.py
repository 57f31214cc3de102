"""``--perception SPEC``: one string that says how perception is degraded or which cameras it uses.

Forms (``comani evaluate --perception``, ``comani sweep --settings``)::

    oracle                                   the default (views DEFAULT_VIEWS, no corruption)
    noisy:erode=2                            masks eroded by 2 px
    noisy:erode=1,dropout=0.2,jitter=0.005   ... plus 20% of points replaced, 5 mm jitter
    delay:steps=5                            entity points 5 control steps old at each call
    refresh:share=0.5                        redraw an entity's points only from a view showing
                                             half its best pixel count (else its last fuller
                                             set moves with it; docs/sim.md)
    decimate:mm=1                            depth and masks drawn from meshes decimated
                                             within 1 mm (faster; comani.sim.render_meshes)
    front | wrist | shoulder | front+wrist   these views only (fused when several)
    front noisy:erode=2 decimate:mm=1        several of the above, one per kind, joined by
                                             spaces (quote it on a command line)

The canonical string (:attr:`PerceptionSpec.name`) is part of a run's identity and of every
record. Parsing imports no simulator, so the CLI can reject a bad spec before anything starts;
``comani.sim.perception.perception_from_spec`` builds the perception a spec names.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from comani.errors import CoManiError

#: Bumped when what perception produces for a state changes (cameras, sampling, tracking):
#: datasets record it, checkpoints carry it from their data, and the evaluator refuses a model
#: trained on another version's points (comani.provenance). Here, apart from the simulator, so
#: a training machine without one can check it.
PERCEPTION_VERSION = 2
DEFAULT_SPEC = "oracle"
#: What records from before ``--perception`` existed were perceived with.
LEGACY_SPEC = "oracle (perception v1)"
#: Short names of the model's cameras that perception can look through. ``shoulder`` is CoMani's
#: own camera behind and above the robot (the reference frame of every ``*_points`` key);
#: ``front`` is robosuite's ``agentview``, in front of the table facing the robot (LIBERO's
#: agentview); ``wrist`` is the Panda's eye-in-hand camera, which moves with the hand.
CAMERA_ALIASES = {"shoulder": "comani_shoulder", "front": "agentview",
                  "wrist": "robot0_eye_in_hand"}
#: Every name a view may be given: the aliases and the compiled model's camera names.
KNOWN_VIEWS = frozenset({*CAMERA_ALIASES, *CAMERA_ALIASES.values(), "frontview", "birdview",
                         "sideview", "robot0_robotview"})
#: Allowed keys per corruption kind, with their types.
_KINDS: dict[str, dict[str, type]] = {
    "noisy": {"erode": int, "dropout": float, "jitter": float},
    "delay": {"steps": int},
    "refresh": {"share": float},
    "decimate": {"mm": float},
}
VALID_FORMS = ("oracle, noisy:erode=2, noisy:erode=1,dropout=0.2,jitter=0.005, delay:steps=5, "
               "refresh:share=0.5, decimate:mm=1, "
               "cameras such as front, wrist, shoulder, front+wrist, "
               "or one of each kind joined by spaces ('front noisy:erode=2')")


def recorded_perception_version(config: Mapping[str, Any]) -> int | str:
    """The :data:`PERCEPTION_VERSION` a run.json or a record's ``config`` was perceived by.

    Runs write it from version 3 on (a spec such as ``oracle`` names the setting, not what the
    version's cameras and tracker make of it, so without it a v3 resume would append to a v2
    run); before, a config with a ``perception`` field is v2 and one without it is v1."""
    stored = config.get("perception_version")
    if stored is not None:
        return stored if isinstance(stored, int) else str(stored)
    return 1 if config.get("perception", LEGACY_SPEC) == LEGACY_SPEC else 2


class PerceptionSpecError(CoManiError, ValueError):
    """A ``--perception`` string that is not one of the valid forms."""


@dataclass(frozen=True)
class PerceptionSpec:
    """A parsed perception setting (see the module docstring)."""

    views: tuple[str, ...] | None = None  # None: the default views
    erode_px: int = 0
    dropout: float = 0.0
    jitter_std: float = 0.0
    delay_steps: int = 0
    refresh_share: float = 0.0
    mesh_tolerance_mm: float = 0.0

    @property
    def name(self) -> str:
        """Canonical form: equal settings give equal strings (the run identity). Clauses come
        in one fixed order: views, noisy, delay, refresh, decimate."""
        clauses = ["+".join(self.views)] if self.views is not None else []
        parts = [f"erode={self.erode_px}"] if self.erode_px else []
        if self.dropout:
            parts.append(f"dropout={self.dropout:g}")
        if self.jitter_std:
            parts.append(f"jitter={self.jitter_std:g}")
        if parts:
            clauses.append(f"noisy:{','.join(parts)}")
        if self.delay_steps:
            clauses.append(f"delay:steps={self.delay_steps}")
        if self.refresh_share:
            clauses.append(f"refresh:share={self.refresh_share:g}")
        if self.mesh_tolerance_mm:
            clauses.append(f"decimate:mm={self.mesh_tolerance_mm:g}")
        return " ".join(clauses) or DEFAULT_SPEC

    @property
    def is_default(self) -> bool:
        return self.name == DEFAULT_SPEC

    @property
    def corruption(self) -> float:
        """One number to put on a plot's x axis (0 for the clean setting)."""
        return float(self.erode_px + self.dropout + 100 * self.jitter_std + self.delay_steps)


def parse_perception(text: str | None) -> PerceptionSpec:
    """Parse a ``--perception`` string; a bad one raises one line naming the valid forms."""
    text = (text or DEFAULT_SPEC).strip()
    if text == DEFAULT_SPEC:
        return PerceptionSpec()
    merged: dict[str, Any] = {}
    kinds: set[str] = set()
    for clause in text.split():
        kind = clause.partition(":")[0] if ":" in clause else "views"
        if clause == DEFAULT_SPEC:
            raise _error(text, "oracle stands alone")
        if kind in kinds:
            raise _error(text, "views are one clause, fused with '+' (front+wrist)"
                         if kind == "views" else f"{kind} is given twice")
        kinds.add(kind)
        spec = _clause(clause, text)
        merged.update({f.name: getattr(spec, f.name) for f in fields(spec)
                       if getattr(spec, f.name) != f.default})
    return PerceptionSpec(**merged)


def _clause(text: str, shown: str) -> PerceptionSpec:
    """One clause: a corruption kind with its values, or views (errors quote ``shown``, the
    whole spec)."""
    kind, sep, rest = text.partition(":")
    if not sep:
        return _views(text, shown)
    if kind not in _KINDS:
        raise _error(shown, f"unknown kind {kind!r}")
    values: dict[str, Any] = {}
    for item in filter(None, rest.split(",")):
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or key not in _KINDS[kind]:
            raise _error(shown, f"{kind} takes {', '.join(k + '=' for k in _KINDS[kind])}")
        try:
            values[key] = _KINDS[kind][key](value)
        except ValueError:
            raise _error(shown, f"{key}={value!r} is not a number") from None
    if not values:
        raise _error(shown, f"{kind} needs at least one of {', '.join(_KINDS[kind])}")
    if kind == "delay":
        if not 1 <= values["steps"] <= 9:
            raise _error(shown, "steps must be 1..9 (less than one 10-action chunk)")
        return PerceptionSpec(delay_steps=values["steps"])
    if kind == "refresh":
        if not 0 < values["share"] <= 1:
            raise _error(shown, "share must be in (0, 1]")
        return PerceptionSpec(refresh_share=values["share"])
    if kind == "decimate":
        if not 0 < values["mm"] <= 10:
            raise _error(shown, "mm must be in (0, 10]")
        return PerceptionSpec(mesh_tolerance_mm=values["mm"])
    if values.get("erode", 0) < 0 or not 0 <= values.get("dropout", 0) < 1 \
            or values.get("jitter", 0) < 0:
        raise _error(shown, "erode >= 0, 0 <= dropout < 1 and jitter >= 0 (metres)")
    return PerceptionSpec(erode_px=values.get("erode", 0), dropout=values.get("dropout", 0.0),
                          jitter_std=values.get("jitter", 0.0))


def _views(text: str, shown: str) -> PerceptionSpec:
    views = tuple(dict.fromkeys(v.strip() for v in text.split("+")))
    unknown = [v for v in views if v not in KNOWN_VIEWS]
    if unknown or not all(views):
        raise _error(shown, f"unknown camera {unknown[0] if unknown else ''!r}")
    return PerceptionSpec(views=views)


def _error(text: str, why: str) -> PerceptionSpecError:
    return PerceptionSpecError(f"--perception {text!r}: {why}; valid forms: {VALID_FORMS}")
