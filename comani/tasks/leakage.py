"""Train/test leakage between a checkpoint's training data and the tasks it is evaluated on.

CoMani's OOD splits only measure recombination if the OOD *composition* was never trained on,
but the suites share compositions: Act ID 1 ("Put the bowl to the right of the stove.") is Mod
OOD 13, Mod ID 7 is Act OOD 7, and CoMani-Seq counts a step as OOD when its Mod task is. A model
trained on Mod + Act ID data has therefore seen Mod OOD 13. Comparing subtask graphs (action,
modifier, patient, target), not task numbers, catches every such overlap.

A checkpoint's *provenance* is a plain dict written at training time::

    {"trained_tasks": [{"suite", "paper_index", "code_id", "split", "action", "modifier",
                        "patient", "target", "demos"}, ...],
     "datasets": [{"path": ..., "sha256": ...}, ...],
     "reconstructed": "why" (optional: rebuilt after the fact, not read from the data),
     "incomplete": "why" (optional: warm-started from weights of unknown training data)}

Pure functions over the task registry: no torch, no files.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from comani.errors import CoManiError
from comani.tasks.ids import PaperIndex
from comani.tasks.registry import all_tasks, get_task, suite_tasks
from comani.tasks.task import Subtask, Task
from comani.tasks.vocabulary import Entity, Split, Suite

#: What records and tables say about a policy's training data.
TRAINING_DATA_KNOWN = "known"
TRAINING_DATA_UNKNOWN = "unknown"
TRAINING_DATA_NONE = "none"  # not a learned policy (the scripted expert)
#: Mark of a leaked cell in terminal and LaTeX tables, and the footnote that explains it.
LEAKAGE_MARK = "†"
LEAKAGE_FOOTNOTE = ("† run with --allow-leakage: the checkpoint was trained on this OOD "
                    "composition (records list the overlap)")
UNKNOWN_TRAINING_NOTE = "training data unknown"


class LeakageError(CoManiError, ValueError):
    """Evaluating OOD tasks whose subtask graph the checkpoint was trained on."""


@dataclass(frozen=True, order=True)
class Graph:
    """A subtask graph without its wording: what a model is trained on and evaluated against."""

    action: str
    modifier: str
    patient: str
    target: str | None

    @classmethod
    def of(cls, subtask: Subtask) -> Graph:
        return cls(subtask.action.value, subtask.modifier.value, subtask.patient.value,
                   subtask.target.value if subtask.target else None)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Graph:
        return cls(str(data["action"]), str(data["modifier"]), str(data["patient"]),
                   str(data["target"]) if data.get("target") else None)

    def __str__(self) -> str:
        patient = Entity.parse(self.patient).phrase
        head = f"{self.action}/{self.modifier} {patient}"
        return f"{head} → {Entity.parse(self.target).phrase}" if self.target else head


def task_label(task: Task) -> str:
    """``"Mod OOD 13"``: suite, split and paper index, as the refusal and warnings name tasks."""
    return f"{task.suite.value.capitalize()} {task.split.value.upper()} {task.paper_index.value}"


def trained_task(task: Task, demos: int | None = None) -> dict[str, Any]:
    """One provenance entry for an atomic registry task."""
    (subtask,) = task.subtasks
    entry: dict[str, Any] = {"suite": task.suite.value, "paper_index": task.paper_index.value,
                             "code_id": task.code_id.value, "split": task.split.value,
                             **{k: v for k, v in subtask.to_dict().items()
                                if k in ("action", "modifier", "patient", "target")}}
    if demos is not None:
        entry["demos"] = int(demos)
    return entry


def trained_tasks_from_demos(demos: Iterable[Any]) -> list[dict[str, Any]]:
    """The tasks a dataset trains on, one entry per (suite, paper index) with its demo count.

    ``demos`` are :class:`policies.common.dataset.DemoInfo`-like objects (``suite``,
    ``paper_index``, ``action``, ``modifier``, ``patient``, ``target``) or the ``comani``
    metadata (:class:`comani.datagen.hdf5.DemoMeta`, or its dict). The graph is taken from the
    metadata, not the registry, so data whose metadata disagrees with the registry is still
    judged by what it really contains.
    """
    counts: dict[tuple[str, int], int] = {}
    graphs: dict[tuple[str, int], Graph] = {}
    for demo in demos:
        if isinstance(demo, Mapping):
            key = (Suite.parse(demo["suite"]).value, int(demo["paper_index"]))
            graph = Graph.from_dict(demo["subtask"])
        else:
            key = (Suite.parse(demo.suite).value, int(demo.paper_index))
            graph = Graph(demo.action, demo.modifier, demo.patient, demo.target or None)
        counts[key] = counts.get(key, 0) + 1
        graphs.setdefault(key, graph)
    out = []
    for (suite, paper), n in sorted(counts.items()):
        task = get_task(suite, PaperIndex(Suite.parse(suite), paper))
        graph = graphs[(suite, paper)]
        out.append({**trained_task(task, n), "action": graph.action, "modifier": graph.modifier,
                    "patient": graph.patient, "target": graph.target})
    return out


def registry_provenance(suites_splits: Iterable[tuple[str, str]], reason: str
                        ) -> dict[str, Any]:
    """Provenance rebuilt from the registry (e.g. ``[("mod", "id"), ("act", "id")]``) for a
    checkpoint trained before provenance was recorded; ``reason`` says how it is known."""
    tasks = [t for suite, split in suites_splits for t in suite_tasks(suite, split)]
    return {"trained_tasks": [trained_task(t) for t in tasks], "datasets": [],
            "reconstructed": reason}


def merge_provenance(own: Mapping[str, Any], earlier: Mapping[str, Any] | None
                     ) -> dict[str, Any]:
    """A warm-started model has seen its own data and everything its initial weights saw."""
    merged = {"trained_tasks": list(own["trained_tasks"]), "datasets": list(own["datasets"])}
    if earlier is None:
        merged["incomplete"] = ("warm-started from a checkpoint without provenance: the tasks "
                                "its weights were trained on are unknown")
        return merged
    seen = {(e["suite"], e["paper_index"]) for e in merged["trained_tasks"]}
    merged["trained_tasks"] += [e for e in earlier["trained_tasks"]
                                if (e["suite"], e["paper_index"]) not in seen]
    merged["datasets"] += [d for d in earlier["datasets"] if d not in merged["datasets"]]
    for key in ("reconstructed", "incomplete"):
        if earlier.get(key):
            merged[key] = f"inherited from the warm start: {earlier[key]}"
    return merged


@dataclass(frozen=True)
class Overlap:
    """An evaluated OOD composition that a trained task shares."""

    evaluated: Task
    trained: str  # label of the trained task, e.g. "Act ID 1"
    seen_as: str  # how the evaluated composition is named, e.g. "Mod OOD 13"
    graph: Graph

    def __str__(self) -> str:
        names = self.seen_as if self.trained == self.seen_as else f"{self.trained} = {self.seen_as}"
        return f"{names}: trained on {self.graph}"


def _trained_label(entry: Mapping[str, Any]) -> str:
    split = str(entry.get("split", "?")).upper()
    return f"{Suite.parse(entry['suite']).value.capitalize()} {split} {entry['paper_index']}"


def ood_compositions(task: Task) -> list[tuple[str, Graph]]:
    """The compositions of ``task`` that count as OOD, each with its name: an atomic OOD task
    itself, or the OOD-counted steps of a sequence (``"Seq OOD 5 step 2 (Mod OOD 13)"``)."""
    if not task.is_sequence:
        return [(task_label(task), Graph.of(task.subtasks[0]))] if task.split is Split.OOD else []
    out = []
    for step, subtask in enumerate(task.subtasks, start=1):
        atomic = get_task(Suite.MOD, subtask.atomic) if subtask.atomic else None
        if atomic is not None and atomic.split is Split.OOD:
            out.append((f"{task_label(task)} step {step} ({task_label(atomic)})",
                        Graph.of(subtask)))
    return out


def find_leakage(provenance: Mapping[str, Any], tasks: Iterable[Task]) -> list[Overlap]:
    """Every OOD composition among ``tasks`` that the provenance's trained tasks contain."""
    trained: dict[Graph, list[str]] = {}
    for entry in provenance.get("trained_tasks", []):
        trained.setdefault(Graph.from_dict(entry), []).append(_trained_label(entry))
    return [Overlap(task, label, name, graph)
            for task in tasks
            for name, graph in ood_compositions(task)
            for label in trained.get(graph, [])]


