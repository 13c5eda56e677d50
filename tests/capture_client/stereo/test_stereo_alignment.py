"""The rig's vertical misalignment (capture_client/stereo/alignment.py and the matcher's
use of it): measured to a fraction of a row from a match, cancelled before matching, the
aligned case left bit-identical, a second call on the same stream the same as the first,
and one warning naming the fix."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from testpairs import plane_pair, walker_pair

from capture_client.stereo import FilterBankMatcher, make_config
from capture_client.stereo.alignment import estimate_row_offset, shift_rows
from capture_client.stereo.inputs import to_grey


def _down(img: np.ndarray, rows: int) -> np.ndarray:
    """The image's content moved down by ``rows`` (up when negative), edge rows repeated."""
    src = np.clip(np.arange(img.shape[0]) - rows, 0, img.shape[0] - 1)
    return np.ascontiguousarray(img[src])


@pytest.mark.parametrize("rows", [-2, -1, 0, 1, 2])
def test_the_offset_is_measured_from_the_true_disparity(rows: int) -> None:
    p = plane_pair(192, 128, 7.0, slant=4.0, seed=4, noise=1.0)
    left = to_grey(p.left, "l")[0]
    right = np.clip(to_grey(_down(p.right, rows), "r")[0] * 1.1 + 5, 0, 255)
    conf = np.ones(left.shape, np.float32)
    est = estimate_row_offset(left, right.astype(np.float32), p.disparity_gt, conf,
                              (0, 128, 0, 192))
    assert est is not None and abs(est - rows) < 0.35, est


def test_too_few_sure_pixels_measure_nothing() -> None:
    p = plane_pair(96, 64, 5.0, seed=1)
    left, right = to_grey(p.left, "l")[0], to_grey(p.right, "r")[0]
    conf = np.zeros(left.shape, np.float32)
    assert estimate_row_offset(left, right, p.disparity_gt, conf, (0, 64, 0, 96)) is None


def test_shift_rows_moves_content_and_marks_the_rows_brought_in() -> None:
    img = np.arange(6 * 4, dtype=np.float32).reshape(6, 4)
    same, bad = shift_rows(img, 0.0)
    assert same is img and bad is None
    up, bad = shift_rows(img, 2.0)
    np.testing.assert_array_equal(up[:4], img[2:])
    assert bad is not None and bad[4:].all() and not bad[:4].any()
    down, bad = shift_rows(img, -1.0)
    np.testing.assert_array_equal(down[1:], img[:-1])
    assert bad[0].all() and not bad[1:].any()
    half, bad = shift_rows(img, 0.5)
    np.testing.assert_allclose(half[:5], 0.5 * (img[:5] + img[1:]))
    assert bad[5].all() and not bad[:5].any()
    inv = np.zeros((6, 4), bool)
    inv[3, 1] = True
    _, bad = shift_rows(img, 1.0, inv)
    assert bad[2, 1] and bad.sum() == 1 + 4


def test_a_misaligned_rig_is_matched_as_if_aligned(caplog: pytest.LogCaptureFixture) -> None:
    p = walker_pair(160, 160, 0.4, seed=2)
    right = _down(p.right, 2)
    bad = {}
    for align in (False, True):
        with FilterBankMatcher(make_config("default", align_rows=align)) as m:
            with caplog.at_level(logging.WARNING, logger="capture_client.stereo"):
                res = m.match_full(p.left, right, p.min_disparity, p.max_disparity,
                                   p.silhouette)
                again = m.match_full(p.left, right, p.min_disparity, p.max_disparity,
                                     p.silhouette)
        bad[align] = float(np.mean(~(np.abs(res.disparity - p.disparity_gt) <= 2)[p.valid]))
        np.testing.assert_array_equal(again.disparity, res.disparity)   # the stream repeats
        if align:
            assert 1.2 < res.row_shift_px < 2.6, res.row_shift_px
            assert "align" in res.stage_ms
    assert bad[True] < 0.5 * bad[False], bad
    warnings = [r for r in caplog.records if "recalibrate" in r.getMessage()]
    assert len(warnings) == 1 and "below" in warnings[0].getMessage()


