"""deploy/compose and deploy/env: the compose files parse (PyYAML; ``docker compose config``
where the plugin exists), interpolate with every example env file into the exact CLI the
lead defines, map real device paths, and the Dockerfile installs what the sources need."""

from __future__ import annotations

import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "deploy" / "compose"
ENV = ROOT / "deploy" / "env"
PAIRS = ("front", "right", "back", "left", "top")
_VAR = re.compile(r"\$\{([A-Z_][A-Z0-9_]*)(?:(:?[-?])([^}]*))?\}")


def read_env(path: Path) -> dict[str, str]:
    """KEY=VALUE lines (the subset both systemd's EnvironmentFile and compose read alike)."""
    out: dict[str, str] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        m = re.fullmatch(r"([A-Z_][A-Z0-9_]*)=([^\s\"'$`\\]*)", s)
        assert m, f"{path.name}:{n}: not a plain KEY=VALUE line: {line!r}"
        assert m.group(1) not in out, f"{path.name}:{n}: {m.group(1)} given twice"
        out[m.group(1)] = m.group(2)
    return out


def interpolate(value: str, env: dict[str, str]) -> str:
    """Compose's ${VAR}, ${VAR:-default}, ${VAR:?error} (empty counts as unset with ':')."""
    def sub(m: re.Match[str]) -> str:
        name, op, arg = m.group(1), m.group(2), m.group(3)
        got = env.get(name)
        unset = got is None or (got == "" and op is not None and op.startswith(":"))
        if op in (":-", "-"):
            return arg if unset else str(got)
        if op in (":?", "?"):
            assert not unset, f"compose would stop: {arg}"
            return str(got)
        assert got is not None, f"${{{name}}} has no default and is not in the env file"
        return got
    return _VAR.sub(sub, value)


def _load(name: str) -> dict:
    data = yaml.safe_load((COMPOSE / name).read_text())
    assert isinstance(data, dict) and "services" in data
    return data


def _interpolated(name: str, env: dict[str, str]) -> dict:
    def walk(node: object) -> object:
        if isinstance(node, str):
            return interpolate(node, env)
        if isinstance(node, list):
            return [walk(x) for x in node]
        if isinstance(node, dict):
            return {k: walk(v) for k, v in node.items()}
        return node
    return walk(_load(name))  # type: ignore[return-value]


def _common_checks(svc: dict) -> None:
    assert svc["network_mode"] == "host"
    assert svc["restart"] == "unless-stopped"
    assert svc["cap_drop"] == ["ALL"]
    assert "no-new-privileges:true" in svc["security_opt"]
    assert "/etc/relief:/etc/relief:ro" in svc["volumes"]
    build = svc["build"]
    context = (COMPOSE / build["context"]).resolve()
    assert (context / "pyproject.toml").is_file()
    assert (context / build["dockerfile"]).resolve() == COMPOSE / "Dockerfile"
    for dev in svc["devices"]:
        host, _, inside = dev.partition(":")
        assert host.startswith("/dev/") and inside.startswith("/dev/"), dev


@pytest.mark.parametrize("pair", PAIRS)
def test_client_compose_with_each_client_env(pair: str) -> None:
    env = read_env(ENV / f"client-{pair}.env")
    svc = _interpolated("client.yml", env)["services"]["client"]
    assert svc["command"] == ["client", "--scene", "/etc/relief/scene.toml", "--pair", pair,
                              "--server", "tcp://192.168.10.1:5555"]
    _common_checks(svc)
    devices = svc["devices"]
    assert "/dev/bus/usb:/dev/bus/usb" in devices
    assert {"/dev/fw0:/dev/fw0", "/dev/fw1:/dev/fw1", "/dev/fw2:/dev/fw2"} <= set(devices)
    # empty slots map /dev/null to a dummy name instead of breaking the container start
    assert "/dev/null:/dev/relief-unused-4" in devices
    assert env["VIDEO_GID"] in svc["group_add"]


