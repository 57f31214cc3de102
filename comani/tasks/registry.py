"""The CoMani task registry: the single source of truth for what each task is.

Every row below is transcribed from the paper (Table I and the LaTeX comments beside it):

* CoMani-Mod: code IDs are ordered object x modifier x target
  (bowl, cream cheese, wine bottle) x (on, right) x (plate, stove, wooden cabinet); the ID split
  in paper order 0-11 is code 1,2,3,5,6,8,9,10,12,13,16,17 and the OOD split 12-17 is code
  0,4,7,11,14,15.
* CoMani-Act: paper order is code 0,1,2,5,7,8,9,3,4,6 (ID code 0,1,2,5,7,8,9; OOD code 3,4,6).
* CoMani-Seq: the figure-pair note ("tasks 2/3 (3 ID), 0/1 (2 ID + 1 OOD), 4/5") fixes
  paper 0,1,2,3,4,5 = code 2,3,0,1,4,5.

A sequence's subtasks *are* CoMani-Mod tasks (named by Mod paper index), so a policy trained on
Mod is evaluated on Seq without any sequence-level data.
"""

from __future__ import annotations

from collections.abc import Iterable

from comani.errors import CoManiError, CoManiValueError
from comani.tasks.ids import CodeId, PaperIndex
from comani.tasks.language import GrammarParser
from comani.tasks.task import Subtask, Task
from comani.tasks.vocabulary import Split, Suite

__all__ = [
    "Subtask",  # re-exported: defined in comani.tasks.task
    "Task",
    "UnknownTaskError",
    "all_tasks",
    "get_task",
    "parse_task_list",
    "parse_task_ref",
    "suite_tasks",
]


class UnknownTaskError(CoManiError, KeyError):
    """A task number that the suite does not have; the message gives the valid range."""


# --------------------------------------------------------------------------------------------
# The data. Columns: paper index, code ID, instruction exactly as printed, split.
# --------------------------------------------------------------------------------------------

_MOD_ROWS: tuple[tuple[int, int, str, Split], ...] = (
    (0, 1, "Put the bowl on the stove.", Split.ID),
    (1, 2, "Put the bowl on the wooden cabinet.", Split.ID),
    (2, 3, "Put the bowl to the right of the plate.", Split.ID),
    (3, 5, "Put the bowl to the right of the wooden cabinet.", Split.ID),
    (4, 6, "Put the cream cheese on the plate.", Split.ID),
    (5, 8, "Put the cream cheese on the wooden cabinet.", Split.ID),
    (6, 9, "Put the cream cheese to the right of the plate.", Split.ID),
    (7, 10, "Put the cream cheese to the right of the stove.", Split.ID),
    (8, 12, "Put the wine bottle on the plate.", Split.ID),
    (9, 13, "Put the wine bottle on the stove.", Split.ID),
    (10, 16, "Put the wine bottle to the right of the stove.", Split.ID),
    (11, 17, "Put the wine bottle to the right of the wooden cabinet.", Split.ID),
    (12, 0, "Put the bowl on the plate.", Split.OOD),
    (13, 4, "Put the bowl to the right of the stove.", Split.OOD),
    (14, 7, "Put the cream cheese on the stove.", Split.OOD),
    (15, 11, "Put the cream cheese to the right of the wooden cabinet.", Split.OOD),
    (16, 14, "Put the wine bottle on the wooden cabinet.", Split.OOD),
    (17, 15, "Put the wine bottle to the right of the plate.", Split.OOD),
)

_ACT_ROWS: tuple[tuple[int, int, str, Split], ...] = (
    (0, 0, "Put the bowl to the right of the plate.", Split.ID),
    (1, 1, "Put the bowl to the right of the stove.", Split.ID),
    (2, 2, "Put the cream cheese to the right of the plate.", Split.ID),
    (3, 5, "Rotate the stove knob right.", Split.ID),
    (4, 7, "Sweep the bowl to the right of the stove.", Split.ID),
    (5, 8, "Sweep the cream cheese to the right of the plate.", Split.ID),
    (6, 9, "Sweep the cream cheese to the right of the stove.", Split.ID),
    (7, 3, "Put the cream cheese to the right of the stove.", Split.OOD),
    (8, 4, "Rotate the cream cheese right.", Split.OOD),
    (9, 6, "Sweep the bowl to the right of the plate.", Split.OOD),
)

#: paper index, code ID, sequence text as printed, atomic CoMani-Mod paper indices.
_SEQ_ROWS: tuple[tuple[int, int, str, tuple[int, int, int]], ...] = (
    (
        0,
        2,
        "Wine bottle on stove → cream cheese right of plate → bowl on wooden cabinet",
        (9, 6, 1),
    ),
    (
        1,
        3,
        "Wine bottle right of stove → cream cheese right of plate → bowl on wooden cabinet",
        (10, 6, 1),
    ),
    (2, 0, "Wine bottle on stove → bowl on plate → cream cheese on wooden cabinet", (9, 12, 5)),
    (
        3,
        1,
        "Wine bottle right of stove → bowl on plate → cream cheese on wooden cabinet",
        (10, 12, 5),
    ),
    (
        4,
        4,
        "Cream cheese right of plate → bowl on stove → wine bottle on wooden cabinet",
        (6, 0, 16),
    ),
    (
        5,
        5,
        "Cream cheese right of plate → bowl right of stove → wine bottle on wooden cabinet",
        (6, 13, 16),
    ),
)


