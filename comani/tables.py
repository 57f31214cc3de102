"""Result tables in the layout of the paper's Tables II-V, for the terminal (rich) and LaTeX.

A :class:`ResultTable` is built once from episodes (and, optionally, the paper's published rows)
and then rendered; both renderers read the same cells, so the terminal and the LaTeX never
disagree. Task columns are always in paper order (Table I), grouped ID | OOD, whatever order
the records arrived in, because columns come from the registry, not from the records.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import pandas as pd

from comani import metrics
from comani.errors import CoManiValueError
from comani.tasks import Split, Suite, suite_tasks
from comani.tasks.leakage import (
    LEAKAGE_FOOTNOTE,
    LEAKAGE_MARK,
    TRAINING_DATA_UNKNOWN,
    UNKNOWN_TRAINING_NOTE,
)

MISSING = "–"
PARTIAL_MARK = "*"
PAPER_MARK = "(paper)"
#: Label of a paper row whose switching mode the paper does not state.
UNSTATED_SWITCH = "ES/SS?"
#: What the note of a run whose policy read privileged state says (:func:`privileged`); LaTeX
#: prints it under the table, as the leakage footnote, since it changes what the row means.
PRIVILEGED_PHRASE = "read privileged simulator state"
#: Marks a row whose model trained shorter than planned (comani.episode_records.shortfall).
UNDER_TRAINED_NOTE = "under-trained"

#: Default metric per suite, as the paper reports them.
DEFAULT_METRIC = {Suite.MOD: "sr", Suite.ACT: "acsr", Suite.SEQ: "sr_2_ordered_prefix"}
#: ``--reference`` choice -> paper table per suite.
REFERENCE_TABLES = {
    "paper": {Suite.MOD: "II", Suite.ACT: "III", Suite.SEQ: "IV"},
    "paper-ablation": {Suite.MOD: "V"},
}
#: The metric each paper table reports.
_PAPER_METRICS = {"II": {"sr"}, "III": {"acsr"}, "V": {"sr"},
                  "IV": {"sr_2_ordered_prefix", "sr_3_ordered_prefix", "sr_3_final_goals", "pr"}}
SR3_DEFINITIONS = {"ordered_prefix": "sr_3_ordered_prefix", "final_goals": "sr_3_final_goals"}

_METRIC_NAMES = {"sr": "SR", "acsr": "ACSR", "sr_2_ordered_prefix": "SR₂",
                 "sr_3_ordered_prefix": "SR₃", "sr_3_final_goals": "SR₃", "pr": "PR"}
_AGGREGATE_NAMES = {"mean_id": "ID", "mean_ood": "OOD", "all": "All", "ood_0": "0 OOD",
                    "ood_1": "1 OOD", "ood_2": "2 OOD"}
#: Paper method names that need typesetting: plain text, LaTeX.
_METHOD_DISPLAY = {"pi0.5": ("π0.5", r"$\pi_{0.5}$")}
_LATEX_SPECIAL = {"SR₂": r"SR$_2$", "SR₃": r"SR$_3$", MISSING: "--"}
_LATEX_ESCAPES = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#",
                  "_": r"\_", "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}",
                  "^": r"\textasciicircum{}"}


@dataclass(frozen=True)
class Column:
    """A data column: its header levels (top to bottom) and where its value comes from."""

    headers: tuple[str, ...]
    metric: str
    paper_index: int | None = None  # a task column
    aggregate: str | None = None  # a mean column
    ood: bool = False


@dataclass(frozen=True)
class Cell:
    value: float | None  # percent
    partial: bool = False  # a mean over fewer tasks than the group has
    leaked: bool = False  # run with --allow-leakage on a trained-on OOD composition

    def text(self) -> str:
        if self.value is None or math.isnan(self.value):
            return MISSING
        return (f"{self.value:.1f}" + (PARTIAL_MARK if self.partial else "")
                + (LEAKAGE_MARK if self.leaked else ""))

    @property
    def rounded(self) -> float | None:
        if self.value is None or math.isnan(self.value):
            return None
        return round(self.value, 1)


@dataclass(frozen=True)
class Row:
    label: str
    latex_label: str
    switch: str
    cells: tuple[Cell, ...]
    paper: bool = False
    #: Competes for the bold best: not a model trained short of its plan, an oracle or a run
    #: off the protocol (:func:`is_ranked`).
    ranked: bool = True


@dataclass
class ResultTable:
    title: str
    suite: Suite
    columns: tuple[Column, ...]
    rows: list[Row]
    switch_column: bool = False
    notes: list[str] = field(default_factory=list)

    def best(self) -> set[tuple[int, int]]:
        """(row, column) positions holding a column's best value (ties share the bold).

        Nothing is bold in a column with fewer than two values or a best of zero, as in the paper;
        unranked rows and leaked cells are shown but never bold, so an under-trained, oracle or
        off-protocol number cannot read as the best result.
        """
        marked = set()
        for j in range(len(self.columns)):
            values = [(i, row.cells[j].rounded) for i, row in enumerate(self.rows)
                      if row.ranked and not row.cells[j].leaked]
            present = [(i, v) for i, v in values if v is not None]
            if len(present) < 2:
                continue
            top = max(v for _, v in present)
            if top > 0:
                marked.update((i, j) for i, v in present if v == top)
        return marked


# --------------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------------


def _atomic_columns(suite: Suite, metric: str) -> tuple[Column, ...]:
    columns = [Column(("Mean", _AGGREGATE_NAMES[a]), metric, aggregate=a, ood=a == "mean_ood")
               for a in metrics.ATOMIC_AGGREGATES]
    for split in Split:
        columns += [Column((split.value.upper(), str(t.paper_index.value)), metric,
                           paper_index=t.paper_index.value, ood=split is Split.OOD)
                    for t in suite_tasks(suite, split)]
    return tuple(columns)


def _with_acsr_means(columns: Sequence[Column]) -> tuple[Column, ...]:
    """CoMani-Mod's SR columns with the ACSR means right after the SR means."""
    means = [c for c in columns if c.aggregate]
    acsr = [Column(("Mean ACSR", c.headers[1]), "acsr", aggregate=c.aggregate, ood=c.ood)
            for c in means]
    return (*means, *acsr, *(c for c in columns if not c.aggregate))


