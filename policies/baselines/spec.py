"""One declaration per baseline: its name, config class, model class and trainer.

Each baseline package (``policies/baselines/<name>/``) holds ``configuration_<name>.py`` (the
config dataclass and its ``tiny``/``small``/``paper`` presets, torch-free) and
``modeling_<name>.py`` (the network), and its ``__init__.py`` only declares a
:class:`BaselineSpec`. The spec imports the model, torch and the shared loaders when a policy is
built or trained, never before, so listing tasks or policies stays light (LeRobot's factory
works the same way).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from comani.errors import CoManiValueError
from comani.importing import load_target
from policies.baselines.configuration import pick_config


@dataclass(frozen=True)
class BaselineSpec:
    """Where a baseline's parts live (``"module:attribute"`` strings)."""

    name: str
    #: The config dataclass; its module's ``PRESETS`` are the named configs.
    config: str
    #: The ``torch.nn.Module`` (a :class:`policies.baselines.base.BaselineModel`).
    model: str
    #: ``train_baseline``-shaped trainer (the shared loop unless a baseline needs its own).
    trainer: str = "policies.baselines.base:train_baseline"
    #: ``load_baseline``-shaped loader behind ``make_policy``.
    loader: str = "policies.baselines.base:load_baseline"

    def config_class(self) -> type:
        return load_target(self.config)

    def presets(self) -> Mapping[str, Any]:
        """The named configs (``tiny``, ``small``, ``paper``)."""
        return load_target(f"{self.config.partition(':')[0]}:PRESETS")

    def model_class(self) -> type:
        return load_target(self.model)

    def make_policy(self, checkpoint: str | Path | None = None, variant: str | None = None,
                    **kwargs: Any) -> Any:
        """A trained baseline behind the policy protocol (a checkpoint file or training
        directory; without one the shipped CoMani-Mod model where one ships, else an untrained
        model, for wiring checks only)."""
        if checkpoint is None:
            checkpoint = self.default_checkpoint(variant, kwargs.get("config"))
        loader: Callable[..., Any] = load_target(self.loader)
        return loader(self.name, self.model_class(), self.presets(), self.config_class(),
                      checkpoint, variant, **kwargs)

    def train(self, data: Any, config: Any = "small", steps: int | None = None,
              out_dir: str | Path | None = None, resume: bool = True,
              variant: str | None = None, action_space: str | None = None,
              config_fields: Mapping[str, Any] | None = None,
              **train_overrides: Any) -> Path:
        """Train on CoMani HDF5 file(s) or packs; returns the final checkpoint path.
        ``action_space`` (absolute or delta) overrides the config's (the paper's) choice, and
        ``config_fields`` any other config field (``comani train --set``)."""
        trainer: Callable[..., Any] = load_target(self.trainer)
        fields_ = dict(config_fields or {})
        if action_space is not None:
            fields_["action_space"] = action_space
        if fields_:
            config = pick_config(self.presets(), config, **fields_)
        return trainer(self.name, self.model_class(), self.presets(), data, config, steps,
                       out_dir if out_dir is not None else f"runs/train/{self.name}", resume,
                       variant, **train_overrides)

    def shipped_checkpoint(self, suite: str = "mod") -> Path:
        """Where the model trained on ``suite``'s ID tasks ships (CoMani-Seq: the Mod one, as
        in the paper), whether or not it exists."""
        import importlib

        suite = "mod" if suite.lower() == "seq" else suite.lower()
        # the folder of the package that declares the config, whatever it is called (a
        # plug-in baseline need not live under policies/baselines/<name>/)
        config_module = importlib.import_module(self.config.partition(":")[0])
        package = Path(config_module.__file__).parent
        return package / "checkpoints" / f"{self.name}-small-{suite}.pt"

    def default_checkpoint(self, variant: str | None = None, config: str | None = None,
                           suite: str | None = None, **_: Any) -> Path | None:
        """What the evaluator loads when no checkpoint is named: the evaluated suite's shipped
        model where one ships, nothing when an untrained ``config`` is asked for (or none
        ships: the loader then builds an untrained model and says so)."""
        if variant is not None or config is not None:
            return None
        shipped = self.shipped_checkpoint(suite or "mod")
        return shipped if shipped.exists() else None

    def lazy_attributes(self, attribute: str) -> Any:
        """A package-level ``__getattr__``: the config and model classes by their own names
        (``ACTModel``), imported on first use."""
        for target in (self.config, self.model):
            if target.partition(":")[2] == attribute:
                return load_target(target)
        raise AttributeError(f"module 'policies.baselines.{self.name}' has no attribute "
                             f"{attribute!r}")

    def exported_names(self) -> list[str]:
        return ["SPEC", "PRESETS", "default_checkpoint", "make_policy", "train",
                self.config.partition(":")[2], self.model.partition(":")[2]]


#: Every baseline package, by policy name (the registry lists the same names).
BASELINE_PACKAGES: dict[str, str] = {
    "dp3": "policies.baselines.dp3",
    "point_policy": "policies.baselines.point_policy",
    "act": "policies.baselines.act",
    "diffusion_policy": "policies.baselines.diffusion_policy",
    "point_bridge": "policies.baselines.point_bridge",
    "cbf": "policies.baselines.cbf",
}


def get_spec(name: str) -> BaselineSpec:
    """The declaration of baseline ``name``."""
    if name not in BASELINE_PACKAGES:
        raise CoManiValueError(f"unknown baseline {name!r}; choose one of: "
                               f"{', '.join(BASELINE_PACKAGES)}")
    return load_target(f"{BASELINE_PACKAGES[name]}:SPEC")
