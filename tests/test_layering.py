"""The layering rule, enforced on the source: every import, including function-local and
``TYPE_CHECKING`` ones, read from the AST.

- ``capture_client`` (the camera side) and ``render_server`` (the render side) never import
  each other: they meet only through contracts in ``common`` (wire format, recordings,
  geometry) and through processes.
- ``common`` imports neither side, except its composition package ``common/app/`` (the
  CLI, the demo, launchers, keys, and the benches that drive both sides).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SIDES = ("capture_client", "render_server")


def imported_packages(source: str, module: str) -> set[str]:
    """Top-level package names a module's source imports (absolute and relative)."""
    tree = ast.parse(source)
    out: set[str] = set()
    pkg_parts = module.split(".")[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg_parts[:len(pkg_parts) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            if name:
                out.add(name.split(".")[0])
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", None) == \
                "import_module" and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            out.add(node.args[0].value.split(".")[0])
    return out


def violations(root: Path) -> list[str]:
    """Every import that breaks the rule, as 'path: imports package'."""
    bad = []
    for top in ("common", *SIDES):
        for path in sorted((root / top).rglob("*.py")):
            rel = path.relative_to(root)
            module = ".".join(rel.with_suffix("").parts)
            imports = imported_packages(path.read_text(encoding="utf-8"), module)
            if top in SIDES:
                forbidden = {s for s in SIDES if s != top}
            elif rel.parts[:2] == ("common", "app"):
                forbidden = set()
            else:
                forbidden = set(SIDES)
            bad += [f"{rel}: imports {name}" for name in sorted(imports & forbidden)]
    return bad


def test_sides_and_common_keep_their_layers() -> None:
    assert violations(ROOT) == []


@pytest.mark.parametrize("where,line", [
    ("render_server/planted.py", "from capture_client.pipeline import PairProcessor\n"),
    ("capture_client/planted.py", "def f():\n    import render_server.main\n"),
    ("common/planted.py", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                          "    from capture_client import sync\n"),
    ("common/planted.py", "import importlib\nm = importlib.import_module('render_server')\n"),
])
def test_a_planted_import_fails(tmp_path: Path, where: str, line: str) -> None:
    for top in ("common", *SIDES):
        (tmp_path / top).mkdir()
    (tmp_path / "common" / "app").mkdir()
    (tmp_path / "common" / "app" / "cli.py").write_text("import capture_client\n"
                                                         "import render_server\n")
    (tmp_path / where).write_text(line)
    found = violations(tmp_path)
    assert len(found) == 1 and found[0].startswith(f"{where}: imports "), found