def test_an_aligned_pair_is_matched_exactly_as_without_the_check() -> None:
    p = walker_pair(128, 128, 0.3, seed=5)
    out = {}
    for align in (False, True):
        with FilterBankMatcher(make_config("default", align_rows=align)) as m:
            res = m.match_full(p.left, p.right, p.min_disparity, p.max_disparity,
                               p.silhouette)
        out[align] = res
    assert out[True].row_shift_px == 0.0
    np.testing.assert_array_equal(out[True].disparity, out[False].disparity)


def test_a_rig_knocked_mid_stream_is_caught_within_the_check_interval() -> None:
    from capture_client.stereo.row_alignment import ALIGN_EVERY
    p = walker_pair(128, 128, 0.3, seed=6)
    knocked = _down(p.right, 2)
    with FilterBankMatcher(make_config("default")) as m:
        shifts = [m.match_full(p.left, p.right if k < 3 else knocked, p.min_disparity,
                               p.max_disparity, p.silhouette).row_shift_px
                  for k in range(3 + ALIGN_EVERY + 1)]
    assert shifts[:3] == [0.0, 0.0, 0.0]
    assert 1.2 < shifts[-1] < 2.6, shifts


def _subpixel_down(img: np.ndarray, rows: float) -> np.ndarray:
    """The content moved down by a fraction of a row (linear between rows, edges repeated)."""
    h = img.shape[0]
    src = np.arange(h) - rows
    a = np.clip(np.floor(src).astype(int), 0, h - 1)
    b = np.clip(a + 1, 0, h - 1)
    f = (src - np.floor(src)).reshape((-1,) + (1,) * (img.ndim - 1))
    return ((1 - f) * img[a].astype(np.float32) + f * img[b].astype(np.float32)).astype(
        np.float32)


@pytest.mark.parametrize("rows", [-2.5, -0.7, 0.0, 0.7, 1.6])
def test_the_row_profiles_give_the_offset_before_any_match(rows: float) -> None:
    from capture_client.stereo.alignment import profile_row_offset
    p = plane_pair(256, 192, 9.0, slant=5.0, seed=3, noise=1.0)
    left = to_grey(p.left, "l")[0]
    right = to_grey(_subpixel_down(p.right, rows), "r")[0] * 1.1 + 5
    est = profile_row_offset(left, right.astype(np.float32), (0, 192, 0, 256))
    assert est is not None and abs(est - rows) < 0.25, est


def test_plain_or_short_images_give_no_profile_offset() -> None:
    from capture_client.stereo.alignment import profile_row_offset
    flat = np.full((120, 160), 80.0, np.float32)
    assert profile_row_offset(flat, flat, (0, 120, 0, 160)) is None
    p = plane_pair(160, 40, 5.0, seed=1)
    left, right = to_grey(p.left, "l")[0], to_grey(p.right, "r")[0]
    assert profile_row_offset(left, right, (0, 40, 0, 160)) is None


def test_a_misaligned_pair_is_matched_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """A pair's first frame 1.4 rows off: the row profiles say so before the match, so it is
    matched once (the match's own measurement then finds less than half a row left), where
    without them it took two passes or three (one photographed pair: 2.2x SGBM's time)."""
    import capture_client.stereo.matcher as matcher_module
    p = plane_pair(256, 192, 9.0, slant=5.0, seed=7, noise=1.0)
    right = _subpixel_down(p.right, 1.4)
    passes = {}
    for name in ("profiles", "match only"):
        if name == "match only":
            monkeypatch.setattr(matcher_module, "profile_row_offset", lambda *a: None)
        with FilterBankMatcher(make_config("default")) as m:
            calls: list[int] = []

            def counted(*a, inner=m._dispatch, calls=calls, **k):  # type: ignore[no-untyped-def]
                calls.append(1)
                return inner(*a, **k)
            monkeypatch.setattr(m, "_dispatch", counted)
            res = m.match_full(p.left, right, p.min_disparity, p.max_disparity)
        passes[name] = len(calls)
        assert abs(res.row_shift_px - 1.4) < 0.3, (name, res.row_shift_px)
    assert passes["profiles"] == 1 and passes["match only"] >= 2, passes
