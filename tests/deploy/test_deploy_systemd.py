"""deploy/systemd: the unit files parse, run exactly the CLI the lead defines, stay hardened
while reaching the cameras / GPU, and pass ``systemd-analyze verify`` where it exists."""

from __future__ import annotations

import configparser
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
UNITS = DEPLOY / "systemd"
RELIEF = "/opt/relief/.venv/bin/relief"


def _unit(name: str) -> configparser.RawConfigParser:
    # systemd allows repeated keys (DeviceAllow=...): strict=False keeps the last one;
    # _values() reads every occurrence
    parser = configparser.RawConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read_string((UNITS / name).read_text(), source=name)
    return parser


def _values(name: str, key: str) -> list[str]:
    out = []
    for line in (UNITS / name).read_text().splitlines():
        k, sep, v = line.partition("=")
        if sep and k.strip() == key and not line.lstrip().startswith(("#", ";")):
            out.append(v.strip())
    return out


def test_client_unit_runs_the_pair_named_by_the_instance() -> None:
    unit = _unit("relief-client@.service")
    assert {"Unit", "Service", "Install"} <= set(unit.sections())
    argv = shlex.split(unit["Service"]["ExecStart"])
    assert argv == [RELIEF, "client", "--scene", "/etc/relief/scene.toml", "--pair", "%i",
                    "--server", "${RELIEF_SERVER}"]
    # RELIEF_SERVER is required: a missing env file must fail loudly, not start unconfigured
    assert _values("relief-client@.service", "EnvironmentFile") == ["/etc/relief/relief.env"]
    assert "%i" in unit["Unit"]["Description"]
    assert unit["Install"]["WantedBy"] == "multi-user.target"


def test_server_unit_binds_all_interfaces() -> None:
    unit = _unit("relief-server.service")
    argv = shlex.split(unit["Service"]["ExecStart"])
    assert argv == [RELIEF, "server", "--scene", "/etc/relief/scene.toml", "--bind",
                    "tcp://0.0.0.0:5555"]
    assert _values("relief-server.service", "EnvironmentFile") == ["-/etc/relief/relief.env"]


@pytest.mark.parametrize("name, devices", [
    ("relief-client@.service", {"char-video4linux rw", "char-firewire rw", "char-ieee1394 rw",
                                "char-usb_device rw"}),
    ("relief-server.service", {"char-drm rw", "char-usb_device rw"}),
])
def test_units_are_hardened_but_reach_their_devices(name: str, devices: set[str]) -> None:
    svc = _unit(name)["Service"]
    assert svc["User"] == "relief" and svc["Restart"] == "always"
    assert svc["NoNewPrivileges"] == "yes"
    assert svc["ProtectSystem"] == "strict"
    assert svc["CapabilityBoundingSet"] == ""
    # PrivateDevices=yes would hide /dev/video*, /dev/fw*, /dev/bus/usb, /dev/dri
    assert svc["PrivateDevices"] == "no"
    assert svc["DevicePolicy"] == "closed"
    assert devices <= set(_values(name, "DeviceAllow"))
    assert "video" in svc["SupplementaryGroups"].split()
    assert "MemoryDenyWriteExecute" not in svc  # JIT (llvmpipe) and libffi need W+X pages


def test_sysusers_fragment_creates_the_account_in_the_device_groups() -> None:
    lines = [ln.split() for ln in (UNITS / "relief.sysusers.conf").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    assert ["u", "relief"] == lines[0][:2]
    assert {("m", "relief", "video"), ("m", "relief", "plugdev")} <= {tuple(x) for x in lines}


def test_cli_accepts_the_unit_options_when_built() -> None:
    for cmd, opts in (("client", ("--scene", "--pair", "--server")),
                      ("server", ("--scene", "--bind"))):
        proc = subprocess.run([sys.executable, "-m", "common.app.cli", cmd, "--help"],
                              capture_output=True, text=True, timeout=60)
        if proc.returncode != 0 and "not built yet" in proc.stderr:
            continue  # the lead's subcommand is not there yet; nothing to cross-check
        assert proc.returncode == 0, proc.stderr
        for opt in opts:
            assert opt in proc.stdout, f"relief {cmd} --help lacks {opt}"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_systemd_analyze_verify(tmp_path: Path) -> None:
    # verify checks that ExecStart exists: point it at an executable of this machine
    exe = shutil.which("relief") or sys.executable
    for src, dst in (("relief-client@.service", "relief-client@front.service"),
                     ("relief-client@.service", "relief-client@.service"),
                     ("relief-server.service", "relief-server.service")):
        (tmp_path / dst).write_text((UNITS / src).read_text().replace(RELIEF, exe))
    proc = subprocess.run(["systemd-analyze", "verify", "--man=no",
                           *(str(p) for p in sorted(tmp_path.iterdir()))],
                          capture_output=True, text=True, timeout=60)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    for bad in ("Unknown key", "ignoring", "Failed to parse", "Invalid", "not executable"):
        assert bad not in out, out
