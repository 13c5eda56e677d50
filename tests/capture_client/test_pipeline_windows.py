"""The chain's shortcuts change nothing that is streamed: rectifying only the windows the
chain reads gives the same packets as rectifying whole frames, the closed-form relief
mapping matches the rig's back-projection, and a camera of the wrong size is refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from capture_client.pipeline import PairProcessor, PipelineConfig
from capture_client.rectify import silhouette_box
from capture_client.relief import ReliefMapper
from common.errors import ConfigError
from common.geometry import StereoRig
from common.scene import load_scene
from common.synthetic.groundtruth import walker_for

SCENE = Path(__file__).resolve().parents[2] / "common" / "scenes" / "four_pairs.toml"


def _raw(face: str, size: tuple[int, int], t: float) -> tuple[StereoRig, np.ndarray, np.ndarray]:
    scene = load_scene(SCENE)
    rig = StereoRig.from_pair(scene.pair(face), scene, size=size)
    w = walker_for(scene)
    return (rig, w.render(rig.left, t, anchor_camera=rig.left).color,
            w.render(rig.right, t, anchor_camera=rig.left).color)


@pytest.mark.parametrize(("face", "size"), [("front", (360, 288)), ("right", (256, 256))])
def test_windowed_rectification_streams_the_same_packets(face: str, size: tuple[int, int]
                                                         ) -> None:
    windowed = PairProcessor(StereoRig.from_pair(load_scene(SCENE).pair(face),
                                                 load_scene(SCENE), size=size),
                             PipelineConfig())
    whole = PairProcessor(windowed.rig, PipelineConfig(rectify_context_px=0))
    try:
        # several frames through the same processors: a window left over from the previous
        # frame must not leak into the next
        for t in (0.3, 1.1, 0.7):
            _, left, right = _raw(face, size, t)
            a = windowed.process(left, right, trigger_index=0, capture_ns=0)
            b = whole.process(left, right, trigger_index=0, capture_ns=0)
            assert a.silhouette_px > 500
            assert a.packet.crop == b.packet.crop
            assert a.packet.color == b.packet.color and a.packet.mask == b.packet.mask
            assert a.packet.depth == b.packet.depth
            np.testing.assert_array_equal(a.disparity, b.disparity)
    finally:
        windowed.close()
        whole.close()
    # the right window is much less than the frame: that is the point
    win = windowed.rectify.right_window(silhouette_box(np.isfinite(a.disparity)))
    assert (win.y1 - win.y0) * (win.x1 - win.x0) < 0.8 * size[0] * size[1]


def test_relief_mapper_matches_the_rig() -> None:
    rig, _, _ = _raw("back", (200, 160), 0.0)
    rng = np.random.default_rng(3)
    dmin, dmax = rig.disparity_range_px()
    d = rng.uniform(dmin - 5, dmax + 5, (160, 200)).astype(np.float32)
    d[rng.random(d.shape) < 0.1] = np.nan
    d[5, 5] = rig.disparity_offset_px - 1.0          # beyond infinity: no depth
    mask = np.zeros(d.shape, bool)
    mask[20:140, 30:170] = True
    mask[5, 5] = True
    want = rig.disparity_to_height(d)
    want[~mask] = np.nan
    got = ReliefMapper(rig)(d, mask)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    assert np.nanmax(np.abs(got - want)) < 2e-6     # 16-bit depth codes are 1.5e-5 apart
    ok = np.isfinite(got)
    assert got[ok].min() >= 0.0 and got[ok].max() <= 1.0
    assert np.isnan(ReliefMapper(rig)(d, np.zeros_like(mask))).all()


def test_a_camera_of_another_size_is_refused_by_name() -> None:
    rig, left, right = _raw("front", (200, 160), 0.0)
    proc = PairProcessor(rig, PipelineConfig(preset="fast"))
    try:
        with pytest.raises(ConfigError, match=r"pairs\.front.*320x240.*200x160"):
            proc.process(np.zeros((240, 320, 3), np.uint8), right, trigger_index=0,
                         capture_ns=0)
        with pytest.raises(ConfigError, match="BGR"):
            proc.process(left[..., 0], right, trigger_index=0, capture_ns=0)
    finally:
        proc.close()
