"""The registry must match the paper's Table I and the code-ID notes in its LaTeX comments."""

import pytest

from comani.tasks import (
    Action,
    CodeId,
    Entity,
    GrammarParser,
    InstructionParseError,
    Modifier,
    PaperIndex,
    Split,
    Suite,
    get_task,
    parse_instruction,
    parse_task_list,
    parse_task_ref,
    suite_tasks,
)


def test_counts_and_splits():
    assert [len(suite_tasks(s)) for s in Suite] == [18, 10, 6]
    assert len(suite_tasks("mod", "id")) == 12 and len(suite_tasks("mod", "ood")) == 6
    assert len(suite_tasks("act", "id")) == 7 and len(suite_tasks("act", "ood")) == 3
    assert [t.id_ood for t in suite_tasks("seq")] == ["3/0", "3/0", "2/1", "2/1", "2/1", "1/2"]


def test_paper_order_is_split_order():
    for suite in (Suite.MOD, Suite.ACT):
        splits = [t.split for t in suite_tasks(suite)]
        n_id = splits.count(Split.ID)
        assert splits == [Split.ID] * n_id + [Split.OOD] * (len(splits) - n_id)


@pytest.mark.parametrize(
    ("suite", "paper_to_code"),
    [
        (Suite.MOD, [1, 2, 3, 5, 6, 8, 9, 10, 12, 13, 16, 17, 0, 4, 7, 11, 14, 15]),
        (Suite.ACT, [0, 1, 2, 5, 7, 8, 9, 3, 4, 6]),
        (Suite.SEQ, [2, 3, 0, 1, 4, 5]),
    ],
)
def test_code_id_mapping(suite, paper_to_code):
    assert [t.code_id.value for t in suite_tasks(suite)] == paper_to_code
    for paper, code in enumerate(paper_to_code):
        assert get_task(suite, CodeId(suite, code)).paper_index == PaperIndex(suite, paper)


def test_mod_code_order_is_object_modifier_target():
    """Code IDs enumerate (bowl, cheese, bottle) x (on, right) x (plate, stove, cabinet)."""
    objects = [Entity.BOWL, Entity.CREAM_CHEESE, Entity.WINE_BOTTLE]
    targets = [Entity.PLATE, Entity.STOVE, Entity.WOODEN_CABINET]
    for task in suite_tasks("mod"):
        (g,) = task.subtasks
        expected = (
            objects.index(g.patient) * 6
            + [Modifier.ON, Modifier.RIGHT].index(g.modifier) * 3
            + targets.index(g.target)
        )
        assert task.code_id.value == expected


def test_mod_ood_pairs_appear_in_id_with_opposite_modifier():
    id_graphs = {
        (t.subtasks[0].patient, t.subtasks[0].target, t.subtasks[0].modifier)
        for t in suite_tasks("mod", "id")
    }
    for task in suite_tasks("mod", "ood"):
        g = task.subtasks[0]
        assert (g.patient, g.target, g.modifier) not in id_graphs
        other = Modifier.RIGHT if g.modifier is Modifier.ON else Modifier.ON
        assert (g.patient, g.target, other) in id_graphs


def test_seq_subtasks_are_mod_tasks():
    expected = [(9, 6, 1), (10, 6, 1), (9, 12, 5), (10, 12, 5), (6, 0, 16), (6, 13, 16)]
    for task, atomic in zip(suite_tasks("seq"), expected, strict=True):
        assert tuple(s.atomic.value for s in task.subtasks) == atomic
        for step in task.subtasks:
            mod = get_task("mod", step.atomic)
            assert mod.subtasks[0].patient is step.patient and mod.subtasks[0].target is step.target
            assert step.instruction == mod.instruction


def test_identifiers_are_not_interchangeable():
    assert PaperIndex(Suite.MOD, 3) != CodeId(Suite.MOD, 3)
    assert PaperIndex(Suite.MOD, 3) != 3
    with pytest.raises(TypeError):
        get_task("mod", 3)
    with pytest.raises(ValueError, match="belongs to suite act"):
        get_task("mod", PaperIndex(Suite.ACT, 1))
    with pytest.raises(TypeError):
        [0, 1, 2, 3][PaperIndex(Suite.MOD, 1)]


def test_user_task_references():
    assert parse_task_ref("3", "act").instruction == "Rotate the stove knob right."
    assert parse_task_ref("code:3", "act").paper_index.value == 7
    assert [t.paper_index.value for t in parse_task_list("0-2,code:3", "act")] == [0, 1, 2, 7]
    assert len(parse_task_list("ood", "mod")) == 6
    with pytest.raises(KeyError, match="paper indices are 0-9"):
        parse_task_ref("12", "act")
    with pytest.raises(ValueError, match="code:3"):
        parse_task_ref("three", "act")


