"""No import loops between the project's modules: a module never imports, through any chain,
a module that imports it back. Every import statement that runs counts, at module level or
inside a function (a function-local import is how a loop hides: ``sgm.warm_up`` importing
the matcher, the viewer base importing its own subclasses); ``TYPE_CHECKING`` blocks never
run and do not count. ``from a import b`` is an edge to ``a.b`` where that is a module, else
to ``a``; importing ``a.b`` also runs the package ``a``, which is no edge (every submodule
would loop with its package). Names looked up in tables (``importlib.import_module``) are
late, chosen dispatch and are not followed.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("common", "capture_client", "render_server")

#: loops that are known and not yet broken, each with the edge that closes it
KNOWN: dict[frozenset[str], str] = {}

Edges = dict[str, dict[str, str]]   # module -> {module it imports: 'path:line'}


def project_modules(root: Path) -> dict[str, Path]:
    """Dotted name -> file, packages by their ``__init__.py``."""
    out = {}
    for top in PROJECT:
        for path in (root / top).rglob("*.py"):
            parts = path.relative_to(root).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _runs(node: ast.AST) -> bool:
    """False for an ``if TYPE_CHECKING:`` block."""
    return not (isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test))


def _statements(tree: ast.AST) -> list[ast.Import | ast.ImportFrom]:
    found: list[ast.Import | ast.ImportFrom] = []
    for child in ast.iter_child_nodes(tree):
        if isinstance(child, (ast.Import, ast.ImportFrom)):
            found.append(child)
        elif _runs(child):
            found += _statements(child)
    return found


def import_graph(root: Path) -> Edges:
    modules = project_modules(root)
    graph: Edges = {}
    for name, path in modules.items():
        package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        edges: dict[str, str] = {}
        where = f"{path.relative_to(root)}:"
        for node in _statements(ast.parse(path.read_text(encoding="utf-8"))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                for alias in node.names:
                    target = alias.name
                    while target and target not in modules:
                        target = target.rpartition(".")[0]
                    targets.append(target)
            else:
                base = node.module or ""
                if node.level:
                    base = ".".join(package[:len(package) - (node.level - 1)]
                                    + ([node.module] if node.module else []))
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    targets.append(sub if sub in modules else base)
            for target in targets:
                if target in modules and target != name:
                    edges.setdefault(target, f"{where}{node.lineno}")
        graph[name] = edges
    return graph


def loops(graph: Edges) -> list[frozenset[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[frozenset[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(frozenset(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def one_cycle(graph: Edges, component: frozenset[str]) -> list[str]:
    """A shortest way round the loop from its first module, as 'a -> b (path:line)'."""
    start = min(component)
    paths: dict[str, list[str]] = {start: []}
    queue = [start]
    while queue:
        v = queue.pop(0)
        for w, where in sorted(graph[v].items()):
            if w == start:
                return [*paths[v], f"{v} -> {w} ({where})"]
            if w in component and w not in paths:
                paths[w] = [*paths[v], f"{v} -> {w} ({where})"]
                queue.append(w)
    raise AssertionError(f"no cycle through {start}")


def test_no_import_loop_between_project_modules() -> None:
    graph = import_graph(ROOT)
    found = loops(graph)
    new = [one_cycle(graph, c) for c in found if c not in KNOWN]
    assert not new, "import loop(s):\n" + "\n\n".join("\n".join(c) for c in new)
    gone = [why for c, why in KNOWN.items() if c not in found]
    assert not gone, f"a known loop is broken or changed: take it out of KNOWN ({gone})"


def test_a_planted_loop_fails(tmp_path: Path) -> None:
    (tmp_path / "common" / "pkg").mkdir(parents=True)
    for top in PROJECT[1:]:
        (tmp_path / top).mkdir()
    (tmp_path / "common" / "__init__.py").write_text("")
    (tmp_path / "common" / "pkg" / "__init__.py").write_text("from common.pkg.a import A\n")
    (tmp_path / "common" / "pkg" / "a.py").write_text("from common.pkg import b\nA = 1\n")
    (tmp_path / "common" / "pkg" / "b.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from common.pkg.c import C\n"
        "def warm_up():\n    from .a import A\n")
    (tmp_path / "common" / "pkg" / "c.py").write_text("import common.pkg.a\nC = 1\n")
    graph = import_graph(tmp_path)
    assert graph["common.pkg.a"] == {"common.pkg.b": "common/pkg/a.py:1"}
    assert graph["common.pkg.b"] == {"common.pkg.a": "common/pkg/b.py:5"}   # not c
    assert loops(graph) == [frozenset({"common.pkg.a", "common.pkg.b"})]
    assert one_cycle(graph, loops(graph)[0]) == [
        "common.pkg.a -> common.pkg.b (common/pkg/a.py:1)",
        "common.pkg.b -> common.pkg.a (common/pkg/b.py:5)"]
