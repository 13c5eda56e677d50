"""The layering rule, enforced on the source: every import, read from the AST, in every
spelling the code uses. An import statement anywhere (module level, function-local,
``TYPE_CHECKING``), a call of an importer (``importlib.import_module`` however it was
imported or aliased, ``__import__``, ``importlib.resources.files`` ...) with the module
names its argument can take, and every project module named in a module-level table (the
CLI's subcommands, the benches, the source backends, the export formats: names stored to be
imported later).

- ``capture_client`` (the camera side) and ``render_server`` (the render side) never import
  each other, nor ``common.app``: they meet only through contracts in ``common`` (wire
  format, recordings, geometry) and through processes (``python -m ...`` is not an import).
- ``common`` imports neither side, except its composition package ``common/app/`` (the
  CLI, the demo, launchers, keys, and the benches that drive both sides).
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SIDES = ("capture_client", "render_server")
PROJECT = ("common", *SIDES)
APP = "common.app"
#: a dotted module name of this project ("common", "capture_client.sources.v4l2", ...)
PROJECT_MODULE = re.compile(rf"^(?:{'|'.join(PROJECT)})(?:\.[A-Za-z_]\w*)*$")
DOTTED = re.compile(r"^[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*$")
#: calls that import the module named by their first argument (qualified names)
IMPORTERS = frozenset({
    "importlib.import_module", "importlib.__import__", "__import__", "builtins.__import__",
    "importlib.util.find_spec", "importlib.resources.files", "pkgutil.resolve_name",
    "runpy.run_module",
})


def _bindings(tree: ast.Module) -> dict[str, str]:
    """Local name -> qualified name, for every name an import binds (``import importlib as
    il``: il -> importlib; ``from importlib import import_module as load``: load ->
    importlib.import_module)."""
    out: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.asname:
                    out[alias.asname] = alias.name
                else:
                    head = alias.name.split(".")[0]
                    out[head] = head
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for alias in node.names:
                out[alias.asname or alias.name] = f"{node.module}.{alias.name}"
    return out


def _qualified(func: ast.expr, bindings: dict[str, str]) -> str | None:
    if isinstance(func, ast.Name):
        return bindings.get(func.id, func.id)
    if isinstance(func, ast.Attribute):
        base = _qualified(func.value, bindings)
        return f"{base}.{func.attr}" if base else None
    return None


def _table_strings(node: ast.expr) -> Iterator[str]:
    """Strings inside a literal (nested dicts, lists, tuples, sets), not inside calls; the
    word after ``-m`` in a command line is a process, not an import."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        yield node.value
    elif isinstance(node, ast.Dict):
        for part in (*node.keys, *node.values):
            if part is not None:
                yield from _table_strings(part)
    elif isinstance(node, (ast.List, ast.Tuple, ast.Set)):
        after_m = False
        for elt in node.elts:
            if not after_m:
                yield from _table_strings(elt)
            after_m = isinstance(elt, ast.Constant) and elt.value == "-m"


def _assigned(tree: ast.Module) -> dict[str, list[ast.expr]]:
    """Name -> every value assigned to it anywhere in the module (tuple targets included)."""
    out: dict[str, list[ast.expr]] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign):
            targets, value = node.targets, node.value
        elif isinstance(node, ast.AnnAssign) and node.value is not None:
            targets, value = [node.target], node.value
        else:
            continue
        for target in targets:
            for name in ast.walk(target):
                if isinstance(name, ast.Name):
                    out.setdefault(name.id, []).append(value)
    return out


def _argument_names(arg: ast.expr, assigned: dict[str, list[ast.expr]],
                    seen: set[str]) -> Iterator[str]:
    """The module names an importer's argument can hold: a string, an f-string's or a
    sum's leading text (up to its last dot), or what a variable or table it reads from was
    assigned (``import_module(BENCHES[kind])``, ``name = "..."; import_module(name)``)."""
    if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
        yield arg.value
    elif isinstance(arg, ast.JoinedStr) and arg.values and isinstance(arg.values[0], ast.Constant):
        yield str(arg.values[0].value).rpartition(".")[0] or str(arg.values[0].value)
    elif isinstance(arg, ast.BinOp) and isinstance(arg.op, ast.Add):
        for text in _argument_names(arg.left, assigned, seen):
            yield text.rpartition(".")[0] or text
    elif isinstance(arg, (ast.Subscript, ast.Attribute)):
        yield from _argument_names(arg.value, assigned, seen)
    elif isinstance(arg, ast.Name) and arg.id not in seen:
        seen.add(arg.id)
        for value in assigned.get(arg.id, []):
            direct = list(_argument_names(value, assigned, seen))
            yield from direct or (s for s in _table_strings(value) if DOTTED.match(s))