def _seq_columns(seq_metrics: Sequence[str]) -> tuple[Column, ...]:
    """Table IV: means over All / 0 / 1 / 2 OOD, then the three fixed-order pairs of sequences."""
    columns = [Column(("Mean", _AGGREGATE_NAMES[a], _METRIC_NAMES[m]), m, aggregate=a,
                      ood=a in ("ood_1", "ood_2"))
               for a in metrics.SEQ_AGGREGATES for m in seq_metrics]
    tasks = suite_tasks(Suite.SEQ)
    for start in range(0, len(tasks), 2):  # the paper's pairs: sequences 0/1, 2/3, 4/5
        pair = tasks[start:start + 2]
        group = "ID/OOD " + ", ".join(dict.fromkeys(t.id_ood for t in pair))
        columns += [Column((group, str(t.paper_index.value), _METRIC_NAMES[m]), m,
                           paper_index=t.paper_index.value, ood=t.ood_count > 0)
                    for t in pair for m in seq_metrics]
    return tuple(columns)


def _cell_key(column: Column) -> int | str:
    """A column's cell address: the task's paper index, or the aggregate's name."""
    return column.paper_index if column.paper_index is not None else str(column.aggregate)


def _our_rows(episodes: pd.DataFrame, columns: Sequence[Column],
              with_switch_in_label: bool) -> list[Row]:
    task_table = metrics.task_metrics(episodes)
    values: dict[tuple[str, str, int | str], tuple[float, bool]] = {}
    for metric in {c.metric for c in columns}:
        for run, index, value in zip(task_table["run"], task_table["paper_index"],
                                     task_table[metric], strict=True):
            values[(run, metric, int(index))] = (100 * value, False)
        means = metrics.aggregate_means(task_table, metric)
        for run, aggregate, value, present, expected in means[
                ["run", "aggregate", "value", "tasks", "expected"]].itertuples(index=False):
            values[(run, metric, aggregate)] = (100 * value, present < expected)
    rows = []
    for run, part in episodes.groupby("run", sort=False):
        first = part.iloc[0]
        label = str(run)
        if not with_switch_in_label:  # the switch has its own column
            full = metrics.run_label(first["policy"], first["variant"], first["switch"])
            base = metrics.run_label(first["policy"], first["variant"], "")
            label = base + label.removeprefix(full)
        label = marked_label(label, part)
        leaked = _leaked_cells(part, columns)
        cells = tuple(Cell(*values.get((run, c.metric, _cell_key(c)), (None, False)),
                           leaked=_cell_key(c) in leaked) for c in columns)
        rows.append(Row(label, latex_escape(label), str(first["switch"]).upper(), cells,
                        ranked=is_ranked(part)))
    return rows


