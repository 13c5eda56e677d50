"""`pip install .` into a fresh virtualenv: the package carries its scenes and shaders."""

from __future__ import annotations

import subprocess
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.slow


def test_pip_install_into_fresh_venv_runs_the_cli(tmp_path: Path) -> None:
    env_dir = tmp_path / "venv"
    # dependencies come from this interpreter (no network needed); the package itself is
    # built and installed from the source tree like a user's `pip install .`
    venv.EnvBuilder(system_site_packages=True, with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    build = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps",
                            str(REPO)], capture_output=True, text=True,
                           timeout=300, cwd=tmp_path)
    assert build.returncode == 0, build.stdout + build.stderr
    relief = env_dir / "bin" / "relief"
    helped = subprocess.run([str(relief), "--help"], capture_output=True, text=True,
                            timeout=60, cwd=tmp_path)
    assert helped.returncode == 0
    for command in ("client", "server", "replay", "demo", "record", "calibrate", "depth",
                    "synth", "bench"):
        assert command in helped.stdout
    # run from outside the checkout: the installed copy must find its default scene
    out = tmp_path / "synth"
    done = subprocess.run([str(relief), "synth", "--frames", "1", "--size", "96x96",
                           "--pairs", "front", "--out", str(out)], capture_output=True,
                          text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    assert (out / "front" / "0000_left.png").exists()
    where = subprocess.run([str(py), "-c", "import common, render_server.render as r, "
                            "importlib.resources as ir; print(common.__file__); "
                            "print(ir.files(r).joinpath('relief.frag').is_file())"],
                           capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert str(env_dir) in where.stdout and "True" in where.stdout
