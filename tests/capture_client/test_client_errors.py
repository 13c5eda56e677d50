"""``relief client`` with cameras the calibration does not fit: one line naming the pair
and both sizes, exit status 2 — not an error per frame from the workers."""

from __future__ import annotations

import socket
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.app.cli import main as relief_main


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_camera_of_another_size_ends_the_client_with_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for side in ("left", "right"):
        for i in range(10):
            img = np.full((150, 200, 3), (180, 70, 20), np.uint8)
            cv2.circle(img, (100, 75), 30, (20, 120, 220), -1)
            cv2.imwrite(str(tmp_path / f"{side}_{i:04d}.png"), img)
    scene = tmp_path / "scene.toml"
    scene.write_text(f"""
name = "wrong_size"
[box]
centre_m = [0.0, 1.0, 0.0]
size_m = [1.2, 2.0, 1.2]
[frames]
width = 320
height = 240
fps = 25
[trigger]
mode = "hardware"
slop_ms = 1000
[server]
address = "tcp://127.0.0.1:{_free_port()}"
security = "plain"
[pairs.front]
left = "file://{tmp_path}/left_%04d.png?pace=0&trigger=index"
right = "file://{tmp_path}/right_%04d.png?pace=0&trigger=index"
rig = {{ distance_m = 3.5, azimuth_deg = 0, elevation_deg = 0, verge_deg = 6, fov_deg = 50 }}
""")
    code = relief_main(["client", "--scene", str(scene), "--pair", "front", "--preset", "fast"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and "pairs.front" in err[0]
    assert "200x150" in err[0] and "320x240" in err[0] and "Traceback" not in err[0]