def marked_label(label: str, part: pd.DataFrame) -> str:
    """``label`` with what it must say about the run's model, from its episodes: that nothing
    records its training data, that it trained shorter than planned (tables and figures)."""
    if (part.get("training_data", pd.Series(dtype=str)) == TRAINING_DATA_UNKNOWN).any():
        label += f" ({UNKNOWN_TRAINING_NOTE})"
    if _flagged(part, "under_trained"):
        label += f" ({UNDER_TRAINED_NOTE})"
    return label


def is_ranked(part: pd.DataFrame) -> bool:
    """Whether one run's numbers compete as results: not under-trained, not privileged, played
    under the protocol."""
    return not (_flagged(part, "under_trained") or _flagged(part, "privileged")
                or _off_protocol_settings(part))


def _flagged(part: pd.DataFrame, column: str) -> bool:
    """Whether any episode has a non-empty ``column`` (the reasons loading.py records)."""
    return column in part and bool(part[column].astype(bool).any())


def _off_protocol_settings(part: pd.DataFrame) -> list[str]:
    """``"budget 50 steps"``-style settings of one run that differ from the protocol's."""
    protocol = {"budget": metrics.PROTOCOL_BUDGET, "world": metrics.PROTOCOL_WORLD}
    return [f"{column} {value}" for column, default in protocol.items() if column in part
            for value in part[column].unique() if value != default]


def _leaked_cells(part: pd.DataFrame, columns: Sequence[Column]) -> set[int | str]:
    """Cell keys of one run that include leaked episodes: the tasks, and the means over them."""
    if "leaked" not in part:
        return set()
    tasks = {int(i) for i in part.loc[part["leaked"], "paper_index"]}
    if not tasks:
        return set()
    suite = Suite(part["suite"].iloc[0])
    groups = metrics.aggregate_groups(suite)
    means = {c.aggregate for c in columns if c.aggregate and
             tasks & {t.paper_index.value for t in groups.get(c.aggregate, ())}}
    return tasks | {str(m) for m in means}


def _paper_rows(table: str, columns: Sequence[Column], with_switch_in_label: bool) -> list[Row]:
    """The paper's published rows, cell by cell for the same columns as ours."""
    reference = metrics.load_reference(table)
    rows = []
    for (method, variant, switch), part in reference.groupby(["method", "variant", "switch"],
                                                            sort=False):
        plain, latex = _METHOD_DISPLAY.get(method, (method, latex_escape(method)))
        if variant:
            plain, latex = f"{plain} {variant}", f"{latex} {latex_escape(variant)}"
        if with_switch_in_label and switch:  # the reference records each row's mode
            shown = UNSTATED_SWITCH if switch == "unstated" else switch.upper()
            plain, latex = f"{plain} {shown}", f"{latex} {shown}"
        published = {
            (metric, int(index) if pd.notna(index) else aggregate): value
            for metric, index, aggregate, value in zip(
                part["metric"], part["paper_index"], part["aggregate"], part["value"], strict=True)
        }
        cells = [Cell(published.get((c.metric, _cell_key(c)))) for c in columns]
        rows.append(Row(f"{plain} {PAPER_MARK}", rf"\textit{{{latex} {PAPER_MARK}}}",
                        switch.upper(), tuple(cells), paper=True))
    return rows