def leakage_refusal(overlaps: Iterable[Overlap]) -> str:
    """The one-line error for a refused evaluation: every overlap, then the two ways out."""
    listed = "; ".join(dict.fromkeys(str(o) for o in overlaps))
    return (f"refusing to evaluate OOD tasks this checkpoint was trained on ({listed}); "
            "evaluate a checkpoint trained without them (the paper trains one model per suite "
            "with its OOD tasks excluded), or pass --allow-leakage to run anyway (every record "
            "and table then marks it)")


def ood_anywhere() -> dict[Graph, list[str]]:
    """Every composition that counts as OOD in some suite, with the names it goes by there
    (the atomic OOD task first, then the sequences counting it)."""
    by_graph: dict[Graph, list[str]] = {}
    for task in all_tasks():
        for name, graph in ood_compositions(task):
            if task.is_sequence:
                by_graph.setdefault(graph, []).append(name.split(" (")[0])
            else:
                by_graph.setdefault(graph, []).insert(0, name)
    return by_graph


def ood_elsewhere(provenance: Mapping[str, Any]) -> list[str]:
    """What ``comani train`` warns about: each trained task whose graph is OOD in some suite
    (``"Act ID 1 = Mod OOD 13 (put/right bowl → stove)"``), with the sequences counting it."""
    by_graph = ood_anywhere()
    warnings = []
    for entry in provenance.get("trained_tasks", []):
        graph = Graph.from_dict(entry)
        names = by_graph.get(graph)
        if names:
            warnings.append(f"{_trained_label(entry)} = {', '.join(names)} ({graph})")
    return warnings
