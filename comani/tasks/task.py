"""What a task is: :class:`Subtask` (one subtask graph) and :class:`Task` (a registry row).

Kept apart from the registry (which holds the rows) and the language parser (which turns text
into subtask graphs) so that both import these types and neither imports the other's module
for them.
"""

from __future__ import annotations

from dataclasses import dataclass

from comani.tasks.ids import CodeId, PaperIndex
from comani.tasks.vocabulary import Action, Entity, Modifier, Split, Suite


@dataclass(frozen=True)
class Subtask:
    """One atomic interaction: the subtask graph actor -[action, modifier]-> patient -> target."""

    action: Action
    modifier: Modifier
    patient: Entity
    target: Entity | None
    instruction: str
    actor: Entity = Entity.GRIPPER
    #: For CoMani-Seq subtasks: the CoMani-Mod task this step is (paper index).
    atomic: PaperIndex | None = None

    def __post_init__(self) -> None:
        if (self.action is Action.ROTATE) != (self.target is None):
            raise ValueError(f"rotate (and only rotate) has no target: {self}")

    def to_dict(self) -> dict[str, object]:
        out: dict[str, object] = {
            "action": self.action.value,
            "modifier": self.modifier.value,
            "patient": self.patient.value,
            "target": self.target.value if self.target else None,
        }
        if self.atomic is not None:
            out["atomic_paper_index"] = self.atomic.value
        return out


@dataclass(frozen=True)
class Task:
    suite: Suite
    paper_index: PaperIndex
    code_id: CodeId
    instruction: str
    split: Split
    subtasks: tuple[Subtask, ...]
    #: For CoMani-Seq: the split of each step's CoMani-Mod task (the registry fills it in, so
    #: a task answers ``ood_count`` without looking itself up in the registry).
    atomic_splits: tuple[Split, ...] = ()

    @property
    def is_sequence(self) -> bool:
        return self.suite is Suite.SEQ

    @property
    def ood_count(self) -> int:
        """Number of OOD atomic subtasks (CoMani-Seq grouping; 0 or 1 for atomic tasks)."""
        if not self.is_sequence:
            return int(self.split is Split.OOD)
        return sum(split is Split.OOD for split in self.atomic_splits)

    @property
    def id_ood(self) -> str:
        """The paper's "ID/OOD" column for sequences, e.g. ``"2/1"``."""
        return f"{len(self.subtasks) - self.ood_count}/{self.ood_count}"

    @property
    def label(self) -> str:
        """Human-facing name: the paper index, which is what tables and file names use."""
        return f"{self.suite.value}-{self.paper_index.value:02d}"

    def to_dict(self) -> dict[str, object]:
        out: dict[str, object] = {
            "suite": self.suite.value,
            "paper_index": self.paper_index.value,
            "code_id": self.code_id.value,
            "instruction": self.instruction,
            "split": self.split.value,
            "subtasks": [s.to_dict() for s in self.subtasks],
        }
        if self.is_sequence:
            out["id_ood"] = self.id_ood
        return out