def build_table(
    episodes: pd.DataFrame | None,
    suite: Suite | str,
    metric: str | None = None,
    reference: str | None = None,
    sr3: str = "ordered_prefix",
) -> ResultTable:
    """One suite's table: our runs (rows in the order they were given), then the paper's rows.

    ``metric`` picks SR or ACSR for Mod/Act; Seq always shows SR_2, SR_3 and PR, with SR_3 under
    the ``sr3`` definition (``ordered_prefix`` or ``final_goals``).
    """
    suite = Suite.parse(suite)
    if episodes is not None:
        episodes = episodes[episodes["suite"] == suite.value]
    notes: list[str] = []
    if suite is Suite.SEQ:
        if sr3 not in SR3_DEFINITIONS:
            raise CoManiValueError(f"unknown SR_3 definition {sr3!r}; choose one of: "
                                   f"{', '.join(SR3_DEFINITIONS)}")
        seq_metrics = ("sr_2_ordered_prefix", SR3_DEFINITIONS[sr3], "pr")
        columns = _seq_columns(seq_metrics)
        title = f"{suite.title} SR₂, SR₃ ({sr3.replace('_', ' ')}) and PR (%)"
        notes.append(
            "SR₂/SR₃: first 2/3 subtasks completed in order; PR: mean fraction of the ordered "
            "prefix. " + ("SR₃ here is the ordered prefix." if sr3 == "ordered_prefix" else
                          "SR₃ here is the final-goal conjunction (all goals true at the end).")
        )
    else:
        metric = metric or DEFAULT_METRIC[suite]
        if metric not in ("sr", "acsr"):
            raise CoManiValueError(f"{suite.title} tables show sr or acsr, not {metric!r}")
        columns = _atomic_columns(suite, metric)
        if suite is Suite.MOD and metric == "sr" and episodes is not None and not episodes.empty:
            columns = _with_acsr_means(columns)
            notes.append("Mean ACSR: the goal reached by the instructed action (a put that "
                         "carried), beside the paper's SR, so pushes and drags that reach a Mod "
                         "goal show; per task with --metric acsr.")
        title = f"{suite.title} {_METRIC_NAMES[metric]} (%)"
    switch_column = suite is Suite.SEQ
    rows = [] if episodes is None or episodes.empty else _our_rows(episodes, columns,
                                                                  not switch_column)
    if reference is not None:
        rows += _reference_rows(reference, suite, columns, notes, sr3, switch_column)
    if episodes is not None and not episodes.empty and suite is Suite.SEQ:
        differing = metrics.prefix_disagreements(episodes)
        if len(differing):
            notes.append(f"{len(differing)} episode(s) whose runner-recorded ordered_prefix "
                         "differs from their completed steps (a later goal first held between "
                         "two earlier completions); SR_k and PR here use the completed steps.")
    if any(cell.partial for row in rows for cell in row.cells):
        notes.append(f"{PARTIAL_MARK} mean over the tasks present only (some tasks not run)")
    leaked = any(cell.leaked for row in rows for cell in row.cells)
    if leaked:
        notes.append(LEAKAGE_FOOTNOTE)
    if leaked or any(not row.ranked for row in rows):
        notes.append("Bold marks the best ranked value per column; under-trained, privileged "
                     "and off-protocol rows and leaked cells are shown but not ranked.")
    if any(UNKNOWN_TRAINING_NOTE in row.label for row in rows):
        notes.append(f"({UNKNOWN_TRAINING_NOTE}): the policy carries no training provenance "
                     "(remote or plug-in), so OOD cells could not be checked for leakage.")
    if episodes is not None and not episodes.empty:
        notes += (differing_settings(episodes) + off_protocol(episodes) + privileged(episodes)
                  + under_trained(episodes))
    notes.append("Means weight every task equally; task numbers are paper indices (Table I).")
    return ResultTable(title, suite, columns, rows, switch_column, notes)


#: Recorded settings that change what a rate means; runs side by side that differ in one are
#: named, so a reader does not compare rules (or perception) while believing to compare policies.
JUDGING_SETTINGS = {"checkers_version": "checkers version", "perception": "perception",
                    "perception_version": "perception version",
                    "scenes": "initial states (scene set)", "budget": "step budget",
                    "world": "environment", "image_size": "image size",
                    "sim_version": "simulator version"}