def _atomic_tasks(suite: Suite, rows: Iterable[tuple[int, int, str, Split]]) -> tuple[Task, ...]:
    parser = GrammarParser()  # the parser is how rows become graphs
    tasks = []
    for paper, code, text, split in rows:
        (graph,) = parser.parse(text)
        tasks.append(
            Task(suite, PaperIndex(suite, paper), CodeId(suite, code), text, split, (graph,))
        )
    return tuple(tasks)


def _seq_tasks(mod: tuple[Task, ...]) -> tuple[Task, ...]:
    by_paper = {t.paper_index.value: t for t in mod}
    tasks = []
    for paper, code, text, atomic in _SEQ_ROWS:
        subtasks = []
        for index in atomic:
            (step,) = by_paper[index].subtasks
            subtasks.append(
                Subtask(
                    step.action,
                    step.modifier,
                    step.patient,
                    step.target,
                    step.instruction,
                    atomic=PaperIndex(Suite.MOD, index),
                )
            )
        atomic_splits = tuple(by_paper[i].split for i in atomic)
        split = Split.OOD if Split.OOD in atomic_splits else Split.ID
        tasks.append(
            Task(
                Suite.SEQ,
                PaperIndex(Suite.SEQ, paper),
                CodeId(Suite.SEQ, code),
                text,
                split,
                tuple(subtasks),
                atomic_splits,
            )
        )
    return tuple(tasks)


_REGISTRY: dict[Suite, tuple[Task, ...]] = {}


def _registry() -> dict[Suite, tuple[Task, ...]]:
    if not _REGISTRY:
        mod = _atomic_tasks(Suite.MOD, _MOD_ROWS)
        _REGISTRY[Suite.MOD] = mod
        _REGISTRY[Suite.ACT] = _atomic_tasks(Suite.ACT, _ACT_ROWS)
        _REGISTRY[Suite.SEQ] = _seq_tasks(mod)
    return _REGISTRY


def suite_tasks(suite: Suite | str, split: Split | str | None = None) -> tuple[Task, ...]:
    """All tasks of ``suite`` in paper order, optionally only one split."""
    tasks = _registry()[Suite.parse(suite)]
    if split is not None:
        wanted = Split.parse(split)
        tasks = tuple(t for t in tasks if t.split is wanted)
    return tasks


def all_tasks() -> tuple[Task, ...]:
    return tuple(t for suite in Suite for t in suite_tasks(suite))


def get_task(suite: Suite | str, ref: PaperIndex | CodeId) -> Task:
    """Look a task up by a typed identifier. Bare integers are refused on purpose."""
    suite = Suite.parse(suite)
    if not isinstance(ref, PaperIndex | CodeId):
        raise TypeError(
            f"get_task needs a PaperIndex or CodeId, not {type(ref).__name__}; "
            "use parse_task_ref() for user input"
        )
    if ref.suite is not suite:
        raise CoManiValueError(f"{ref} belongs to suite {ref.suite.value}, not {suite.value}")
    field = "paper_index" if isinstance(ref, PaperIndex) else "code_id"
    for task in suite_tasks(suite):
        if getattr(task, field) == ref:
            return task
    raise UnknownTaskError(_unknown_task_message(suite, ref))


def parse_task_ref(text: str | int, suite: Suite | str) -> Task:
    """Parse what a user typed: ``"3"`` is the paper index, ``"code:3"`` the code/evaluation ID."""
    suite = Suite.parse(suite)
    raw = str(text).strip().lower()
    kind, _, number = raw.rpartition(":")
    if kind not in ("", "paper", "code") or not number.lstrip("-").isdigit():
        raise CoManiValueError(
            f"cannot read task {text!r}: give a paper index such as 3, or a code ID as code:3"
        )
    value = int(number)
    ref: PaperIndex | CodeId = CodeId(suite, value) if kind == "code" else PaperIndex(suite, value)
    return get_task(suite, ref)


def parse_task_list(text: str | None, suite: Suite | str) -> tuple[Task, ...]:
    """``"0,2,5-7,code:3"`` -> tasks (paper indices unless marked ``code:``); None -> all."""
    suite = Suite.parse(suite)
    if text is None or str(text).strip().lower() in ("", "all"):
        return suite_tasks(suite)
    if str(text).strip().lower() in ("id", "ood"):
        return suite_tasks(suite, text)
    out: list[Task] = []
    for part in str(text).split(","):
        part = part.strip()
        head, dash, tail = part.partition("-")
        if dash and head.isdigit() and tail.isdigit():
            out.extend(parse_task_ref(i, suite) for i in range(int(head), int(tail) + 1))
        elif part:
            out.append(parse_task_ref(part, suite))
    return tuple(dict.fromkeys(out))  # keep order, drop repeats


def _unknown_task_message(suite: Suite, ref: PaperIndex | CodeId) -> str:
    tasks = suite_tasks(suite)
    kind = "paper indices" if isinstance(ref, PaperIndex) else "code IDs"
    values = sorted(
        (t.paper_index if isinstance(ref, PaperIndex) else t.code_id).value for t in tasks
    )
    return f"no task {ref} in {suite.title}; its {kind} are {values[0]}-{values[-1]}"
