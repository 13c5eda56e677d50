"""The surface at the depth edges of a half-resolution match (capture_client/stereo/
edge_layers.py): a foreground fattened over the background is cut back to its edge under a
camera gain and offset, nothing away from the edges or outside the range changes, holes stay
holes, the threaded and inline runs agree, and the half-resolution match of a whole frame
has fewer bad pixels at its depth edges with the step than without."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from testpairs import texture

from capture_client.stereo import FilterBankMatcher, make_config
from capture_client.stereo.edge_layers import decide_edge_layers

FG, BG = 24, 6            # disparities of the foreground block and the background
ROWS, COLS = (40, 120), (90, 170)


def _step_pair(w: int = 256, h: int = 160, seed: int = 0
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A textured block at disparity FG in front of a textured wall at BG, exact integer
    shifts: left, right grey float32, the left view's truth and the pixels the right camera
    also sees."""
    bg, fg = texture(h, w + 64, seed), texture(h, w + 64, seed + 1)
    y, x = np.mgrid[0:h, 0:w]
    in_fg = (y >= ROWS[0]) & (y < ROWS[1]) & (x >= COLS[0]) & (x < COLS[1])
    left = np.where(in_fg, fg[:, :w], bg[:, :w]).astype(np.float32)
    # the right camera sees the block where x_r + FG falls on it, the wall at x_r + BG
    on_fg = (y >= ROWS[0]) & (y < ROWS[1]) & (x + FG >= COLS[0]) & (x + FG < COLS[1])
    right = np.where(on_fg, fg[:, FG:FG + w], bg[:, BG:BG + w]).astype(np.float32)
    truth = np.where(in_fg, FG, BG).astype(np.float32)
    # a wall pixel is hidden from the right camera where the block covers x - BG there
    hidden = ~in_fg & (y >= ROWS[0]) & (y < ROWS[1]) & (x - BG + FG >= COLS[0]) & \
        (x - BG + FG < COLS[1])
    return left, right, truth, ~hidden


def _fattened(truth: np.ndarray, px: int) -> np.ndarray:
    d = truth.copy()
    d[ROWS[0] - px:ROWS[1] + px, COLS[0] - px:COLS[1] + px] = FG
    return d


def test_a_fattened_foreground_is_cut_back_under_gain_and_offset() -> None:
    left, right, truth, seen = _step_pair()
    right = np.clip(right * 1.2 + 12.0, 0, 255).astype(np.float32)   # a brighter camera
    start = _fattened(truth, 4)
    out = start.copy()
    n = decide_edge_layers(left, right, out, np.ascontiguousarray(start[::2, ::2]), 0, 40,
                           (0, left.shape[0], 0, left.shape[1]))
    wrong_before = seen & (np.abs(start - truth) > 2)
    assert wrong_before.sum() > 600 and n > 0
    # the visible wall beside and below the block gets its own surface back
    fixed = (np.abs(out - truth) <= 2)[wrong_before]
    assert fixed.mean() > 0.9, fixed.mean()
    # and pixels that were right stay right
    assert (np.abs(out - truth) <= 2)[seen & ~wrong_before].mean() > 0.995


def test_only_edge_pixels_change_within_the_range_and_holes_stay() -> None:
    left, right, truth, _ = _step_pair(seed=3)
    start = _fattened(truth, 3)
    start[60:64, 100:104] = np.nan                         # a hole at the block's edge
    reduced = np.ascontiguousarray(start[::2, ::2])
    out = start.copy()
    decide_edge_layers(left, right, out, reduced, 5, 30, (0, left.shape[0], 0, left.shape[1]))
    assert np.all(np.isnan(out[60:64, 100:104]))
    changed = np.isfinite(start) & (out != start)
    assert changed.any()
    lo, hi = np.nanmin(out), np.nanmax(out)
    assert lo >= 5 and hi <= 30
    # far from every edge (12 px), nothing moves
    y, x = np.mgrid[0:out.shape[0], 0:out.shape[1]]
    near = (y >= ROWS[0] - 12) & (y < ROWS[1] + 12) & (x >= COLS[0] - 12) & (x < COLS[1] + 12)
    near &= ~((y >= ROWS[0] + 12) & (y < ROWS[1] - 12) & (x >= COLS[0] + 12) &
              (x < COLS[1] - 12))
    assert not changed[~near].any()
    # a ROI keeps the step inside it
    out_roi = start.copy()
    decide_edge_layers(left, right, out_roi, reduced, 5, 30, (0, 80, 0, 256))
    np.testing.assert_array_equal(out_roi[80:], start[80:])