def differing_settings(episodes: pd.DataFrame) -> list[str]:
    """A note per setting in :data:`JUDGING_SETTINGS` whose value differs between the runs."""
    notes = []
    for column, name in JUDGING_SETTINGS.items():
        if column not in episodes or episodes[column].nunique() < 2:
            continue
        per_run = episodes.groupby("run", sort=False)[column].unique()
        listed = "; ".join(f"{run}: {', '.join(map(str, values))}"
                           for run, values in per_run.items())
        notes.append(f"Not like for like: the runs differ in {name} ({listed}); their rates "
                     f"were judged or observed differently, not only by different policies.")
    return notes


def off_protocol(episodes: pd.DataFrame) -> list[str]:
    """A note per run played with another step budget or in an injected world: its rates do not
    measure what the protocol's (and the paper's) do."""
    notes = []
    for run, part in episodes.groupby("run", sort=False):
        changed = _off_protocol_settings(part)
        if changed:
            notes.append(f"{run} was not played under CoMani's protocol ({'; '.join(changed)}): "
                         "its rates are not comparable with protocol runs or the paper's.")
    return notes


def privileged(episodes: pd.DataFrame) -> list[str]:
    """A note per run whose policy was handed the simulator's truth (an oracle: its rates say
    nothing of perception, whatever else it learned)."""
    return _note_per_run(episodes, "privileged", lambda run, handed: (
        f"{run} {PRIVILEGED_PHRASE} ({handed}): an oracle's rates, not a perception result."))


def under_trained(episodes: pd.DataFrame) -> list[str]:
    """A note per run whose model trained shorter than planned: its rates are not the method's
    result at that config."""
    return _note_per_run(episodes, "under_trained", lambda run, reasons: (
        f"{run} ({UNDER_TRAINED_NOTE}): {reasons}; not a result of the method at this config."))


def _note_per_run(episodes: pd.DataFrame, column: str,
                  sentence: Callable[[str, str], str]) -> list[str]:
    """``sentence(run, values)`` for each run with a non-empty ``column`` (its distinct values
    joined), in the order the runs were given."""
    if column not in episodes:
        return []
    notes = []
    for run, part in episodes.groupby("run", sort=False):
        values = "; ".join(value for value in part[column].unique() if value)
        if values:
            notes.append(sentence(str(run), values))
    return notes


def _reference_rows(reference: str, suite: Suite, columns: Sequence[Column], notes: list[str],
                    sr3: str, switch_column: bool) -> list[Row]:
    if reference not in REFERENCE_TABLES:
        raise CoManiValueError(f"unknown reference {reference!r}; choose one of: "
                               f"{', '.join(REFERENCE_TABLES)}")
    table = REFERENCE_TABLES[reference].get(suite)
    if table is None:
        raise CoManiValueError(f"--reference {reference} has no {suite.title} table; the paper's "
                               "ablations (Table V) are on CoMani-Mod only")
    wanted = {c.metric for c in columns}
    if not wanted & _PAPER_METRICS[table]:
        shown = ", ".join(sorted(_PAPER_METRICS[table]))
        notes.append(f"The paper's Table {table} reports {shown} only; no paper rows for this "
                     "metric.")
        return []
    notes.append(f"Rows marked {PAPER_MARK} are the paper's published numbers (Table {table}), "
                 "not runs of this toolkit.")
    if suite is Suite.SEQ:
        notes.append(
            "Paper SR₃ " + ("under ordered prefix: the GraphPoint cells come from the LaTeX "
                            "comment under Table IV (ES 63/120, SS 53/120)." if sr3 ==
                            "ordered_prefix" else "as printed: the GraphPoint rows are the "
                            "final-goal conjunction, the baselines coincide under both.")
        )
    rows = _paper_rows(table, columns, not switch_column)
    if any(UNSTATED_SWITCH in row.label for row in rows):
        notes.append(f"{UNSTATED_SWITCH}: the paper does not say whether this row ended its "
                     "episodes on the environment's goal (ES) or on predicted progress (SS); "
                     "comani/data/reference/README.md has the evidence per row.")
    return rows


def build_tables(episodes: pd.DataFrame | None, suites: Iterable[Suite | str] | None = None,
                 **options: str | None) -> list[ResultTable]:
    """One table per suite present in ``episodes`` (or the given ``suites``), in suite order."""
    present = set() if episodes is None else set(episodes["suite"])
    chosen = [Suite.parse(s) for s in suites] if suites else [s for s in Suite
                                                                if s.value in present]
    if not chosen:
        raise CoManiValueError("nothing to tabulate: give runs, or --suite with --reference")
    return [build_table(episodes, s, **options) for s in chosen]


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------


