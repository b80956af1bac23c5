"""The house's structure: what a lower module may pull in, no import cycle, no module that
grew past a size without saying why.

The import graph is read from the source with :mod:`ast`, every ``import`` and ``from
... import`` counted wherever it stands: at the top, inside a function (a lazy import) or
under ``if TYPE_CHECKING:``. A lazy import that closes a circle is still a circle: it
only hides it from the interpreter.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "server"
MAX_LINES = 600
WHY_ONE_MODULE = "Why one module:"


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imports_of(path: Path, name: str, known: set[str]) -> set[str]:
    """The modules of ``known`` that the module ``name`` at ``path`` imports."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                stem = ".".join([*base, node.module] if node.module else base)
            else:
                stem = node.module or ""
            # `from a import b`: b is the submodule a.b if there is one, else a name in a
            targets = [f"{stem}.{alias.name}" for alias in node.names] + [stem]
        else:
            continue
        for target in targets:
            while target and target not in known:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def import_graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {name: imports_of(path, name, known) for name, path in mods.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), or of one
    module that imports itself."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0

    def visit(v: str) -> None:
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1 or v in graph.get(v, ()):
                found.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycle_inside_server() -> None:
    found = cycles(import_graph())
    assert found == [], "import cycles (lazy and TYPE_CHECKING imports count):\n" + "\n".join(
        " -> ".join(c) for c in found
    )


def test_the_cycle_finder_finds_a_lazy_cycle() -> None:
    """The check above would pass on a graph it cannot read: here it must find one."""
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"}}
    assert cycles(graph) == [["a", "b", "c"], ["e"]]
    lazy = "def f():\n    from server.runtime import Runtime\n"
    path = ROOT / "tests" / "_lazy_probe.py"
    try:
        path.write_text(lazy)
        known = {"server.runtime", "tests._lazy_probe"}
        assert imports_of(path, "tests._lazy_probe", known) == {"server.runtime"}
    finally:
        path.unlink()


def test_the_lower_modules_import_alone() -> None:
    """The database, the keypress writer and the claim watch load without the app: no
    runtime (the composition root), no admin, no web framework."""
    probe = (
        "import json, sys\n"
        "import server.db, server.study.writer, server.study.claims\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    loaded = set(json.loads(out))
    assert "server.study.writer" in loaded
    for forbidden in ("server.runtime", "server.admin", "fastapi", "starlette"):
        pulled = sorted(m for m in loaded if m == forbidden or m.startswith(forbidden + "."))
        assert not pulled, f"importing db, writer and claims pulled in {pulled}"


def test_the_composition_root_is_imported_only_from_the_top() -> None:
    """Only the app, the CLI and the routes' dependencies may import server.runtime."""
    graph = import_graph()
    importers = sorted(name for name, deps in graph.items() if "server.runtime" in deps)
    allowed = {"server.app", "server.cli", "server.deps", "server.study.ws", "server.training.cli"}
    assert set(importers) <= allowed, importers


def test_a_long_module_says_why_it_is_one() -> None:
    too_long = []
    for name, path in modules().items():
        lines = path.read_text().count("\n")
        if lines <= MAX_LINES:
            continue
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        if WHY_ONE_MODULE not in doc:
            too_long.append(f"{name} ({lines} lines)")
    assert not too_long, (
        f"over {MAX_LINES} lines without a '{WHY_ONE_MODULE}' sentence in the module "
        "docstring: " + ", ".join(too_long)
    )
