"""deploy/udev/99-relief-cameras.rules: every rule is well-formed udev syntax (a small parser
for the subset udev accepts; ``udevadm verify`` too where systemd >= 254 has it), grants
the camera devices to the video group without making anything world-writable."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

RULES = Path(__file__).resolve().parents[2] / "deploy" / "udev" / "99-relief-cameras.rules"

_MATCH_KEYS = {"ACTION", "DEVPATH", "KERNEL", "KERNELS", "NAME", "SYMLINK", "SUBSYSTEM",
               "SUBSYSTEMS", "DRIVER", "DRIVERS", "ATTR", "ATTRS", "ENV", "TAG", "TAGS",
               "TEST", "PROGRAM", "RESULT", "CONST", "SYSCTL"}
_ASSIGN_KEYS = {"NAME", "SYMLINK", "OWNER", "GROUP", "MODE", "ENV", "TAG", "RUN", "LABEL",
                "GOTO", "IMPORT", "OPTIONS", "ATTR", "SYSCTL", "SECLABEL"}
_TOKEN = re.compile(r'\s*([A-Z_]+)(\{[^}]+\})?\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*(,|$)')


def parse_rules(text: str) -> list[list[tuple[str, str | None, str, str]]]:
    """[(key, {attr} or None, operator, value), ...] per rule; AssertionError on bad syntax."""
    rules = []
    logical = text.replace("\\\n", "")
    for n, line in enumerate(logical.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        pos, tokens = 0, []
        while pos < len(line):
            m = _TOKEN.match(line, pos)
            assert m, f"line {n}: cannot parse from {line[pos:]!r}"
            key, attr, op, value = m.group(1), m.group(2), m.group(3), m.group(4)
            if op in ("==", "!="):
                assert key in _MATCH_KEYS, f"line {n}: {key} cannot be matched"
            else:
                assert key in _ASSIGN_KEYS, f"line {n}: {key} cannot be assigned"
            if key in ("ATTR", "ATTRS", "ENV"):
                assert attr, f"line {n}: {key} needs {{name}}"
            tokens.append((key, attr, op, value))
            pos = m.end()
            if m.group(5) == "":
                break
        rules.append(tokens)
    return rules


def test_rules_parse_and_each_rule_matches_then_assigns() -> None:
    rules = parse_rules(RULES.read_text())
    assert len(rules) >= 8
    for rule in rules:
        assert any(op in ("==", "!=") for _, _, op, _ in rule), rule
        assert any(op not in ("==", "!=") for _, _, op, _ in rule), rule


def test_modes_are_group_not_world_writable() -> None:
    for rule in parse_rules(RULES.read_text()):
        for key, _, _, value in rule:
            if key == "MODE":
                assert re.fullmatch(r"0[0-7]{3}", value) and int(value, 8) & 0o007 == 0, value
            if key == "GROUP":
                assert value == "video", value


def test_covers_v4l2_firewire_and_raw1394() -> None:
    rules = parse_rules(RULES.read_text())
    matched = {(k, v) for rule in rules for k, _, op, v in rule if op == "=="}
    assert ("SUBSYSTEM", "video4linux") in matched
    assert ("SUBSYSTEM", "firewire") in matched
    assert ("KERNEL", "raw1394") in matched
    # IIDC and AV/C (DV) unit directories, and the local controller node
    units = {v for rule in rules for k, a, _, v in rule if k == "ATTR" and a == "{units}"}
    assert any("0x00a02d:0x00010" in u for u in units)  # IIDC
    assert any("0x00a02d:0x010001" in u for u in units)  # AV/C: DV camcorders
    assert any(a == "{is_local}" for rule in rules for _, a, _, _ in rule)


def test_parser_rejects_broken_rules() -> None:
    for bad in ('SUBSYSTEM=="video4linux" GROUP="video"',   # missing comma
                'SUBSYSTEM=="video4linux", GROUP=video',     # unquoted
                'MODE=="0660", GROUP="video"',               # MODE is not matchable
                'ATTR=="x", GROUP="video"'):                 # ATTR without {name}
        with pytest.raises(AssertionError):
            parse_rules(bad)


def _has_udevadm_verify() -> bool:
    if shutil.which("udevadm") is None:
        return False
    return subprocess.run(["udevadm", "verify", "--help"], capture_output=True,
                          timeout=30).returncode == 0


@pytest.mark.skipif(not _has_udevadm_verify(), reason="udevadm verify needs systemd >= 254")
def test_udevadm_verify() -> None:
    proc = subprocess.run(["udevadm", "verify", str(RULES)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
