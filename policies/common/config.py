"""The base of every policy configuration (GraphPoint's and the baselines'), without torch.

One frozen dataclass family: each policy subclasses :class:`PolicyConfig` with its own fields
and keeps its named configs (``tiny``, ``small``, ``paper``, ...) in a module-level ``PRESETS``
dict; :func:`pick_config` gets one by name with overrides; :meth:`PolicyConfig.to_dict` is what
checkpoints store and :meth:`PolicyConfig.from_dict` reads it back, accepting the field names
that older checkpoints used (:data:`LEGACY_FIELD_NAMES`), so the shipped GraphPoint checkpoint
and earlier training runs still load.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, ClassVar, TypeVar

from comani.errors import CoManiValueError

#: Field names written by earlier code -> today's. GraphPoint called the observed frame count
#: ``n_obs`` until its config and the baselines' became one family.
LEGACY_FIELD_NAMES: dict[str, str] = {"n_obs": "n_obs_steps"}

#: What a diffusion head's denoiser outputs: ``epsilon``, the noise (Diffusion Policy), or
#: ``sample``, the clean action chunk (DP3's released configuration, which CbF builds on).
PREDICTION_TYPES = ("epsilon", "sample")


def upgrade_field_names(data: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` with legacy field names renamed (a name already present wins), so a stored
    config compares and loads as today's."""
    out = dict(data)
    for old, new in LEGACY_FIELD_NAMES.items():
        if old in out and new not in out:
            out[new] = out.pop(old)
    return out


@dataclass(frozen=True)
class PolicyConfig:
    """Fields every policy has: the observation window a model is trained and run with."""

    #: Observed frames per model input: the current one and ``n_obs_steps - 1`` earlier ones.
    n_obs_steps: int = 2
    #: Control steps between observed frames. The evaluator calls ``infer`` once per executed
    #: chunk (by default all 10 actions), so consecutive calls are 10 steps apart and training
    #: windows are cut with the same spacing; keep it equal to the evaluator's execute_steps.
    obs_stride: int = 10
    #: Future actions predicted per call.
    horizon: int = 10

    #: What a checkpoint written before a field existed was trained with (a subclass lists the
    #: fields whose default has changed since); :meth:`from_dict` fills them in.
    LEGACY_DEFAULTS: ClassVar[dict[str, Any]] = {}

    @classmethod
    def label(cls) -> str:
        """How error messages name this family (``GraphPoint``, ``ACT``)."""
        return cls.__name__.removesuffix("Config") or cls.__name__

    def to_dict(self) -> dict[str, Any]:
        """The plain dict a checkpoint stores."""
        return asdict(self)

    @classmethod
    def from_dict(cls: type[ConfigT], data: Mapping[str, Any]) -> ConfigT:
        """The config a checkpoint stored, legacy field names included and fields it predates
        at :attr:`LEGACY_DEFAULTS` (JSON and older code turn tuples such as layer widths into
        lists; they are tuples again here)."""
        data = {**cls.LEGACY_DEFAULTS, **upgrade_field_names(data)}
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise CoManiValueError(f"unknown {cls.label()} config fields {sorted(unknown)}: the "
                                   f"checkpoint comes from other code; known: {sorted(known)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


ConfigT = TypeVar("ConfigT", bound=PolicyConfig)


def pick_config(presets: Mapping[str, ConfigT], name: str | ConfigT,
                **overrides: Any) -> ConfigT:
    """A named preset or a config object, with field overrides applied (legacy field names
    accepted, as in :meth:`PolicyConfig.from_dict`)."""
    overrides = upgrade_field_names(overrides)
    if not isinstance(name, str):
        return replace(name, **checked_overrides(name, overrides))
    try:
        preset = presets[name]
    except KeyError:
        label = type(next(iter(presets.values()))).label() if presets else "policy"
        raise CoManiValueError(f"unknown {label} config {name!r}; choose one of: "
                               f"{', '.join(presets)}") from None
    return replace(preset, **checked_overrides(preset, overrides))


def checked_overrides(config: PolicyConfig, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``overrides`` for ``config``'s fields, as the fields' types (a list for a tuple, an int
    for a float); an unknown field or a value of another kind is one line naming the choices
    (``comani train --set`` values arrive as JSON or plain strings)."""
    known = {f.name: getattr(config, f.name) for f in fields(config)}
    out = {}
    for key, value in overrides.items():
        if key not in known:
            raise CoManiValueError(f"{type(config).label()} has no config field {key!r}; its "
                                   f"fields: {', '.join(sorted(known))}")
        current = known[key]
        if isinstance(value, list):
            value = tuple(value)
        if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if current is not None and not isinstance(value, type(current)):
            raise CoManiValueError(f"{type(config).label()} config field {key!r} is a "
                                   f"{type(current).__name__} (now {current!r}); got {value!r}")
        out[key] = value
    return out