def latex_escape(text: str) -> str:
    """Escape LaTeX's special characters in plain text (labels, headers)."""
    return "".join(_LATEX_ESCAPES.get(ch, ch) for ch in text)


def _ascii(text: str) -> str:
    """LaTeX comments in plain ASCII, so any engine and encoding reads the file."""
    return text.translate(str.maketrans({"₂": "_2", "₃": "_3", "–": "-", "π": "pi",
                                         LEAKAGE_MARK: "(dagger)", "→": "->"}))


def _latex_text(text: str) -> str:
    return _LATEX_SPECIAL.get(text, latex_escape(text))


def _spans(columns: Sequence[Column], level: int) -> list[tuple[str, int, int]]:
    """Runs of consecutive columns sharing headers down to ``level``: (text, start, stop)."""
    spans: list[tuple[str, int, int]] = []
    for j, column in enumerate(columns):
        if spans and columns[spans[-1][1]].headers[:level + 1] == column.headers[:level + 1]:
            text, start, _ = spans[-1]
            spans[-1] = (text, start, j + 1)
        else:
            spans.append((column.headers[level], j, j + 1))
    return spans


def _rule_after(columns: Sequence[Column]) -> set[int]:
    """Column indices followed by a vertical rule: ends of every non-leaf header group."""
    depth = len(columns[0].headers)
    ends = {stop - 1 for level in range(depth - 1) for _, _, stop in _spans(columns, level)}
    return ends - {len(columns) - 1}


def to_latex(table: ResultTable) -> str:
    """A ``tabular`` that compiles with plain LaTeX (no packages), bold best per column."""
    columns = table.columns
    lead = 2 if table.switch_column else 1
    rules = _rule_after(columns)
    spec = "l|" + ("c|" if table.switch_column else "")
    spec += "".join("c" + ("|" if j in rules else "") for j in range(len(columns)))
    first_data, last_data = lead + 1, lead + len(columns)
    lines = [f"% {_ascii(table.title)} -- generated by `comani table`"]
    lines += [f"% {_ascii(note)}" for note in table.notes]
    lines += [rf"\begin{{tabular}}{{{spec}}}", r"\hline"]
    depth = len(columns[0].headers)
    for level in range(depth):
        head = ["Method", "Switch"][:lead] if level == 0 else [""] * lead
        for text, start, stop in _spans(columns, level):
            width = stop - start
            align = "c|" if stop - 1 in rules else "c"
            cell = _latex_text(text)
            head.append(cell if width == 1 and level == depth - 1 and align == "c"
                        else rf"\multicolumn{{{width}}}{{{align}}}{{{cell}}}")
        lines.append(" & ".join(head) + r" \\")
        lines.append(rf"\cline{{{first_data}-{last_data}}}" if level < depth - 1 else r"\hline")
    best = table.best()
    previous_paper = False
    for i, row in enumerate(table.rows):
        if row.paper and not previous_paper and i > 0:
            lines.append(r"\hline")
        previous_paper = row.paper
        cells = [row.latex_label] + ([row.switch] if table.switch_column else [])
        for j, cell in enumerate(row.cells):
            text = (_latex_text(cell.text()).replace(PARTIAL_MARK, r"$^{*}$")
                    .replace(LEAKAGE_MARK, r"$^{\dagger}$"))
            cells.append(rf"\textbf{{{text}}}" if (i, j) in best else text)
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\hline", r"\end{tabular}"]
    if LEAKAGE_FOOTNOTE in table.notes:  # printed, not only a comment: the cells depend on it
        footnote = latex_escape(LEAKAGE_FOOTNOTE.removeprefix(LEAKAGE_MARK).strip())
        lines.append(rf"\par $^{{\dagger}}$ {footnote}")
    lines += [rf"\par {latex_escape(note)}" for note in table.notes
              if PRIVILEGED_PHRASE in note or f"({UNDER_TRAINED_NOTE})" in note]
    return "\n".join(lines) + "\n"


