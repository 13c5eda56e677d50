"""deploy/install.sh: the Python it runs (``.venv/bin/python -c "..."``) names what the
package has, so moving a function breaks this test, not a fresh install. The lines are
compiled and every name they import is looked up; nothing is run (the warm-up compiles the
stereo kernels)."""

from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

INSTALL = Path(__file__).resolve().parents[2] / "deploy" / "install.sh"
PYTHON_C = re.compile(r'python -c "([^"]+)"')


def test_the_python_lines_of_install_sh_import_what_exists() -> None:
    snippets = PYTHON_C.findall(INSTALL.read_text(encoding="utf-8"))
    assert snippets, "install.sh runs no python -c line (the kernels' warm-up)"
    looked_up = []
    for code in snippets:
        for node in ast.walk(ast.parse(code)):
            if isinstance(node, ast.ImportFrom) and node.module:
                module = importlib.import_module(node.module)
                for alias in node.names:
                    assert hasattr(module, alias.name), f"{node.module} has no {alias.name}"
                    looked_up.append(f"{node.module}.{alias.name}")
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    importlib.import_module(alias.name)
                    looked_up.append(alias.name)
    assert "capture_client.stereo.warm_up.warm_up" in looked_up, looked_up
