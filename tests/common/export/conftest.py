"""A small synthetic take for the export tests: three pairs, ground-truth relief, made once
through ``relief record --depth gt`` (the recording contract, not the exporter's code).
Its cameras sit 15 degrees above the box centre, as in a studio: a camera on a horizontal
axis has a symmetric rotation (a half turn), so its pose reads the same transposed."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from common.app.cli import main as relief
from common.app.launch import write_run_scene
from common.protocol import wire
from common.protocol.codecs import DecodedFrame
from common.protocol.recording import RecordingReader
from common.scene import SceneConfig, default_scene_path

FRAMES = 4
SIZE = (160, 128)


@dataclass(frozen=True)
class SmallTake:
    scene_path: Path
    scene: SceneConfig
    recordings: list[Path]
    frames: int = FRAMES
    size: tuple[int, int] = SIZE

    def decoded(self, rec: Path) -> list[tuple[wire.FramePacket, DecodedFrame]]:
        """Every frame of one recording, decoded straight through wire + codecs."""
        out = []
        with RecordingReader(rec) as r:
            for record in r:
                msg = wire.parse(record.parts)
                if isinstance(msg, wire.FramePacket):
                    out.append((msg, msg.decode()))
        return out

    def box_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        c = np.asarray(self.scene.box.centre_m)
        h = np.asarray(self.scene.box.half_m)
        return c - h, c + h


@pytest.fixture(scope="session")
def small_take(tmp_path_factory: pytest.TempPathFactory) -> SmallTake:
    d = tmp_path_factory.mktemp("take")
    scene_path = d / "scene.toml"
    base = d / "tilted_pairs.toml"
    base.write_text(default_scene_path().with_name("five_pairs.toml").read_text().replace(
        "elevation_deg = 0,", "elevation_deg = 15,"))
    scene = write_run_scene(scene_path, pairs=3, fps=25, size=SIZE, server_port=5599,
                            trigger_port=5598, base=base)
    assert all(p.rig is not None and p.rig.elevation_deg == 15 for p in scene.pairs)
    recs = []
    for pair in scene.pairs:
        rec = d / f"{pair.face}.relrec"
        assert relief(["record", "--scene", str(scene_path), "--pair", pair.face, "--out",
                       str(rec), "--frames", str(FRAMES), "--depth", "gt"]) == 0
        recs.append(rec)
    return SmallTake(scene_path, scene, recs)