EXPECTED_GRAPHS = {
    "Put the bowl on the stove.": (Action.PUT, Modifier.ON, Entity.BOWL, Entity.STOVE),
    "Put the cream cheese to the right of the wooden cabinet.": (
        Action.PUT,
        Modifier.RIGHT,
        Entity.CREAM_CHEESE,
        Entity.WOODEN_CABINET,
    ),
    "Rotate the stove knob right.": (Action.ROTATE, Modifier.RIGHT, Entity.STOVE_KNOB, None),
    "Rotate the cream cheese right.": (Action.ROTATE, Modifier.RIGHT, Entity.CREAM_CHEESE, None),
    "Sweep the bowl to the right of the plate.": (
        Action.SWEEP,
        Modifier.RIGHT,
        Entity.BOWL,
        Entity.PLATE,
    ),
}


@pytest.mark.parametrize("text", sorted(EXPECTED_GRAPHS))
def test_parser_examples(text):
    (g,) = parse_instruction(text)
    assert (g.action, g.modifier, g.patient, g.target) == EXPECTED_GRAPHS[text]


def test_every_instruction_parses_to_its_graph():
    """Graphs are derived by the parser, so check them against independent expectations."""
    parser = GrammarParser()
    for suite in Suite:
        for task in suite_tasks(suite):
            graphs = parser.parse(task.instruction)
            assert len(graphs) == len(task.subtasks) == (3 if suite is Suite.SEQ else 1)
            for parsed, stored in zip(graphs, task.subtasks, strict=True):
                assert (parsed.action, parsed.modifier, parsed.patient, parsed.target) == (
                    stored.action,
                    stored.modifier,
                    stored.patient,
                    stored.target,
                )
                words = task.instruction.lower()
                assert stored.patient.phrase in words
                if stored.target:
                    assert stored.target.phrase in words
                assert ("right" in parsed.instruction.lower()) == (
                    stored.modifier is Modifier.RIGHT
                )


def test_parser_rejects_unknown_words_and_lists_vocabulary():
    with pytest.raises(InstructionParseError, match=r"entities .*bowl"):
        parse_instruction("Put the banana on the plate.")
    with pytest.raises(InstructionParseError, match="relation"):
        parse_instruction("Put the bowl under the plate.")
    with pytest.raises(InstructionParseError, match="direction"):
        parse_instruction("Rotate the stove knob left.")


def test_parser_short_and_separators():
    steps = parse_instruction(
        "bowl on plate -> wine bottle right of stove; then sweep the bowl to the right of the plate"
    )
    assert [(s.action, s.patient) for s in steps] == [
        (Action.PUT, Entity.BOWL),
        (Action.PUT, Entity.WINE_BOTTLE),
        (Action.SWEEP, Entity.BOWL),
    ]


def test_seq_ood_count_matches_the_mod_tasks_of_its_steps():
    """A sequence counts its OOD steps from the Mod tasks they are (stored, not looked up)."""
    for task in suite_tasks("seq"):
        expected = sum(
            get_task(Suite.MOD, step.atomic).split is Split.OOD for step in task.subtasks
        )
        assert task.ood_count == expected
        assert (task.split is Split.OOD) == (expected > 0)
    for task in suite_tasks("mod"):
        assert task.ood_count == int(task.split is Split.OOD)


def _comani_imports(module_file) -> set[str]:
    import ast

    tree = ast.parse(module_file.read_text(encoding="utf-8"))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
        elif isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
    return {name for name in names if name.startswith("comani")}


def test_task_types_sit_below_the_registry_and_the_parser():
    """registry -> language -> task, never back: the registry <-> language circle stays cut."""
    from pathlib import Path

    import comani.tasks
    import comani.tasks.registry
    import comani.tasks.task

    package = Path(comani.tasks.__file__).parent
    assert "comani.tasks.registry" not in _comani_imports(package / "language.py")
    assert _comani_imports(package / "task.py") <= {"comani.tasks.ids", "comani.tasks.vocabulary"}
    # The old import path keeps working for code that names the registry.
    assert comani.tasks.registry.Subtask is comani.tasks.task.Subtask is comani.tasks.Subtask
    assert comani.tasks.registry.Task is comani.tasks.task.Task is comani.tasks.Task