def imported_modules(source: str, module: str) -> set[tuple[str, str]]:
    """Every (dotted module name, how) a module's source imports or names to be imported:
    how is 'import', 'importer call' or 'table'."""
    tree = ast.parse(source)
    bindings, assigned = _bindings(tree), _assigned(tree)
    out: set[tuple[str, str]] = set()
    pkg_parts = module.split(".")[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update((alias.name, "import") for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg_parts[:len(pkg_parts) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            if name:   # `from common import app` imports common.app
                out.add((name, "import"))
                out.update((f"{name}.{a.name}", "import") for a in node.names if a.name != "*")
        elif isinstance(node, ast.Call) and node.args \
                and _qualified(node.func, bindings) in IMPORTERS:
            out.update((name, "importer call")
                       for name in _argument_names(node.args[0], assigned, set()))
    for node in (*tree.body, *(s for c in tree.body if isinstance(c, ast.ClassDef)
                               for s in c.body)):
        value = node.value if isinstance(node, (ast.Assign, ast.AnnAssign)) else None
        if value is not None:
            out.update((s, "table") for s in _table_strings(value) if PROJECT_MODULE.match(s))
    return out


def forbidden_for(rel: Path) -> tuple[str, ...]:
    """Packages the module at ``rel`` (relative to the root) may not import."""
    if rel.parts[0] in SIDES:
        return (*(s for s in SIDES if s != rel.parts[0]), APP)
    if rel.parts[:2] == ("common", "app"):
        return ()
    return SIDES


def violations(root: Path) -> list[str]:
    """Every import that breaks the rule, as 'path: imports module (how)'."""
    bad = []
    for top in PROJECT:
        for path in sorted((root / top).rglob("*.py")):
            rel = path.relative_to(root)
            module = ".".join(rel.with_suffix("").parts)
            forbidden = forbidden_for(rel)
            told: list[str] = []   # `from a.b import c` is told as a.b, not also as a.b.c
            for name, how in sorted(imported_modules(path.read_text(encoding="utf-8"), module)):
                if any(name == f or name.startswith(f + ".") for f in forbidden) \
                        and not any(name == t or name.startswith(t + ".") for t in told):
                    told.append(name)
                    bad.append(f"{rel}: imports {name} ({how})")
    return bad


def test_sides_and_common_keep_their_layers() -> None:
    assert violations(ROOT) == []


@pytest.mark.parametrize("where,line", [
    ("render_server/planted.py", "from capture_client.pipeline import PairProcessor\n"),
    ("capture_client/planted.py", "def f():\n    import render_server.main\n"),
    ("common/planted.py", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                          "    from capture_client import sync\n"),
    ("common/planted.py", "import importlib\nm = importlib.import_module('render_server')\n"),
    # importlib.import_module in every spelling, and __import__
    ("render_server/planted.py", "from importlib import import_module\n"
                                 "def f():\n    return import_module('capture_client.sync')\n"),
    ("common/planted.py", "from importlib import import_module as load\n"
                          "def f():\n    return load('render_server.main')\n"),
    ("common/planted.py", "import importlib as il\nm = il.import_module('capture_client')\n"),
    ("capture_client/planted.py", "m = __import__('render_server.trigger')\n"),
    ("common/planted.py", "import builtins\nm = builtins.__import__('render_server')\n"),
    ("render_server/planted.py", "import importlib\n"
                                 "def f(k):\n    return importlib.import_module(f'capture_client."
                                 "sources.{k}')\n"),
    ("common/planted.py", "import importlib\ndef f():\n    name = 'capture_client.main'\n"
                          "    return importlib.import_module(name)\n"),
    # a module-name table, read by importlib elsewhere
    ("capture_client/planted.py", "KINDS: dict[str, tuple[str, str]] = {\n"
                                  "    'view': ('render_server.viewer', 'open_viewer')}\n"),
    ("common/planted.py", "BENCHES = {'render': 'render_server.bench'}\n"),
    ("render_server/planted.py", "class Table:\n    BACKENDS = ['capture_client.sources.file']\n"),
    # a side importing the composition package
    ("render_server/planted.py", "from common.app.cli import main\n"),
    ("capture_client/planted.py", "from common import app\n"),
    ("capture_client/planted.py", "import importlib\n"
                                  "m = importlib.import_module('common.app.keys')\n"),
])
def test_a_planted_import_fails(tmp_path: Path, where: str, line: str) -> None:
    for top in PROJECT:
        (tmp_path / top).mkdir()
    (tmp_path / "common" / "app").mkdir()
    (tmp_path / "common" / "app" / "cli.py").write_text(
        "import capture_client\nimport render_server\n"
        "SUBCOMMANDS = {'client': ('capture_client.main', 'main'),\n"
        "               'server': ('render_server.main', 'main')}\n")
    (tmp_path / where).write_text(line)
    found = violations(tmp_path)
    assert len(found) == 1 and found[0].startswith(f"{where}: imports "), found


@pytest.mark.parametrize("line", [
    "import logging\nlog = logging.getLogger('render_server.main')\n",   # a logger's name
    "import sys\nCMD = [sys.executable, '-m', 'render_server.main', 'server']\n",   # a process
    "from importlib import resources\nSHADERS = resources.files('capture_client.stereo')\n",
    "from common import errors\nfrom common.errors import ConfigError\n",
    "NOTE = 'render_server and capture_client meet through common.wire'\n",
])
def test_what_is_no_import_passes(tmp_path: Path, line: str) -> None:
    for top in PROJECT:
        (tmp_path / top).mkdir()
    (tmp_path / "capture_client" / "planted.py").write_text(line)
    assert violations(tmp_path) == []
