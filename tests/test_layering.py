"""The package's layering: no import cycle among ergoplan's modules, module-level or inside functions.

The import graph is read from the source (ast), so a lazy import inside a function counts too: a cycle
hidden that way still means two modules that need each other. Importing a.b.c also runs the package
a.b's ``__init__``; with those edges added (for the imports that run: not those under
``if TYPE_CHECKING:``) there is no cycle either."""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "ergoplan"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(tree: ast.AST, runtime: bool):
    """The Import/ImportFrom nodes of ``tree``; with ``runtime``, not those under ``if TYPE_CHECKING:``."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        if runtime and isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in node.orelse:
                yield from _imports(ast.Module(body=[child], type_ignores=[]), runtime)
            continue
        yield from _imports(node, runtime)


def import_graph(runtime: bool = False) -> dict[str, set[str]]:
    """Module → the ergoplan modules it imports. ``runtime``: only the imports that run, each also an
    edge to every package the imported module lies in (its ``__init__`` runs first), bar the module's
    own packages (already running) and the root (its exports load on attribute access)."""
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in _imports(ast.parse(path.read_text(), str(path)), runtime):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            targets = [t for t in targets if t in modules and t != name]
            if runtime:
                parts = [t.split(".") for t in targets]
                targets += [".".join(p[:i]) for p in parts for i in range(2, len(p))]
                targets = [t for t in targets if t != name and not name.startswith(t + ".")]
            graph[name] |= set(targets)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state and (found := visit(n)):
                return found
        state[m] = 2
        stack.pop()
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_the_checker_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_the_graph_sees_relative_and_lazy_imports():
    graph = import_graph()
    assert "ergoplan.density.ledger" in graph["ergoplan.density"]      # from .ledger import …
    assert "ergoplan.schedule.greedy" in graph["ergoplan.sim.loop"]    # imported inside make_schedule


def test_no_import_cycle():
    assert find_cycle(import_graph()) is None


def test_the_runtime_graph_runs_the_packages_and_skips_type_only_imports():
    graph = import_graph(runtime=True)
    assert "ergoplan.density" in graph["ergoplan.motion.paper"]    # from ..density.kernels …: runs ergoplan/density
    assert "ergoplan.sim.visits" in import_graph()["ergoplan.trace"]   # under TYPE_CHECKING: counted …
    assert "ergoplan.sim" not in graph["ergoplan.trace"]               # … but it never runs


def test_no_import_cycle_through_the_packages_either():
    # schedule.greedy took FOREVER from sim.visits, which ran ergoplan/sim and its loop, which imports
    # the schedules: it ran only because the loop's import of them waits inside a function
    assert find_cycle(import_graph(runtime=True)) is None


def test_every_top_level_module_imports_first_in_a_fresh_process():
    # the package's exports load lazily, so a module is often the first of ergoplan a process imports;
    # ergoplan.trace did not import so (its ..sim.visits ran ergoplan/sim, whose loop imports trace)
    import subprocess
    import sys

    names = sorted(module_name(p) for p in PACKAGE.glob("*.py") if p.stem not in ("__init__", "__main__"))
    names += sorted(module_name(p / "__init__.py") for p in PACKAGE.iterdir() if (p / "__init__.py").exists())
    procs = {n: subprocess.Popen([sys.executable, "-c", f"import {n}"], stderr=subprocess.PIPE, text=True)
             for n in names}
    failed = {n: p.communicate(timeout=300)[1].strip().splitlines()[-1:] for n, p in procs.items()}
    assert {n: e for n, e in failed.items() if procs[n].returncode} == {}
