"""CoMani's three suites: tasks, typed identifiers, subtask graphs and the instruction parser."""

from comani.tasks.ids import CodeId, PaperIndex
from comani.tasks.language import (
    GrammarParser,
    InstructionParseError,
    InstructionParser,
    parse_instruction,
)
from comani.tasks.registry import (
    UnknownTaskError,
    all_tasks,
    get_task,
    parse_task_list,
    parse_task_ref,
    suite_tasks,
)
from comani.tasks.task import Subtask, Task
from comani.tasks.vocabulary import SCENE_OBJECTS, Action, Entity, Modifier, Role, Split, Suite

__all__ = [
    "SCENE_OBJECTS",
    "Action",
    "CodeId",
    "Entity",
    "GrammarParser",
    "InstructionParseError",
    "InstructionParser",
    "Modifier",
    "PaperIndex",
    "Role",
    "Split",
    "Subtask",
    "Suite",
    "Task",
    "UnknownTaskError",
    "all_tasks",
    "get_task",
    "parse_instruction",
    "parse_task_list",
    "parse_task_ref",
    "suite_tasks",
]