def test_threads_and_inline_agree_and_repeat() -> None:
    left, right, truth, _ = _step_pair(seed=5)
    start = _fattened(truth, 4)
    reduced = np.ascontiguousarray(start[::2, ::2])
    roi = (0, left.shape[0], 0, left.shape[1])
    inline = start.copy()
    decide_edge_layers(left, right, inline, reduced, 0, 40, roi)
    with ThreadPoolExecutor(2) as pool:
        def run(fn, bands):  # type: ignore[no-untyped-def]
            return list(pool.map(lambda ab: fn(*ab), bands))
        for _ in range(2):
            threaded = start.copy()
            decide_edge_layers(left, right, threaded, reduced, 0, 40, roi, run=run, threads=2)
            np.testing.assert_array_equal(threaded, inline)


def test_the_window_must_be_odd() -> None:
    left, right, truth, _ = _step_pair()
    with pytest.raises(ValueError, match="odd"):
        decide_edge_layers(left, right, truth.copy(), truth[::2, ::2], 0, 40,
                           (0, 160, 0, 256), window_px=4)


def test_the_half_resolution_match_is_better_at_its_depth_edges() -> None:
    """The default matcher on a whole frame with a wide range, forced to half resolution:
    bad-2 over the visible pixels within 8 px of the block's edges, with and without the
    step (the edge stage's time is reported)."""
    left, right, truth, seen = _step_pair(w=320, h=200, seed=7)
    y, x = np.mgrid[0:200, 0:320]
    ring = (y >= ROWS[0] - 8) & (y < ROWS[1] + 8) & (x >= COLS[0] - 8) & (x < COLS[1] + 8)
    ring &= ~((y >= ROWS[0] + 8) & (y < ROWS[1] - 8) & (x >= COLS[0] + 8) &
              (x < COLS[1] - 8))
    scored = ring & seen
    bad = {}
    for win in (0, 5):
        with FilterBankMatcher(make_config("default", sgm_max_cells=100_000,
                                           sgm_reduced_edge_window_px=win)) as m:
            res = m.match_full(left, right, 0, 47)
        assert ("edges" in res.stage_ms) == (win > 0)
        bad[win] = float(np.mean(~(np.abs(res.disparity - truth) <= 2)[scored]))
    assert bad[5] < 0.7 * bad[0], bad


def test_a_bad_window_in_the_config_names_the_field() -> None:
    from common.errors import StereoInputError
    with pytest.raises(StereoInputError, match="sgm_reduced_edge_window_px"):
        make_config("default", sgm_reduced_edge_window_px=4)


def test_a_plain_patch_keeps_its_estimate() -> None:
    """A blue screen beside the person: a flat grey with sensor noise (1.25 grey levels:
    window energy 0.27, as on the walker frames' screen, 0.31-0.37), and a reduced map
    whose noise makes 'edges' of it. The windows there have no texture (below MIN_TEXTURE):
    next to nothing changes. Without the floor the noise picks surfaces at random."""
    from capture_client.stereo.edge_layers import MIN_TEXTURE
    rng = np.random.default_rng(4)
    h, w = 96, 160
    left = (100.0 + 1.25 * rng.standard_normal((h, w))).astype(np.float32)
    right = (100.0 + 1.25 * rng.standard_normal((h, w))).astype(np.float32)
    reduced = rng.uniform(4.0, 14.0, (h // 2, w // 2)).astype(np.float32)
    start = np.repeat(np.repeat(reduced, 2, axis=0), 2, axis=1) + np.float32(0.3)
    roi = (0, h, 0, w)
    gated = start.copy()
    decide_edge_layers(left, right, gated, reduced, 0, 20, roi)
    free = start.copy()
    decide_edge_layers(left, right, free, reduced, 0, 20, roi, min_texture=0.0)
    # measured: 3.7 % of the pixels change with the floor (the noise's rare strong
    # windows), 57 % without
    assert (gated != start).mean() < 0.08, (gated != start).mean()
    assert (free != start).mean() > 0.3, (free != start).mean()
    assert MIN_TEXTURE > 0
