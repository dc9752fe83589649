"""The layers of docs/architecture.md, checked on the source: no import crosses a layer the wrong way, and
no two modules import each other, directly or round a longer loop.

Imports inside functions count as much as those at the top: a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("craterhaul", "fsw", "sim_hil", "ground")


def layer_of(module: str) -> str:
    """The layer a module belongs to: kernel, one of the three roles, or the application."""
    if module == "craterhaul.app" or module.startswith("craterhaul.app."):
        return "app"
    return {"craterhaul": "kernel"}.get(module.split(".")[0], module.split(".")[0])


# Which layers each layer may import (itself always).
ALLOWED = {
    "kernel": {"kernel"},
    "fsw": {"kernel", "fsw"},
    "sim_hil": {"kernel", "sim_hil"},
    "ground": {"kernel", "ground"},
    "app": {"kernel", "fsw", "sim_hil", "ground", "app"},
}


def module_files() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in (REPO / package).rglob("*.py"):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def imports_of(path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules a file imports, resolving `from package import submodule` to the submodule."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [f"{node.module}.{alias.name}" if f"{node.module}.{alias.name}" in modules else node.module
                     for alias in node.names]
        else:
            continue
        for name in names:
            # `import a.b.c` names a module; keep the longest prefix that is one of ours.
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name:
                found.add(name)
    return found


@functools.cache  # parsed once a worker for the three tests that read it (none changes it)
def import_graph() -> dict[str, set[str]]:
    modules = module_files()
    graph = {}
    for module, path in modules.items():
        # Importing a.b.c runs a/__init__ and a/b/__init__ first; that is Python's doing, not a dependency.
        graph[module] = {m for m in imports_of(path, modules) if m != module}
    return graph


def test_every_import_stays_within_the_layers_it_may_use():
    crossings = [f"{module} imports {target}" for module, targets in import_graph().items() for target in targets
                 if layer_of(target) not in ALLOWED[layer_of(module)]]
    assert crossings == []


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's algorithm: every loop of imports, as the set of modules on it."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    loops: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in graph.get(node, ()):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                loops.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return loops


def test_no_module_imports_itself_round_a_loop():
    assert strongly_connected(import_graph()) == []


def package_of(module: str) -> str:
    """A module's package: its parent, or itself for a package's own __init__."""
    return module if (REPO / module.replace(".", "/")).is_dir() else module.rpartition(".")[0]


def test_no_loop_between_packages_or_subpackages():
    """A subpackage and its parent count as two packages: `craterhaul.mavlink` may use `craterhaul`, or the
    other way round, not both."""
    packages: dict[str, set[str]] = {}
    for module, targets in import_graph().items():
        for target in targets:
            if package_of(target) != package_of(module):
                packages.setdefault(package_of(module), set()).add(package_of(target))
    assert strongly_connected(packages) == []


@pytest.mark.parametrize("bad, why", [({"craterhaul.profile": {"fsw.hop"}}, "kernel imports a role"),
                                      ({"fsw.hop": {"sim_hil.plant"}}, "one role imports another"),
                                      ({"ground.node": {"craterhaul.app.cli"}}, "a role imports the application")])
def test_the_layer_rule_catches_a_crossing(bad, why):
    module, targets = next(iter(bad.items()))
    assert any(layer_of(t) not in ALLOWED[layer_of(module)] for t in targets), why


def test_the_loop_finder_finds_a_loop():
    assert strongly_connected({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
