"""The layout's import rules (SPEC section 2): every import runs downwards, no cycle between folders.

Each module's imports are read with `ast` (top-level, inside functions, under TYPE_CHECKING, and
`importlib.import_module("...")` with a literal name), so a forbidden import fails here wherever
it is written.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("service", "model_store", "sim_client")

# Folder -> the folders it may import (besides itself). Downwards only: contract at the bottom, the
# occupancy library, the risk core on it, training, the engine, the transports, the CLI on top;
# model_store knows nothing of the service; sim_client shares only the contract and the libraries.
ALLOWED: dict[str, set[str]] = {
    "service": set(),
    "service.contract": set(),
    "model_store": set(),
    "service.occupancy": {"service.contract", "model_store"},
    "service.risk": {"service.contract", "service.occupancy"},
    "service.training": {"service.contract", "service.occupancy", "service.risk", "model_store"},
    "service.engine": {"service.contract", "service.occupancy", "service.risk"},
    "service.api": {"service.contract", "service.occupancy", "service.risk", "service.engine", "model_store"},
    "service.cli": {
        "service.contract",
        "service.occupancy",
        "service.risk",
        "service.training",
        "service.engine",
        "service.api",
        "model_store",
        "sim_client",
        "bench",
    },
    "sim_client": {"service.contract", "service.occupancy", "service.risk"},
}
OURS = (*PACKAGES, "bench", "tests")


def folder_of(module: str) -> str:
    """The layer a module belongs to: its folder under service/, or its top-level package."""
    parts = module.split(".")
    if parts[0] == "service" and len(parts) > 1:
        return f"service.{parts[1]}"
    return parts[0]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(tree: ast.AST, module: str, is_package: bool) -> Iterator[tuple[int, str]]:
    """(line, imported module) for every import in `tree`, ours only."""
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base if is_package else base[:-1]
                base = base[: len(base) - (node.level - 1)]
                names = [".".join([*base, node.module] if node.module else base)]
            elif node.module:
                names = [node.module]
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            names = [node.args[0].value]
        for name in names:
            if name.split(".")[0] in OURS:
                yield node.lineno, name


def violations(module: str, source: str, is_package: bool = False) -> list[str]:
    """The imports of `module` (its source given) that its folder may not make."""
    here = folder_of(module)
    allowed = ALLOWED[here] | {here}
    out = []
    for line, name in imports_of(ast.parse(source), module, is_package):
        target = folder_of(name)
        if target not in allowed:
            out.append(f"{module}:{line} imports {name} ({here} may not import {target})")
    return out


def _modules() -> Iterator[Path]:
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            if "_proto" not in path.parts:  # generated stubs
                yield path


def _folder_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for path in _modules():
        module = module_name(path)
        edges = graph.setdefault(folder_of(module), set())
        for _, name in imports_of(ast.parse(path.read_text()), module, path.name == "__init__.py"):
            if folder_of(name) != folder_of(module) and name.split(".")[0] in PACKAGES:
                edges.add(folder_of(name))
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of `graph` (as a path that returns to its start), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start)):
            return found
    return None


def test_every_folder_is_in_the_rules() -> None:
    assert {folder_of(module_name(p)) for p in _modules()} <= set(ALLOWED)


def test_every_import_runs_downwards() -> None:
    found = []
    for path in _modules():
        found += violations(module_name(path), path.read_text(), path.name == "__init__.py")
    assert not found, "\n".join(found)


def test_no_cycle_between_folders() -> None:
    assert _cycle(_folder_graph()) is None


@pytest.mark.parametrize(
    ("module", "source"),
    [
        ("service.risk.pora", "from service.api.app import create_app"),
        ("service.contract.schemas", "def f():\n    from service.risk.collision_probability import WEIGHTINGS"),
        ("model_store.store", "from service.occupancy.networks import OccupancyNet"),
        ("sim_client.clients", "import service.engine"),
        ("service.occupancy.grid", "import importlib\nimportlib.import_module('service.cli.io')"),
        ("service.training.collisions", "from ..cli import calibrate"),
    ],
)
def test_the_rules_catch_an_upward_import(module: str, source: str) -> None:
    assert violations(module, source)


def test_a_cycle_is_found() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