def latex_document(tables: Sequence[ResultTable]) -> str:
    """A minimal standalone document around the tables (to check that they compile)."""
    body = "\n\\bigskip\n\n".join(to_latex(t) for t in tables)
    return ("\\documentclass{article}\n\\begin{document}\n\\tiny\n" + body
            + "\\end{document}\n")


_CELL_WIDTH = 6  # "100.0*" plus one space of padding


def _column_chunks(table: ResultTable, width: int | None) -> list[list[int]]:
    """Column indices per terminal table: whole top-level groups, as many as fit in ``width``."""
    groups = [list(range(start, stop)) for _, start, stop in _spans(table.columns, 0)]
    if width is None:
        return [[j for g in groups for j in g]]
    lead = max([len(r.label) for r in table.rows] + [len("Method")]) + 4  # + edges
    lead += 7 if table.switch_column else 0
    chunks: list[list[int]] = []
    for group in groups:
        if chunks and lead + _CELL_WIDTH * (len(chunks[-1]) + len(group)) <= width:
            chunks[-1].extend(group)
        else:
            chunks.append(list(group))
    return chunks


def to_rich(table: ResultTable, width: int | None = None) -> list:
    """Rich tables for the terminal, split at group boundaries (Mean | ID | OOD, ...) so that
    each fits in ``width`` characters instead of rich dropping or squeezing columns."""
    from rich import box
    from rich.markup import escape
    from rich.table import Table

    best = table.best()
    parts = _column_chunks(table, width)
    out = []
    for n, indices in enumerate(parts):
        title = table.title if n == 0 else None
        rich_table = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD,
                           pad_edge=False, padding=(0, 0, 0, 1))
        rich_table.add_column("Method", no_wrap=True)
        if table.switch_column:
            rich_table.add_column("Switch")
        shown = [table.columns[j] for j in indices]
        for k, column in enumerate(shown):
            levels = [h if k == 0 or shown[k - 1].headers[:lvl + 1] != column.headers[:lvl + 1]
                      else "" for lvl, h in enumerate(column.headers)]
            rich_table.add_column("\n".join(levels), justify="right", min_width=5,
                                  overflow="fold",
                                  header_style="bold yellow" if column.ood else "bold")
        previous_paper = False
        for i, row in enumerate(table.rows):
            if row.paper and not previous_paper and i > 0:
                rich_table.add_section()
            previous_paper = row.paper
            # labels are data (run names like "graphpoint ES [run-dir]"), not Rich markup
            cells = [escape(row.label)] + ([row.switch] if table.switch_column else [])
            for j in indices:
                text = row.cells[j].text()
                cells.append(f"[bold]{text}[/bold]" if (i, j) in best else text)
            rich_table.add_row(*cells, style="dim italic" if row.paper else None)
        out.append(rich_table)
    return out


def intervals_table(episodes: pd.DataFrame, suite: Suite | str, metric: str | None = None):
    """Pooled successes/episodes per group with Wilson 95% intervals, for the terminal."""
    from rich.markup import escape
    from rich.table import Table

    suite = Suite.parse(suite)
    part = episodes[episodes["suite"] == suite.value]
    wanted = (["sr_2_ordered_prefix", "sr_3_ordered_prefix", "sr_3_final_goals"]
              if suite is Suite.SEQ else [metric or DEFAULT_METRIC[suite]])
    table = Table(title=f"{suite.title}: pooled rates with Wilson 95% intervals",
                  title_justify="left")
    for name in ("run", "metric", "group", "successes", "rate", "95% CI"):
        table.add_column(name, justify="left" if name in ("run", "metric", "group") else "right")
    for m in wanted:
        for _, r in metrics.pooled_rates(part, m).iterrows():
            table.add_row(escape(str(r["run"])), m, _AGGREGATE_NAMES[r["aggregate"]],
                          f"{r['successes']}/{r['episodes']}", f"{100 * r['rate']:.1f}",
                          f"[{100 * r['low']:.1f}, {100 * r['high']:.1f}]")
    return table


