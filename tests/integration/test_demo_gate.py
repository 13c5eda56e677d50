"""The demo through real processes: nothing saved or counted before every pair delivered,
every saved frame shows the person, every loss counted at its place and summed."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.app.demo import shows_object
from common.losses import PLACES

pytestmark = pytest.mark.slow


def test_demo_saves_and_counts_only_from_the_start_gate(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    result = subprocess.run(
        [sys.executable, "-m", "common.app.cli", "demo", "--headless", "--pairs", "3",
         "--frames", "12", "--size", "128x128", "--view-size", "192x160", "--fps", "8",
         "--loop-frames", "4", "--out", str(out), "--timeout", "200"],
        capture_output=True, text=True, timeout=260)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "video" in result.stdout and str(out / "stats.json") in result.stdout
    report = json.loads((out / "stats.json").read_text())
    summary, server = report["summary"], report["server"]
    assert set(summary["exit_codes"].values()) == {0}
    # the gate opened once every pair had delivered, and only then were sets counted
    gate_ns = server["dual_buffer"]["gate_opened_unix_ns"]
    assert gate_ns is not None and server["dual_buffer"]["gate_missing"] == []
    latency = json.loads((out / "server" / "timeline.json").read_text())
    for face in ("front", "right", "back"):
        shown = latency[face]["latency"]
        assert shown, face
        first_shown_s = server["started_unix_ns"] / 1e9 + min(t for t, _ in shown)
        assert first_shown_s >= gate_ns / 1e9 - 1e-3, face
    # every saved frame is a rendered set, none the waiting card, none without the person
    frames = sorted((out / "server" / "frames").glob("frame_*.png"))
    viewer = server["viewer"]
    assert len(frames) == viewer["frames_written"] == viewer["frames_kept"]
    assert viewer["frames_kept"] < viewer["frames_shown"] or server["frames_before_start"] == 0
    assert summary["saved_frames"] == len(frames)
    assert summary["saved_frames_without_object"] == 0
    # the losses are by place and drops is their sum; frames outside the run are apart
    assert list(summary["losses"]) == list(PLACES)
    assert summary["drops"] == sum(summary["losses"].values())
    # each pair's frames, counted where they happened (the server's own split of what it
    # received adds up by construction, so its parts are checked against other counters):
    # every frame the server did not show has a named place (none is 'other' on a clean
    # loopback run); the dual buffer saw the same frames before the start and showed the
    # same ones; each frame set displayed shows each pair's new frame or keeps its last
    # (stale); the server received no more than the client process says it sent
    sets = server["frame_sets_displayed"]
    assert sets >= 12
    for face, p in server["pairs"].items():
        buffered = server["dual_buffer"]["pairs"][face]
        assert p["dropped_other"] == 0, (face, p)
        assert p["displayed"] == buffered["displayed"], (face, p, buffered)
        assert p["before_start"] == buffered["before_start"], (face, p, buffered)
        assert p["displayed"] + p["stale_swaps"] == sets, (face, p, sets)
        assert p["received"] >= buffered["received"] >= p["before_start"] + p["displayed"]
        sent = json.loads((out / "clients" / f"{face}.json").read_text())["frames_sent"]
        assert p["received"] <= sent, (face, p["received"], sent)


def test_the_object_check_tells_a_plate_from_a_person(tmp_path: Path) -> None:
    import cv2
    plate = (40, 40, 40)
    img = np.full((160, 192, 3), plate, np.uint8)
    img[5:30, 5:80] = 200          # the HUD corner does not count
    cv2.imwrite(str(tmp_path / "empty.png"), img)
    assert not shows_object(tmp_path / "empty.png", plate)
    img[60:120, 90:110] = (30, 140, 60)
    cv2.imwrite(str(tmp_path / "person.png"), img)
    assert shows_object(tmp_path / "person.png", plate)