def test_client_compose_refuses_to_start_without_the_server_address() -> None:
    env = read_env(ENV / "client-front.env")
    env.pop("RELIEF_SERVER")
    with pytest.raises(AssertionError, match="set RELIEF_SERVER"):
        _interpolated("client.yml", env)


def test_client_compose_v4l2_devices() -> None:
    env = {**read_env(ENV / "client-front.env"), "RELIEF_DEVICE_1": "/dev/video0",
           "RELIEF_DEVICE_2": "/dev/video2", "RELIEF_DEVICE_3": ""}
    devices = _interpolated("client.yml", env)["services"]["client"]["devices"]
    assert devices[:3] == ["/dev/video0:/dev/video0", "/dev/video2:/dev/video2",
                           "/dev/null:/dev/relief-unused-3"]


def test_server_compose() -> None:
    env = read_env(ENV / "server.env")
    svc = _interpolated("server.yml", env)["services"]["server"]
    assert svc["command"] == ["server", "--scene", "/etc/relief/scene.toml", "--bind",
                              "tcp://0.0.0.0:5555"]
    _common_checks(svc)
    assert {"/dev/dri:/dev/dri", "/dev/bus/usb:/dev/bus/usb"} <= set(svc["devices"])
    assert svc["environment"]["DISPLAY"] == ":0"
    assert {env["VIDEO_GID"], env["RENDER_GID"]} <= set(svc["group_add"])


def test_env_files_match_the_five_pair_studio_scene() -> None:
    scene = tomllib.loads((ROOT / "deploy" / "scenes" / "studio_five_pairs_iidc.toml")
                          .read_text())
    assert sorted(scene["pairs"]) == sorted(PAIRS)
    names = sorted(p.name for p in ENV.glob("*.env"))
    assert names == sorted([f"client-{p}.env" for p in PAIRS] + ["server.env"])
    for pair in PAIRS:
        env = read_env(ENV / f"client-{pair}.env")
        assert env["RELIEF_PAIR"] == pair
        assert env["RELIEF_SERVER"] == scene["server"]["address"]
    # the server's bind port is the one the clients are given
    assert scene["server"]["address"].rsplit(":", 1)[1] == "5555"


def test_dockerfile_installs_the_system_libraries() -> None:
    text = (COMPOSE / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim", text, re.M)
    for pkg in ("libegl1", "libgl1-mesa-dri", "ffmpeg", "dvgrab", "libdc1394-25",
                "libraw1394-11", "libusb-1.0-0"):
        assert re.search(rf"\b{re.escape(pkg)}\b", text), pkg
    for src in re.findall(r"^COPY (\S+)", text, re.M):
        assert (ROOT / src).exists(), f"Dockerfile copies missing {src}"
    assert re.search(r"^USER relief$", text, re.M)
    assert 'ENTRYPOINT ["relief"]' in text


def _docker_compose() -> bool:
    if shutil.which("docker") is None:
        return False
    proc = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30)
    return proc.returncode == 0


@pytest.mark.skipif(not _docker_compose(), reason="docker compose plugin not installed")
@pytest.mark.parametrize("compose, env", [("client.yml", f"client-{p}.env") for p in PAIRS]
                         + [("server.yml", "server.env")])
def test_docker_compose_config(compose: str, env: str) -> None:
    proc = subprocess.run(["docker", "compose", "--env-file", str(ENV / env), "-f",
                           str(COMPOSE / compose), "config", "--quiet"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


def test_readme_names_every_deploy_file_and_the_real_commands() -> None:
    readme = (ROOT / "deploy" / "README.md").read_text()
    for folder in ("systemd", "compose"):
        for path in (ROOT / "deploy" / folder).iterdir():
            assert path.name in readme, f"deploy/README.md does not mention {folder}/{path.name}"
    assert "env/client-{front,right,back,left,top}.env" in readme and "env/server.env" in readme
    assert "99-relief-cameras.rules" in readme
    for pair in PAIRS:
        assert f"relief-client@{pair}" in readme
    # every --net example in the README parses
    from common.netsim import NetSpec
    for spec in re.findall(r'--net "([^"]+)"', readme):
        NetSpec.parse(spec)
