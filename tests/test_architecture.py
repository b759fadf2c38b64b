"""The import structure of fedcharge (docs/architecture.md): no import cycle, the layering rules,
and every function-local import carrying its reason."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = SRC / "fedcharge"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(path: Path, *, local: bool) -> list[tuple[str, ast.stmt]]:
    """(imported module, statement) of the module-level (``local=False``) or the function-local
    (``local=True``) imports of a file; ``from pkg import name`` counts pkg.name where it is a module."""
    tree = ast.parse(path.read_text())
    out: list[tuple[str, ast.stmt]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inside = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, (ast.Import, ast.ImportFrom)) and inside == local:
                if isinstance(child, ast.Import):
                    out.extend((a.name, child) for a in child.names)
                elif child.module and child.level == 0:
                    out.append((child.module, child))
                    out.extend((f"{child.module}.{a.name}", child) for a in child.names
                               if f"{child.module}.{a.name}" in MODULES)
            if isinstance(child, ast.If) and isinstance(child.test, ast.Name) and child.test.id == "TYPE_CHECKING":
                continue  # typing-only imports never run
            visit(child, inside)

    visit(tree, False)
    return out


def _graph(local: bool = True) -> dict[str, set[str]]:
    """Who imports whom: every import statement of a module, at its top and inside its functions
    (``local=False``: the top only)."""
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for mod, path in MODULES.items():
        for target, _ in _imports(path, local=False) + (_imports(path, local=True) if local else []):
            if target in MODULES and target != mod:
                graph[mod].add(target)
                # importing a.b.c runs the package a.b first (unless the importer lives inside it)
                parent = target.rpartition(".")[0]
                while parent and not mod.startswith(parent + ".") and parent != mod:
                    graph[mod].add(parent)
                    parent = parent.rpartition(".")[0]
    return graph


@pytest.mark.parametrize("local", [False, True], ids=["module-level", "with-function-local"])
def test_the_import_graph_has_no_cycle(local):
    """No cycle among the modules, counting the imports at a module's top and (``local``) those inside
    its functions: a function-local import defers a heavy library, it does not hide a cycle."""
    graph = _graph(local)
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                return stack[stack.index(t):] + [t]
            if t not in state and (cycle := dfs(t)):
                return cycle
        state[m] = 2
        stack.pop()
        return None

    assert len(graph) > 40  # the whole package was read
    for m in sorted(graph):
        if m not in state:
            cycle = dfs(m)
            assert cycle is None, "import cycle: " + " -> ".join(cycle)


def _all_imports(mod: str) -> set[str]:
    path = MODULES[mod]
    return {t for t, _ in _imports(path, local=False) + _imports(path, local=True)}


@pytest.mark.parametrize("prefix", ["fedcharge.mdp", "fedcharge.config", "fedcharge.session", "fedcharge.env",
                                    "fedcharge.planning",
                                    "fedcharge.learner", "fedcharge.evaluation", "fedcharge.prices", "fedcharge.users",
                                    "fedcharge.serve"])
def test_the_algorithm_never_imports_flower(prefix):
    for mod in MODULES:
        if mod == prefix or mod.startswith(prefix + "."):
            flower = sorted(t for t in _all_imports(mod) if t == "flwr" or t.startswith("flwr."))
            assert not flower, f"{mod} imports {flower}"


def test_layering_rules():
    def fedcharge_imports(mod: str) -> set[str]:
        return {t for t in _all_imports(mod) if t.startswith("fedcharge")}

    assert fedcharge_imports("fedcharge.config") == set()
    assert fedcharge_imports("fedcharge.mdp") == {"fedcharge.config"}
    for mod in MODULES:
        if mod.startswith("fedcharge.evaluation"):
            assert not any(t.startswith("fedcharge.federation") for t in fedcharge_imports(mod)), mod
        if mod.startswith("fedcharge.planning"):  # below the env and the learner: a client's training plans too
            assert fedcharge_imports(mod) <= {"fedcharge.config", "fedcharge.mdp", "fedcharge.session"} | {
                t for t in fedcharge_imports(mod) if t.startswith(("fedcharge.prices", "fedcharge.planning"))}, mod
        if mod == "fedcharge.users" or mod.startswith("fedcharge.prices"):
            assert not any(t.startswith(("fedcharge.env", "fedcharge.learner", "fedcharge.evaluation",
                                         "fedcharge.planning")) for t in fedcharge_imports(mod)), mod
        if mod.startswith(("fedcharge.rundir", "fedcharge.agent_setup", "fedcharge.fleet")):
            assert not any(t == "flwr" or t.startswith(("flwr.", "fedcharge.federation", "fedcharge.launch",
                                                        "fedcharge.evaluation", "fedcharge.cli"))
                           for t in _all_imports(mod)), mod
        if mod.startswith("fedcharge.federation"):
            assert not any(t.startswith(("fedcharge.launch", "fedcharge.cli", "fedcharge.evaluation"))
                           for t in fedcharge_imports(mod)), mod
        if mod.startswith("fedcharge.launch"):
            assert not any(t.startswith("fedcharge.cli") for t in fedcharge_imports(mod)), mod
        if mod.startswith("fedcharge.serve"):  # the CSMS runs the algorithm's controllers, never Flower
            assert not any(t == "flwr" or t.startswith(("flwr.", "fedcharge.federation", "fedcharge.launch",
                                                        "fedcharge.cli")) for t in _all_imports(mod)), mod


def test_no_module_imports_another_modules_private_name():
    """``from fedcharge.a import _b`` would couple two modules through a name that is not the other's API."""
    found = []
    for mod, path in MODULES.items():
        for _, stmt in _imports(path, local=False) + _imports(path, local=True):
            if isinstance(stmt, ast.ImportFrom) and (stmt.module or "").startswith("fedcharge"):
                found += [f"{mod}:{stmt.lineno}: {stmt.module}.{a.name}" for a in stmt.names
                          if a.name.startswith("_") and a.name != "__version__"]
    assert not found, "private names imported across modules:\n" + "\n".join(sorted(set(found)))


def test_the_package_finds_nothing_by_path_arithmetic_on_its_own_file():
    """The installed package's files are found through the package (importlib.resources or the package's
    own folder), never by walking up from ``__file__`` to a source checkout."""
    offenders = [f"{mod}: {line.strip()}" for mod, path in MODULES.items()
                 for line in path.read_text().splitlines() if "__file__" in line and "parents[" in line]
    assert not offenders, "\n".join(offenders)


def test_every_function_local_import_says_why():
    """A function-local import is there to keep start-up fast (jax, flwr, ...): a comment on the line
    before it (or on its own line) says so."""
    missing = []
    for mod, path in MODULES.items():
        lines = path.read_text().splitlines()
        seen = set()
        for _, stmt in _imports(path, local=True):
            if stmt.lineno in seen:
                continue
            seen.add(stmt.lineno)
            here = lines[stmt.lineno - 1]
            i = stmt.lineno - 2  # the reason may head a block of consecutive imports
            while i >= 0 and lines[i].strip().startswith(("from ", "import ")):
                i -= 1
            if "#" not in here and not (i >= 0 and lines[i].strip().startswith("#")):
                missing.append(f"{mod}:{stmt.lineno}: {here.strip()}")
    assert not missing, "function-local imports without a reason:\n" + "\n".join(missing)
