"""Instruction -> ordered subtask graphs.

The paper asks an LLM to decompose an instruction into subtask graphs (actor, patient, target,
action type, modifier). CoMani's language is a small closed grammar, so the default parser is
deterministic and exact; :class:`InstructionParser` is the interface an LLM-backed parser would
implement instead.

Grammar (case and final punctuation ignored)::

    instruction := step (SEP step)*          SEP := "→" | "->" | ";" | "then" | ", then"
    step        := [ACTION] [the] ENTITY RELATION [the] ENTITY      put / sweep
                 | "rotate" [the] ENTITY "right"                     rotate
    RELATION    := "on" | "onto" | "on top of" | "to the right of" | "right of"

A step without an action word is a ``put`` (CoMani-Seq's short form, "bowl on plate").
"""

from __future__ import annotations

import re
from typing import Protocol

from comani.errors import CoManiError
from comani.tasks.task import Subtask
from comani.tasks.vocabulary import Action, Entity, Modifier

_ENTITY_PHRASES: dict[str, Entity] = {
    "bowl": Entity.BOWL,
    "black bowl": Entity.BOWL,
    "plate": Entity.PLATE,
    "stove": Entity.STOVE,
    "stove knob": Entity.STOVE_KNOB,
    "knob": Entity.STOVE_KNOB,
    "wooden cabinet": Entity.WOODEN_CABINET,
    "cabinet": Entity.WOODEN_CABINET,
    "cream cheese": Entity.CREAM_CHEESE,
    "wine bottle": Entity.WINE_BOTTLE,
    "bottle": Entity.WINE_BOTTLE,
}
_ACTIONS: dict[str, Action] = {
    "put": Action.PUT,
    "place": Action.PUT,
    "sweep": Action.SWEEP,
    "push": Action.SWEEP,
    "rotate": Action.ROTATE,
    "turn": Action.ROTATE,
}
_RELATIONS: dict[str, Modifier] = {
    "to the right of": Modifier.RIGHT,
    "right of": Modifier.RIGHT,
    "on top of": Modifier.ON,
    "onto": Modifier.ON,
    "on": Modifier.ON,
}
_ARTICLES = {"the", "a", "an"}
_SEPARATORS = re.compile(r"\s*(?:→|->|;|,\s*then\b|\bthen\b|\band then\b)\s*")


class InstructionParseError(CoManiError, ValueError):
    """An instruction outside the grammar; the message lists what is understood."""


class InstructionParser(Protocol):
    """Anything that turns an instruction into ordered subtask graphs (an LLM client, say)."""

    def parse(self, instruction: str) -> list[Subtask]: ...


def vocabulary_help() -> str:
    return (
        "understood: actions "
        + ", ".join(sorted(_ACTIONS))
        + "; relations "
        + ", ".join(f"'{r}'" for r in _RELATIONS)
        + ", and 'right' after rotate; entities "
        + ", ".join(sorted(_ENTITY_PHRASES))
        + "; steps joined by '→', '->', ';' or 'then'"
    )


class GrammarParser:
    """Deterministic parser for CoMani's grammar (see the module docstring)."""

    def parse(self, instruction: str) -> list[Subtask]:
        steps = [s for s in _SEPARATORS.split(instruction.strip()) if s.strip()]
        if not steps:
            raise InstructionParseError(f"empty instruction; {vocabulary_help()}")
        return [self._parse_step(step, instruction) for step in steps]

    def _parse_step(self, step: str, whole: str) -> Subtask:
        text = re.sub(r"[.!,]+$", "", step.strip()).lower()
        words = [w for w in re.split(r"\s+", text) if w]
        action = _ACTIONS.get(words[0]) if words else None
        rest = words[1:] if action else words
        action = action or Action.PUT
        patient, rest = self._entity(rest, whole)
        if action is Action.ROTATE:
            if rest != ["right"]:
                raise self._error(
                    whole,
                    " ".join(rest) or "(nothing)",
                    "rotate takes a direction: 'rotate the <entity> right'",
                )
            return Subtask(action, Modifier.RIGHT, patient, None, _canonical(step))
        modifier, rest = self._relation(rest, whole)
        target, rest = self._entity(rest, whole)
        if rest:
            raise self._error(whole, " ".join(rest), "unexpected words after the target")
        return Subtask(action, modifier, patient, target, _canonical(step))

    def _entity(self, words: list[str], whole: str) -> tuple[Entity, list[str]]:
        while words and words[0] in _ARTICLES:
            words = words[1:]
        for length in (2, 1):
            phrase = " ".join(words[:length])
            if len(words) >= length and phrase in _ENTITY_PHRASES:
                return _ENTITY_PHRASES[phrase], words[length:]
        raise self._error(whole, " ".join(words[:2]) or "(nothing)", "expected an entity")

    def _relation(self, words: list[str], whole: str) -> tuple[Modifier, list[str]]:
        for phrase, modifier in _RELATIONS.items():
            n = len(phrase.split())
            if " ".join(words[:n]) == phrase:
                return modifier, words[n:]
        raise self._error(whole, " ".join(words[:4]) or "(nothing)", "expected a relation")

    @staticmethod
    def _error(whole: str, found: str, why: str) -> InstructionParseError:
        return InstructionParseError(
            f"cannot parse {whole!r}: {why}, found '{found}'; {vocabulary_help()}"
        )


def _canonical(step: str) -> str:
    """The subtask's own instruction: as written, with a capital letter and a final period."""
    text = step.strip().rstrip(".")
    return text[:1].upper() + text[1:] + "."


def parse_instruction(instruction: str, parser: InstructionParser | None = None) -> list[Subtask]:
    return (parser or GrammarParser()).parse(instruction)
