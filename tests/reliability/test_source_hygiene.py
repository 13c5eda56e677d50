"""Source-tree checks: no pickle anywhere, no shell strings, no paths taken from the network.

These read the code with ``ast`` (not regexes on text), so a comment or a docstring that
mentions pickle does not trip them and an aliased import does.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from common.errors import WireError
from common.protocol import wire

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("common", "capture_client", "render_server")
#: modules that deserialise untrusted bytes (the wire, recordings) or handle them on receipt
UNTRUSTED = ("common/protocol/wire.py", "common/protocol/codecs.py", "common/protocol/recording.py",
             "render_server/ingest.py", "common/netsim/proxy.py")
BANNED_MODULES = {"pickle", "cPickle", "_pickle", "shelve", "dill", "cloudpickle", "marshal",
                  "jsonpickle"}


def _sources(dirs: tuple[str, ...] = (*PACKAGES, "tests", "deploy")) -> list[Path]:
    files = [p for d in dirs for p in (ROOT / d).rglob("*.py")]
    assert len(files) > 50, "source tree not found"
    return files


def _tree(path: Path) -> ast.AST:
    return ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


def _call_name(node: ast.Call) -> str:
    f = node.func
    parts = []
    while isinstance(f, ast.Attribute):
        parts.append(f.attr)
        f = f.value
    if isinstance(f, ast.Name):
        parts.append(f.id)
    return ".".join(reversed(parts))


def test_no_pickle_imports_anywhere() -> None:
    found = []
    for path in _sources():
        for node in ast.walk(_tree(path)):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            elif isinstance(node, ast.Call) and _call_name(node) in ("__import__",
                                                                    "importlib.import_module"):
                names = [a.value for a in node.args if isinstance(a, ast.Constant)
                         and isinstance(a.value, str)]
            found += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names
                      if n.split(".")[0] in BANNED_MODULES]
    assert not found, found


def test_numpy_loads_never_allow_pickle() -> None:
    bad = []
    for path in _sources():
        for node in ast.walk(_tree(path)):
            if isinstance(node, ast.Call) and _call_name(node).endswith(("np.load",
                                                                         "numpy.load")):
                kw = {k.arg: k.value for k in node.keywords}
                v = kw.get("allow_pickle")   # numpy's default is False
                if v is not None and not (isinstance(v, ast.Constant) and v.value is False):
                    bad.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not bad, f"np.load with allow_pickle: {bad}"


def test_no_shell_strings() -> None:
    bad = []
    for path in _sources():
        for node in ast.walk(_tree(path)):
            if not isinstance(node, ast.Call):
                continue
            name = _call_name(node)
            if name in ("os.system", "os.popen", "subprocess.getoutput",
                        "subprocess.getstatusoutput", "os.execl", "os.spawnl"):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno} {name}")
            for kw in node.keywords:
                if kw.arg == "shell" and not (isinstance(kw.value, ast.Constant)
                                              and kw.value.value is False):
                    bad.append(f"{path.relative_to(ROOT)}:{node.lineno} shell=")
            if name.split(".")[-1] in ("Popen", "run", "call", "check_call", "check_output") \
                    and name.startswith(("subprocess", "sp.")) and node.args \
                    and isinstance(node.args[0], ast.Constant | ast.JoinedStr | ast.BinOp):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno} command given as a string")
    assert not bad, bad


def test_untrusted_modules_never_touch_the_filesystem_with_message_data() -> None:
    """wire / codecs / ingest / proxy open no files at all; recording opens only the path
    its caller (the CLI) gives it — never one read from a message."""
    for rel in UNTRUSTED:
        path = ROOT / rel
        if not path.exists():
            continue
        calls = {_call_name(n) for n in ast.walk(_tree(path)) if isinstance(n, ast.Call)}
        # paths from the command line (args.*) are the operator's, not the network's
        fs_calls = ("open", "Path", "unlink", "remove", "rmtree", "mkdir", "write_text",
                    "write_bytes", "read_text")
        fs = {c for c in calls if not c.startswith("args.") and c.split(".")[-1] in fs_calls}
        if rel == "common/protocol/recording.py":
            assert fs <= {"os.open", "open", "Path"}, fs
        else:
            assert not fs, f"{rel} calls {fs}"


@pytest.mark.parametrize("pair", ["../../etc/passwd", "/tmp/x", "front/../../x", "FRONT", ""])
def test_pair_names_from_the_network_are_only_box_faces(pair: str) -> None:
    hello = wire.ClientHello(pair="front", client_id="c", calibration_id="k", width=8,
                             height=8, fps=25.0)
    import msgpack
    head = msgpack.unpackb(hello.serialize()[0])
    head["pair"] = pair
    with pytest.raises(WireError, match="pair"):
        wire.parse([msgpack.packb(head)])
