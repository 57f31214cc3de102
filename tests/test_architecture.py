"""The package's import structure, read statically from the source (nothing is imported).

Every import counts: module level, inside function bodies and under ``if TYPE_CHECKING:``.
Function-body imports are how cycles hide today (``comani.evaluation`` reached into
``policies`` that way); a ``TYPE_CHECKING`` import exists because the runtime import would be
circular, so the two modules still know each other, which is the coupling a layered design
avoids (a typing-only back-reference becomes a Protocol in the lower module). Imports by string
(``comani.importing.load_target``, the policy registry's ``"module:callable"`` targets) are data
and do not count: that is how the benchmark names a method without depending on it.
"""

from __future__ import annotations

import ast
import itertools
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "comani"
#: Top-level packages the benchmark must not import: the method and the command line sit above it.
FORBIDDEN_PACKAGES = ("policies", "cli")

#: Cycle edges tolerated while an area is being redesigned, keyed (importer, imported), each
#: with why and the issue that removes it. Empty since the ``comani/sim`` circle (issue 18 item
#: 3) was broken: no cycle is tolerated. An entry must still close a cycle
#: (test_known_cycle_edges_are_still_needed), so the set can only shrink back to empty.
KNOWN_CYCLE_EDGES: dict[tuple[str, str], str] = {}


@dataclass(frozen=True)
class Import:
    """One import statement's target inside a module (``line`` for the failure message)."""

    target: str
    line: int


def package_modules(package: str = PACKAGE) -> dict[str, Path]:
    """Every module of ``package`` by dotted name (a package by its ``__init__.py``)."""
    modules = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path
    return modules


