"""The client path's silhouette ends at the person, not at the rectified frame's borders.

A verged pair's rectified frame has black wedges where the maps reach outside the camera
image; the blue-screen key called them foreground and the silhouette's box grew from the
person (170x375 px) to 430x576 (issue 12). Raw camera frames of every synthetic pair go
through ``PairProcessor`` (the real chain: rectify, matte, stereo, post, relief, encode);
the streamed mask's box must be the ground-truth silhouette's within a few pixels.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from capture_client.pipeline import PairProcessor, PipelineConfig
from capture_client.rectify import rectified_valid_mask
from common.geometry import StereoRig
from common.protocol import wire
from common.scene import load_scene
from common.synthetic.groundtruth import stereo_sample, walker_for

SCENES = Path(__file__).resolve().parents[2] / "common" / "scenes"
CASES = [("one_pair.toml", "front")] + [("four_pairs.toml", f)
                                        for f in ("front", "right", "back", "left")]
TOLERANCE_PX = 3


def _box(mask: np.ndarray) -> tuple[int, int, int, int]:
    return tuple(int(v) for v in cv2.boundingRect(mask.astype(np.uint8)))  # type: ignore[return-value]


@pytest.mark.parametrize(("scene_file", "face"), CASES)
def test_streamed_silhouette_box_is_the_persons(scene_file: str, face: str) -> None:
    scene = load_scene(SCENES / scene_file)
    rig = StereoRig.from_pair(scene.pair(face), scene)
    t = 0.4
    walker = walker_for(scene)
    # raw frames as the synthetic cameras deliver them (physical, unrectified cameras)
    left = walker.render(rig.left, t, anchor_camera=rig.left).color
    right = walker.render(rig.right, t, anchor_camera=rig.left).color
    proc = PairProcessor(rig, PipelineConfig(preset="fast"))
    try:
        out = proc.process(left, right, trigger_index=0, capture_ns=0)
    finally:
        proc.close()
    sent = wire.parse(out.packet.serialize()).decode()  # type: ignore[union-attr]
    truth = stereo_sample(scene, face, t).silhouette
    got, want = _box(sent.mask), _box(truth)
    assert want[2] > 50 and want[3] > 200, "the person is in view"
    x, y, w, h = got
    tx, ty, tw, th = want
    assert max(abs(x - tx), abs(y - ty), abs(x + w - tx - tw), abs(y + h - ty - th)) \
        <= TOLERANCE_PX, f"streamed box {got} vs the person's {want}"
    # and the person's pixels are there: the mask is no mere box match
    inter = (sent.mask & truth).sum() / max(1, (sent.mask | truth).sum())
    assert inter >= 0.95


def test_valid_mask_is_the_remapped_image_area() -> None:
    scene = load_scene(SCENES / "one_pair.toml")
    rig = StereoRig.from_pair(scene.pair("front"), scene, size=(360, 288))
    valid = rectified_valid_mask(rig, erode_px=0)
    assert valid.shape == (288, 360) and valid.dtype == bool
    # a white raw frame rectifies to white exactly where the mask says, black wedges elsewhere
    white = np.full((288, 360, 3), 255, np.uint8)
    rect, _ = rig.rectify(white, white)
    assert np.array_equal(valid, (rect == 255).all(axis=2))
    assert 0 < (~valid).sum() < 0.2 * valid.size            # a verged rig has wedges
    eroded = rectified_valid_mask(rig, erode_px=2)
    assert (eroded <= valid).all() and eroded.sum() < valid.sum()
    # erosion does not eat the frame's own edge where it holds camera data
    assert eroded[valid & (cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8),
                                     borderType=cv2.BORDER_CONSTANT, borderValue=1) > 0)].all()
