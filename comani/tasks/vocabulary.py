"""The closed vocabulary of CoMani: suites, splits, entities, action types and modifiers.

Everything is an ``Enum`` whose value is the lowercase string used in JSON, on the command line
and in dataset metadata, so a typo is an error rather than a silently new category.
"""

from __future__ import annotations

from enum import Enum

from comani.errors import CoManiValueError


class _Named(str, Enum):
    """A string enum whose ``str()`` is its value and whose parse error lists the valid choices."""

    def __str__(self) -> str:
        return self.value

    @classmethod
    def parse(cls, text: str | _Named) -> _Named:
        if isinstance(text, cls):
            return text
        key = str(text).strip().lower().replace("-", "_").replace(" ", "_")
        for member in cls:
            if key in (member.value, member.name.lower()):
                return member
        choices = ", ".join(m.value for m in cls)
        raise CoManiValueError(
            f"unknown {cls.__name__.lower()} {text!r}; choose one of: {choices}")


class Suite(_Named):
    MOD = "mod"
    ACT = "act"
    SEQ = "seq"

    @property
    def title(self) -> str:
        return {"mod": "CoMani-Mod", "act": "CoMani-Act", "seq": "CoMani-Seq"}[self.value]


class Split(_Named):
    ID = "id"
    OOD = "ood"


class Action(_Named):
    PUT = "put"
    SWEEP = "sweep"
    ROTATE = "rotate"


class Modifier(_Named):
    ON = "on"
    RIGHT = "right"


class Role(_Named):
    ACTOR = "actor"
    PATIENT = "patient"
    TARGET = "target"


class Entity(_Named):
    """Scene entities. ``stove_knob`` is a part of the stove (its hinge), not a seventh object."""

    GRIPPER = "gripper"
    BOWL = "bowl"
    PLATE = "plate"
    STOVE = "stove"
    STOVE_KNOB = "stove_knob"
    WOODEN_CABINET = "wooden_cabinet"
    CREAM_CHEESE = "cream_cheese"
    WINE_BOTTLE = "wine_bottle"

    @property
    def phrase(self) -> str:
        """How instructions name the entity ("wooden cabinet", "stove knob")."""
        return self.value.replace("_", " ")


#: The six objects that every CoMani scene contains (the knob belongs to the stove).
SCENE_OBJECTS: tuple[Entity, ...] = (
    Entity.BOWL,
    Entity.PLATE,
    Entity.STOVE,
    Entity.WOODEN_CABINET,
    Entity.CREAM_CHEESE,
    Entity.WINE_BOTTLE,
)