def module_imports(name: str, path: Path, modules: Mapping[str, Path]) -> Iterator[Import]:
    """Every import anywhere in the module; ``from a import b`` names the module ``a.b`` when
    that is a module of the package, else ``a``."""
    is_package = path.name == "__init__.py"
    here = name.split(".") if is_package else name.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield Import(alias.name, node.lineno)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: level 1 is this package, 2 its parent, ...
                base = here[: len(here) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            for alias in node.names:
                submodule = f"{source}.{alias.name}"
                yield Import(submodule if submodule in modules else source, node.lineno)


def import_graph() -> dict[str, dict[str, int]]:
    """module -> {imported module of the package: first line}, self-imports left out."""
    modules = package_modules()
    graph: dict[str, dict[str, int]] = {}
    for name, path in modules.items():
        edges: dict[str, int] = {}
        for found in module_imports(name, path, modules):
            if found.target in modules and found.target != name:
                edges.setdefault(found.target, found.line)
        graph[name] = edges
    return graph


def strongly_connected(graph: Mapping[str, Mapping[str, int]]) -> list[list[str]]:
    """The graph's strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for child in graph.get(node, {}):
            if child not in index:
                visit(child)
                low[node] = min(low[node], low[child])
            elif child in on_stack:
                low[node] = min(low[node], index[child])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return components


def find_cycle(graph: Mapping[str, Mapping[str, int]], component: list[str]) -> list[str]:
    """One concrete cycle through the component's first module: ``[a, b, ..., a]``."""
    members = set(component)
    start = component[0]
    paths = {start: [start]}
    queue = [start]
    while queue:  # breadth first: the shortest way back to the start
        node = queue.pop(0)
        for child in sorted(graph[node]):
            if child == start:
                return [*paths[node], start]
            if child in members and child not in paths:
                paths[child] = [*paths[node], child]
                queue.append(child)
    raise AssertionError(f"{component} is not strongly connected")


def describe_cycle(graph: Mapping[str, Mapping[str, int]], cycle: list[str]) -> str:
    """``a (line 12) -> b (line 40) -> a``: each step with the line of its import."""
    steps = [f"{a} (line {graph[a][b]})" for a, b in itertools.pairwise(cycle)]
    return " -> ".join([*steps, cycle[-1]])


def without(graph: Mapping[str, Mapping[str, int]], edges: set[tuple[str, str]]
            ) -> dict[str, dict[str, int]]:
    return {a: {b: line for b, line in out.items() if (a, b) not in edges}
            for a, out in graph.items()}


def test_the_graph_sees_every_kind_of_import(tmp_path: Path) -> None:
    """Function-body, TYPE_CHECKING and relative imports are edges (a cycle hidden in any of
    them is found)."""
    source = tmp_path / "mod.py"
    source.write_text("from typing import TYPE_CHECKING\n"
                      "if TYPE_CHECKING:\n    from comani.sim.env import CoManiEnv\n"
                      "def f():\n    from . import state\n    import comani.tasks.registry\n"
                      "from comani.tasks import get_task\n")
    modules = package_modules()
    found = {i.target for i in module_imports("comani.sim.mod", source, modules)}
    assert {"comani.sim.env", "comani.sim.state", "comani.tasks.registry",
            "comani.tasks"} <= found
    graph = {"a": {"b": 1}, "b": {"c": 2}, "c": {"a": 3}, "d": {"a": 4}}
    (component,) = strongly_connected(graph)
    assert component == ["a", "b", "c"]
    assert describe_cycle(graph, find_cycle(graph, component)) == (
        "a (line 1) -> b (line 2) -> c (line 3) -> a")


def test_no_import_cycles_among_comani_modules() -> None:
    graph = without(import_graph(), set(KNOWN_CYCLE_EDGES))
    cycles = [describe_cycle(graph, find_cycle(graph, c)) for c in strongly_connected(graph)]
    assert not cycles, ("import cycles among comani modules (move the shared part into a "
                        "module both can import, or invert the dependency):\n  "
                        + "\n  ".join(cycles))


def test_known_cycle_edges_are_still_needed() -> None:
    """A tolerated edge that is gone, or no longer closes a cycle, must leave the list."""
    graph = import_graph()
    in_cycle = {(a, b) for component in strongly_connected(graph)
                for a in component for b in graph[a] if b in component}
    stale = [f"{a} -> {b}" for a, b in KNOWN_CYCLE_EDGES if (a, b) not in in_cycle]
    assert not stale, ("remove from KNOWN_CYCLE_EDGES (fixed, so no longer tolerated): "
                       + ", ".join(stale))


def test_the_benchmark_imports_neither_the_method_nor_the_cli() -> None:
    """``comani`` is the benchmark: method packages (``policies``) register into it and the CLI
    (``cli``) drives it, never the other way round."""
    modules = package_modules()
    offending = sorted({f"{path.relative_to(ROOT)}:{found.line} imports {found.target}"
                        for name, path in modules.items()
                        for found in module_imports(name, path, modules)
                        if found.target.split(".")[0] in FORBIDDEN_PACKAGES})
    assert not offending, ("comani must not import the method or the CLI (register a policy "
                           "with comani.policy_registry instead):\n  " + "\n  ".join(offending))


# -- the policy registry: the benchmark's, method packages register into it -------------------

PLUGIN_CHECK = """
import sys
from comani.policy_registry import (config_presets, default_checkpoint, make_policy, policy_names,
                                    trainer_names)
names, trainers = policy_names(), trainer_names()
listed_without_import = "my_plugin" not in sys.modules
policy = make_policy("my_policy", checkpoint=None, variant="v")
print(listed_without_import, "my_policy" in names, "my_policy" in trainers,
      policy, default_checkpoint("my_policy", "v", suite="mod"),
      ",".join(config_presets("my_policy")))
"""


def test_a_plugin_registers_through_entry_points(tmp_path: Path) -> None:
    """An installed distribution's ``comani.policies`` entry points make its policy a name
    in every process (a worker builds it from the name alone); listing does not import it."""
    import subprocess
    import sys

    (tmp_path / "my_plugin.py").write_text(
        "def make_policy(checkpoint=None, variant=None):\n    return f'built-{variant}'\n"
        "def train(*args, **kwargs):\n    return None\n"
        "def default_checkpoint(variant=None, **kwargs):\n"
        "    return f'{variant}-{kwargs[\"suite\"]}.pt'\n"
        "PRESETS = {'tiny': 1, 'small': 2}\n")
    info = tmp_path / "my_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: my-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[comani.policies]\nmy_policy = my_plugin:make_policy\n\n"
        "[comani.trainers]\nmy_policy = my_plugin:train\n\n"
        "[comani.default_checkpoints]\nmy_policy = my_plugin:default_checkpoint\n\n"
        "[comani.configs]\nmy_policy = my_plugin:PRESETS\n")
    done = subprocess.run([sys.executable, "-c", PLUGIN_CHECK], capture_output=True, text=True,
                          cwd=ROOT, env={"PYTHONPATH": f"{tmp_path}:{ROOT}"}, timeout=120)
    assert done.stdout.split() == ["True", "True", "True", "built-v", "v-mod.pt",
                                  "tiny,small"], done.stderr


def test_policies_registry_is_the_benchmarks_registry() -> None:
    """User code importing ``policies.registry`` gets the very same tables and functions."""
    import comani.policy_registry as owner
    import policies.registry as old

    assert old.POLICIES is owner.POLICIES and old.TRAINERS is owner.TRAINERS
    assert old.make_policy is owner.make_policy and old.register_policy is owner.register_policy
    assert old.UnknownPolicyError is owner.UnknownPolicyError
