"""The edge band (MatcherConfig.edge_window_px): a smaller window re-decides pixels near depth
and silhouette edges; only those change, the result is split- and rerun-independent, and it
helps where the main window straddles an edge."""

from __future__ import annotations

import numpy as np
import pytest
from testpairs import walker_pair

from capture_client.stereo import FilterBankMatcher
from capture_client.stereo.matcher import make_config


def _pair():  # type: ignore[no-untyped-def]
    p = walker_pair(160, 128, 0.3, base_disparity=3.0)
    return p.left, p.right, p.min_disparity, p.max_disparity, p.silhouette


def test_band_changes_only_band_pixels_and_is_split_independent() -> None:
    left, right, dmin, dmax, mask = _pair()
    base = FilterBankMatcher("window", threads=1).match(left, right, dmin, dmax, mask)
    outs = []
    for threads in (1, 2, 3):
        with FilterBankMatcher("window", edge_window_px=3, threads=threads) as m:
            outs.append(m.match(left, right, dmin, dmax, mask))
            np.testing.assert_array_equal(outs[-1], m.match(left, right, dmin, dmax, mask))
            band = m._window.edge_band(base, mask)
    for d in outs[1:]:
        np.testing.assert_array_equal(d, outs[0])
    d = outs[0]
    changed = ~((d == base) | (np.isnan(d) & np.isnan(base)))
    assert changed.any()
    assert not (changed & ~band).any()
    assert band.sum() < 0.8 * mask.sum()
    assert np.all(np.isnan(d[~mask]))


def test_band_helps_textureless_clothes_after_postprocessing() -> None:
    from capture_client.stereo import bench
    from capture_client.stereo.postprocess import DisparityPostprocessor
    from common.scene import load_scene
    scene = load_scene(bench._scene_path(None))
    frames = list(bench.walking_frames(scene, scene.pairs[0].face, (256, 256), 2,
                                       hard_case="textureless"))
    post = DisparityPostprocessor()
    bad = []
    for e in (0, 3):
        m = FilterBankMatcher("window", edge_window_px=e)
        n_bad = n = 0
        for f in frames:
            d = post(m.match(f.left, f.right, f.dmin, f.dmax, f.silhouette),
                     f.silhouette).disparity
            err = np.nan_to_num(np.abs(d[f.valid] - f.gt[f.valid]), nan=99.0)
            n_bad += int(np.sum(err > 2.0))
            n += err.size
        bad.append(n_bad / n)
    # bench figures: 2.31 -> 2.09 %
    assert bad[1] < bad[0] - 0.001, bad


@pytest.mark.parametrize("window", [-1, 2, 5, 7])
def test_edge_window_must_be_odd_and_smaller(window: int) -> None:
    with pytest.raises(ValueError, match="edge_window_px"):
        make_config("window", edge_window_px=window)