def switch_table(episodes: pd.DataFrame):
    """How each sequence run's subtasks ended (:func:`comani.metrics.switch_audit`), or None
    when there are no sequence episodes. Only the outcomes that occurred get a column, and the
    caption says what each means."""
    from rich.markup import escape
    from rich.table import Table

    audit = metrics.switch_audit(episodes)
    if audit.empty:
        return None
    outcomes = [o for o in metrics.SWITCH_OUTCOMES if audit[o].sum()]
    legend = "; ".join(f"{o}: {metrics.SWITCH_OUTCOMES[o]}" for o in outcomes)
    table = Table(title=f"{Suite.SEQ.title}: how subtasks ended (switch events)",
                  title_justify="left", caption=legend, caption_justify="left")
    table.add_column("run", no_wrap=True)
    table.add_column("episodes", justify="right")
    for outcome in outcomes:
        table.add_column(outcome, justify="right")
    for _, row in audit.iterrows():
        table.add_row(escape(str(row["run"])), str(row["episodes"]),
                      *(str(row[o]) for o in outcomes))
    return table


def failure_tables(episodes: pd.DataFrame, per_class: int = 3) -> list:
    """Why episodes failed (:mod:`comani.metrics.failures`), per run and suite: the classes by
    split, then each class's commonest reasons (the checkers' sentences, numbers as #)."""
    from rich.markup import escape
    from rich.table import Table

    from comani.metrics.failures import CLASSES

    counts = metrics.failure_counts(episodes)
    top = metrics.top_reasons(episodes, per_class)
    out = []
    for (run, suite), part in counts.groupby(["run", "suite"], sort=False):
        title = f"{escape(str(run))} on {Suite(suite).title}: why episodes failed"
        classes = Table(title=title, title_justify="left",
                        caption=f"share: of all {part['episodes'].iloc[0]} episodes. ACSR "
                                "counts a goal met by another action as a failure, SR as a "
                                "success.", caption_justify="left")
        for name in ("class", "ID", "OOD", "share"):
            classes.add_column(name, justify="left" if name == "class" else "right",
                               no_wrap=True)
        for _, r in part.iterrows():
            classes.add_row(r["failure"], str(r["id"]), str(r["ood"]), f"{100 * r['share']:.1f}%")
        reasons = Table(title=f"commonest reasons per class (top {per_class})",
                        title_justify="left")
        reasons.add_column("class", no_wrap=True)
        reasons.add_column("episodes", justify="right", no_wrap=True)
        reasons.add_column("reason")
        reasons.add_column("tasks", max_width=10)
        mine = top[(top["run"] == run) & (top["suite"] == suite)]
        mine = mine.assign(order=mine["failure"].map(CLASSES.index)).sort_values(
            ["order", "count"], ascending=[True, False], kind="stable")
        for _, r in mine.iterrows():
            reasons.add_row(r["failure"], str(r["count"]), escape(r["reason"]),
                            ", ".join(map(str, r["tasks"])))
        out += [classes, reasons]
        instead = _instead_table(episodes[(episodes["run"] == run)
                                          & (episodes["suite"] == suite)])
        if instead is not None:
            out.append(instead)
    return out


def _instead_table(episodes: pd.DataFrame) -> Any:
    """Which neighbouring instruction's goal the failed puts and sweeps met instead
    (:mod:`comani.metrics.instead`), ID and OOD apart, with the commonest; None without any."""
    from rich.markup import escape
    from rich.table import Table

    from comani.metrics.instead import instead_counts, instead_rows

    rows = instead_rows(episodes)
    if rows.empty:
        return None
    table = Table(title="what the failed puts and sweeps ended up doing instead",
                  title_justify="left", caption_justify="left",
                  caption="the final state judged by the goals of the instructions next to its "
                          "own: the other modifier (same patient and target), the same modifier "
                          "with another target, another patient brought there")
    for name in ("met the goal of", "ID", "OOD", "commonest"):
        table.add_column(name, justify="right" if name in ("ID", "OOD") else "left")
    for _, r in instead_counts(rows).iterrows():
        mine = rows[(rows["kind"] == r["kind"]) & (rows["met"] != "")]
        common = (mine.groupby(["task", "met"]).size().sort_values(ascending=False).head(2))
        shown = "; ".join(f"{task}: {met} x{n}" for (task, met), n in common.items())
        table.add_row(r["kind"], str(r["id"]), str(r["ood"]), escape(shown))
    return table
