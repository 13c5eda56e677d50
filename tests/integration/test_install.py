"""`pip install .` into a fresh virtualenv: the package carries its scenes and shaders.

The fresh venv sees nothing of its base interpreter's packages (``system_site_packages``
off: a pyenv ``python3`` has none, Debian's has its own), and the test needs no network.
Its dependencies come from the environment running the tests: a ``.pth`` file in the new
venv appends that environment's site directories to ``sys.path``, after the venv's own
``site-packages``, so the package pip builds and installs there (from a copy of the source
tree, as a user's ``pip install .`` does, without build isolation and without an index;
the copy keeps ``build/`` out of the checkout) is the one that is imported. The
dependencies ``pyproject.toml`` declares are then checked as resolved in the new venv:
each one installed, in a version its specifier allows. The build requirements
(``[build-system] requires``) come from the running environment as well;
``deploy/install.sh`` puts them there.
"""

from __future__ import annotations

import shutil
import site
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.slow


def _running_site_dirs() -> list[str]:
    """The site directories of the interpreter running the tests (its venv's site-packages,
    and the system's too where that venv was made with --system-site-packages)."""
    dirs = [*site.getsitepackages(), sysconfig.get_paths()["purelib"],
            sysconfig.get_paths()["platlib"]]
    dirs += [p for p in sys.path if Path(p).name in ("site-packages", "dist-packages")]
    out: list[str] = []
    for d in dirs:
        if Path(d).is_dir() and d not in out and Path(d).resolve() != REPO:
            out.append(d)
    return out


def _new_site_packages(py: Path) -> Path:
    done = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()"
                           "['purelib'])"], capture_output=True, text=True, timeout=60,
                          check=True)
    return Path(done.stdout.strip())


CHECK_REQUIREMENTS = """
import importlib.metadata as md, sys, tomllib
try:
    from packaging.requirements import Requirement
except ImportError:                  # pip carries a copy
    from pip._vendor.packaging.requirements import Requirement
if sys.argv[1] == "build":
    with open(sys.argv[2], "rb") as f:
        wanted = tomllib.load(f)["build-system"]["requires"]
else:
    dist = md.distribution("relief")
    print("relief at", dist.locate_file(""))
    wanted = dist.requires or []
bad = []
for text in wanted:
    req = Requirement(text)
    if req.marker is not None and not req.marker.evaluate({"extra": ""}):
        continue                     # an extra ([dev]) or another platform's dependency
    try:
        have = md.version(req.name)
    except md.PackageNotFoundError:
        bad.append(f"{req} is not installed")
        continue
    if not req.specifier.contains(have, prereleases=True):
        bad.append(f"{req} but {have} is installed")
print("\\n".join(bad) or "requirements resolved")
sys.exit(1 if bad else 0)
"""


def test_pip_install_into_fresh_venv_runs_the_cli(tmp_path: Path) -> None:
    env_dir = tmp_path / "venv"
    # nothing from the base interpreter's site; pip itself comes from the running env
    venv.EnvBuilder(system_site_packages=False, with_pip=False, symlinks=True).create(env_dir)
    py = env_dir / "bin" / "python"
    bare = subprocess.run([str(py), "-c", "import cv2"], capture_output=True, text=True,
                          timeout=60, cwd=tmp_path)
    assert bare.returncode != 0, "the fresh venv must not see any base interpreter package"
    own = _new_site_packages(py)
    (own / "_running_env.pth").write_text("\n".join(_running_site_dirs()) + "\n")
    env = {"PATH": f"{env_dir / 'bin'}:/usr/bin:/bin", "HOME": str(tmp_path),
           "PIP_NO_INDEX": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1",
           "PIP_NO_CACHE_DIR": "1", "PIP_CONFIG_FILE": "/dev/null"}
    tools = subprocess.run([str(py), "-c", CHECK_REQUIREMENTS, "build",
                            str(REPO / "pyproject.toml")], capture_output=True, text=True,
                           timeout=60, cwd=tmp_path, env=env)
    assert tools.returncode == 0, ("the running environment lacks the build requirements "
                                   "(run deploy/install.sh again): " + tools.stdout + tools.stderr)
    src = tmp_path / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", ".*_cache", "out",
        "bench_out"))
    build = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-index",
                            "--no-build-isolation", "--no-deps", str(src)],
                           capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert build.returncode == 0, build.stdout + build.stderr
    deps = subprocess.run([str(py), "-c", CHECK_REQUIREMENTS, "runtime"], capture_output=True,
                          text=True, timeout=60, cwd=tmp_path, env=env)
    assert deps.returncode == 0, deps.stdout + deps.stderr
    assert f"relief at {own}" in deps.stdout, deps.stdout
    relief = env_dir / "bin" / "relief"
    helped = subprocess.run([str(relief), "--help"], capture_output=True, text=True,
                            timeout=60, cwd=tmp_path, env=env)
    assert helped.returncode == 0, helped.stdout + helped.stderr
    for command in ("client", "server", "replay", "demo", "record", "calibrate", "depth",
                    "synth", "bench"):
        assert command in helped.stdout
    # run from outside the checkout: the installed copy must find its default scene
    out = tmp_path / "synth"
    done = subprocess.run([str(relief), "synth", "--frames", "1", "--size", "96x96",
                           "--pairs", "front", "--out", str(out)], capture_output=True,
                          text=True, timeout=120, cwd=tmp_path, env=env)
    assert done.returncode == 0, done.stdout + done.stderr
    assert (out / "front" / "0000_left.png").exists()
    where = subprocess.run([str(py), "-c", "import common, render_server.render as r, "
                            "importlib.resources as ir; print(common.__file__); "
                            "print(ir.files(r).joinpath('relief.frag').is_file())"],
                           capture_output=True, text=True, timeout=60, cwd=tmp_path, env=env)
    assert str(own) in where.stdout and "True" in where.stdout, where.stdout + where.stderr
