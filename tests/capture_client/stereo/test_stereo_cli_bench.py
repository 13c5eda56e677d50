"""`relief depth` on image files, and the stereo bench: equal terms for every method (same
scored pixels, OpenCV's range and padding, inputs prepared before timing), its records,
scoring, summary targets and plot on tiny datasets (the full bench is `relief bench stereo`)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from testpairs import plane_pair, walker_pair

from capture_client.stereo import DEFAULT_PRESET, PRESETS, bench
from capture_client.stereo.cli import main as depth_main
from common.errors import ConfigError


def test_relief_depth_writes_float32_npy(tmp_path: Path) -> None:
    p = plane_pair(120, 80, 3.5, seed=1)
    cv2.imwrite(str(tmp_path / "l.png"), p.left)
    cv2.imwrite(str(tmp_path / "r.png"), p.right)
    out = tmp_path / "sub" / "d.npy"
    rc = depth_main(["--left", str(tmp_path / "l.png"), "--right", str(tmp_path / "r.png"),
                     "--min-disparity", "-2", "--max-disparity", "8", "--out", str(out),
                     "--preset", "fast", "--preview", str(tmp_path / "d.png")])
    assert rc == 0
    d = np.load(out)
    assert d.dtype == np.float32 and d.shape == (80, 120)
    assert np.nanmedian(np.abs(d - 3.5)[p.valid]) < 0.1
    assert (tmp_path / "d.png").is_file()


def test_relief_depth_matches_whole_frames_at_full_resolution_by_default(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A single pair has no frame budget: without --preset the CLI runs ``precise``, whose
    whole frames stay at full resolution up to a memory cap (the real-time preset halves a
    wide-range frame above 6 M cells)."""
    from capture_client.stereo.config import PRECISE_MAX_CELLS, make_config
    assert make_config("precise").sgm_max_cells == PRECISE_MAX_CELLS < 1 << 40
    assert make_config(DEFAULT_PRESET).sgm_max_cells < PRECISE_MAX_CELLS
    p = plane_pair(160, 96, 5.5, seed=2)
    cv2.imwrite(str(tmp_path / "l.png"), p.left)
    cv2.imwrite(str(tmp_path / "r.png"), p.right)
    out = tmp_path / "d.npy"
    rc = depth_main(["--left", str(tmp_path / "l.png"), "--right", str(tmp_path / "r.png"),
                     "--min-disparity", "0", "--max-disparity", "12", "--out", str(out)])
    assert rc == 0 and "(precise)" in capsys.readouterr().out
    assert np.nanmedian(np.abs(np.load(out) - 5.5)[p.valid]) < 0.1
    # what a client streams, by its alias
    rc = depth_main(["--left", str(tmp_path / "l.png"), "--right", str(tmp_path / "r.png"),
                     "--min-disparity", "0", "--max-disparity", "12", "--out", str(out),
                     "--preset", "default"])
    assert rc == 0 and "(default)" in capsys.readouterr().out


def test_relief_depth_errors(tmp_path: Path) -> None:
    a = np.zeros((10, 10), np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), a)
    cv2.imwrite(str(tmp_path / "b.png"), np.zeros((10, 12), np.uint8))
    base = ["--min-disparity", "0", "--max-disparity", "4", "--out", str(tmp_path / "o.npy")]
    with pytest.raises(ConfigError, match="differ"):
        depth_main(["--left", str(tmp_path / "a.png"), "--right", str(tmp_path / "b.png"),
                    *base])
    with pytest.raises(ConfigError, match="not found"):
        depth_main(["--left", str(tmp_path / "nope.png"), "--right", str(tmp_path / "a.png"),
                    *base])


def _walker_frames() -> list[bench.Frame]:
    out = []
    for t in (0.2, 0.6):
        p = walker_pair(96, 96, t, seed=2)
        out.append(bench.Frame(p.left, p.right, p.disparity_gt, p.valid, p.silhouette,
                               p.min_disparity, p.max_disparity))
    return out


def _plane_frame(w: int = 160, h: int = 64, shift: float = 9.0, dmin: int = 0,
                 dmax: int = 20) -> bench.Frame:
    p = plane_pair(w, h, shift, seed=3, noise=1.0)
    x = np.arange(w, dtype=np.float32)
    gt = np.tile(np.float32(shift) + 0 * x, (h, 1))         # exact everywhere (no slant)
    return bench.Frame(p.left, p.right, gt, np.ones((h, w), bool), None, dmin, dmax)


def _planted(name: str, fn) -> bench.Method:
    """A method whose timed call is ``fn(frame)``: to check the scoring, not a matcher."""
    def prepare(f: bench.Frame) -> bench.Prepared:
        return bench.Prepared((f,), lambda d: d, None)
    return bench.Method(name, "planted", prepare, fn)


def test_bench_records_have_the_contract_fields(tmp_path: Path) -> None:
    methods = bench.make_methods([DEFAULT_PRESET], use_roi=True)
    try:
        recs = bench.run_dataset("walk256_test", _walker_frames(), methods, 2)
    finally:
        for m in methods:
            m.close()
    names = [r["method"] for r in recs]
    assert names[:5] == ["filterbank", "filterbank+post", "cv2_bm", "cv2_sgbm_3way",
                         "cv2_sgbm_3way+post"]
    assert {r["preset"] for r in recs[:2]} == {DEFAULT_PRESET}
    for r in recs:
        for k in ("method", "preset", "dataset", "width", "height", "ms_median", "bad1",
                  "bad2", "mae_px", "missing_pct", "fps", "ms_ratio_vs_sgbm", "valid_px"):
            assert k in r, k
        assert 0.0 <= r["bad2"] <= r["bad1"] <= 100.0
        assert r["missing_pct"] <= r["bad2"] + 1e-9        # missing counts as bad
        assert r["ms_median"] > 0 and r["deterministic"] and r["finite_or_nan"]
    by = {r["method"]: r for r in recs}
    assert by["cv2_sgbm_3way"]["ms_ratio_vs_sgbm"] == 1.0
    assert by["cv2_sgbm_3way+post"]["ms_ratio_vs_sgbm_post"] == 1.0
    # a post row shares its raw row's calls: it costs at least as much, post steps timed
    for raw in ("filterbank", "cv2_sgbm_3way"):
        post = by[raw + "+post"]
        assert post["ms_median"] >= by[raw]["ms_median"]
        assert "stage_post_fill_holes_ms" in post and post["missing_pct"] <= 1.0
    assert by["filterbank+post"]["bad2"] < 20.0  # small 96x96 walker: SGBM_3WAY ~16 %
    bench.plot(recs, str(tmp_path / "p.png"))
    assert (tmp_path / "p.png").stat().st_size > 1000
    from common.bench import write_report
    write_report(tmp_path / "b.json", recs, bench="stereo")
    assert json.loads((tmp_path / "b.json").read_text())["results"][0]["method"] == "filterbank"


def test_every_method_is_scored_on_the_same_pixels() -> None:
    frames = _walker_frames()
    methods = bench.make_methods([DEFAULT_PRESET], use_roi=True)
    methods.append(_planted("nan", lambda f: np.full(f.gt.shape, np.nan, np.float32)))
    try:
        recs = bench.run_dataset("walk256_test", frames, methods, 1)
    finally:
        for m in methods:
            m.close()
    expected = sum(int(bench.scored_pixels(f).sum()) for f in frames)
    assert expected > 0
    assert {r["valid_px"] for r in recs} == {expected}
    # the unmatchable band is out of the set for every method alike
    for f in frames:
        band = bench.unmatchable_band(f.gt.shape[1], f.dmin, f.dmax)
        assert not bench.scored_pixels(f)[:, band].any()


def test_band_is_the_columns_whose_partner_can_leave_the_image() -> None:
    band = bench.unmatchable_band(100, -5, 12)
    np.testing.assert_array_equal(np.flatnonzero(~band), np.arange(12, 95))
    assert not bench.unmatchable_band(50, -3, -1)[:47].any()     # negative range: right band
    assert bench.unmatchable_band(50, -3, -1)[47:].all()


def test_a_method_that_returns_nothing_is_100_percent_bad() -> None:
    f = _plane_frame()
    recs = bench.run_dataset("realtex_test", [f, f], [
        _planted("nan", lambda f: np.full(f.gt.shape, np.nan, np.float32)),
        _planted("truth_in_band_only", lambda f: np.where(
            bench.unmatchable_band(f.gt.shape[1], f.dmin, f.dmax)[None, :], f.gt, np.nan)),
        _planted("truth", lambda f: f.gt.copy()),
        _planted("off_by_1.5", lambda f: f.gt + np.float32(1.5))], 1)
    nan, band_only, truth, off = recs
    assert nan["bad1"] == nan["bad2"] == nan["missing_pct"] == 100.0
    assert nan["mae_px"] is None
    assert band_only["bad2"] == 100.0              # estimates in the band earn nothing
    assert truth["bad2"] == truth["bad1"] == truth["missing_pct"] == 0.0
    assert truth["mae_px"] == 0.0
    assert off["bad1"] == 100.0 and off["bad2"] == 0.0
    assert off["mae_px"] == pytest.approx(1.5)


def test_score_counts_missing_as_bad() -> None:
    gt = np.full((4, 8), 2.0, np.float32)
    f = bench.Frame(gt, gt, gt, np.ones((4, 8), bool), None, 0, 4)
    d = gt.copy()
    d[0, 4:6] = np.nan
    d[1, 4] = 3.5
    d[1, 5] = 5.0
    d[:, :4] = 50.0                       # in the band: not scored
    s = bench.Score()
    s.add(d, f)
    r = s.fields()
    assert r["valid_px"] == 16
    assert r["missing_pct"] == pytest.approx(12.5)
    assert r["bad1"] == pytest.approx(25.0) and r["bad2"] == pytest.approx(18.75)
    assert r["mae_px"] == pytest.approx(4.5 / 14)


def test_occluded_pixels_are_scored_apart() -> None:
    h, w = 8, 40
    gt = np.full((h, w), 3.0, np.float32)
    occ = np.zeros((h, w), bool)
    occ[:, 20:30] = True
    f = bench.Frame(gt, gt, gt, ~occ, None, 0, 4, valid_all=np.ones((h, w), bool))
    d = gt.copy()
    d[occ] = np.nan
    s = bench.Score()
    s.add(d, f)
    r = s.fields()
    assert r["bad2"] == r["bad2_nonocc"] == 0.0
    assert r["bad2_all"] == pytest.approx(100.0 * occ.sum() / (h * (w - 4)))


def test_cv2_gets_dmin_and_the_range_rounded_up_to_16() -> None:
    for lo, hi in ((-31, 2), (0, 64), (-5, -5), (3, 40), (0, 15), (0, 16)):
        mind, num = bench.cv2_range(lo, hi)
        assert mind == lo and num % 16 == 0 and mind + num - 1 >= hi
        assert num - (hi - lo + 1) < 16                       # rounded up, not further
    f = _plane_frame(dmin=3, dmax=40)
    for kind in ("sgbm", "bm"):
        prep = bench.cv2_method(kind).prepare(f)
        m, left, right = prep.args
        assert m.getMinDisparity() == 3 and m.getNumDisparities() == 48
        # inputs are converted before the clock starts
        assert left.dtype == right.dtype == np.uint8
        assert left.ndim == (2 if kind == "bm" else 3) and left.flags.c_contiguous


def test_float_and_nan_inputs_are_converted_before_timing() -> None:
    f = _plane_frame()
    bad = f.left.astype(np.float64)
    bad[5, 5] = np.nan
    g = bench.Frame(bad, f.right.astype(np.float32), f.gt, f.valid, None, f.dmin, f.dmax)
    for m in (bench.cv2_method("sgbm"), bench.cv2_method("bm")):
        prep = m.prepare(g)
        assert all(a.dtype == np.uint8 for a in prep.args[1:])
        d = prep.finish(m.call(*prep.args))
        assert d.dtype == np.float32 and d.shape == f.gt.shape and not np.isinf(d).any()
    fb = bench.filterbank_method(DEFAULT_PRESET, use_roi=False)
    try:
        assert fb.prepare(g).args[0].dtype == np.float64    # ours takes floats as they are
    finally:
        fb.close()


@pytest.mark.parametrize("kind", ["sgbm", "bm"])
def test_padding_gives_opencv_the_columns_its_rounding_would_cost(kind: str) -> None:
    # range 0..20 -> 32 disparities: unpadded, OpenCV has nothing before column 32
    f = _plane_frame(w=200, h=80, dmin=0, dmax=20)
    d = bench.cv2_method(kind).prepare(f)
    d = d.finish(bench.cv2_method(kind).call(*d.args))
    cols = slice(20, 34)
    assert np.isfinite(d[8:-8, cols]).mean() > 0.8
    assert np.nanmedian(np.abs(d[8:-8, cols] - 9.0)) < 0.5
    raw = cv2.StereoSGBM_create(0, 32, 5) if kind == "sgbm" else cv2.StereoBM_create(32, 11)
    g = (lambda a: a) if kind == "sgbm" else (lambda a: cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
                                              if a.ndim == 3 else a)
    unpadded = raw.compute(g(f.left), g(f.right))
    assert (unpadded[8:-8, 20:32] < 0).mean() > 0.95        # what the padding recovers


def test_reduced_resolution_sgbm_row_follows_the_presets() -> None:
    for p in PRESETS:
        names = [m.method for m in bench.make_methods([p], use_roi=False)]
        level = bench.reduced_level(p)
        assert any(n.startswith("cv2_sgbm_3way_") for n in names) == (level > 0), p
        for m in bench.make_methods([p], use_roi=False):
            m.close()
    half = bench.cv2_method("sgbm", level=1)
    assert half.method == "cv2_sgbm_3way_half" and half.scale == 0.5
    f = _plane_frame(w=240, h=96, shift=12.0, dmin=0, dmax=24)
    prep = half.prepare(f)
    assert prep.args[1].shape[0] == 48                         # matched at half resolution
    d = prep.finish(half.call(*prep.args))
    assert d.shape == f.gt.shape
    assert np.nanmedian(np.abs(d[8:-8, 30:-8] - 12.0)) < 1.0


def test_splits_are_disjoint() -> None:
    lt, st, _ = bench.walk_split("tune")
    le, se, known = bench.walk_split("eval")
    assert not set(st) & set(se)
    if known:
        assert not set(lt) & set(le)
    with pytest.raises(ConfigError, match="split"):
        bench.walk_split("all")


def test_targets_judge_the_issue_lines() -> None:
    def rec(ds: str, method: str, preset: str, bad2: float, ms: float) -> dict:
        return {"dataset": ds, "method": method, "preset": preset, "bad2": bad2,
                "ms_median": ms, "missing_pct": 0.0, "mae_px": 0.1, "finite_or_nan": True,
                "deterministic": True}
    recs = [rec("realtex_a", "filterbank", "p", 3.0, 50), rec("realtex_a", "cv2_sgbm_3way",
                                                              "default", 4.0, 60),
            rec("walk720_x", "filterbank+post", "p", 1.0, 30),
            rec("walk720_x", "cv2_sgbm_3way+post", "default", 0.9, 80),
            rec("hard_empty", "filterbank", "p", 0.0, 5)]
    goals = {g["target"].split(":")[0]: g["meets_target"] for g in bench.targets(recs, "p")}
    assert goals == {"realtex": True, "walk720": False, "hard cases": True}


def test_bench_main_writes_json_table_and_plot(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    out, fig = tmp_path / "s.json", tmp_path / "s.png"
    rc = bench.main(["--datasets", "walk256", "--frames", "1", "--repeats", "1",
                     "--json", str(out), "--plot", str(fig)])
    assert rc == 0
    rep = json.loads(out.read_text())
    assert rep["split"] == "eval" and rep["commit"] and rep["results"]
    assert {r["dataset"].split("_")[0] for r in rep["results"]} == {"walk256"}
    assert all(r["split"] == "eval" for r in rep["results"])
    assert "cv2_sgbm_3way+post" in capsys.readouterr().out
    assert fig.stat().st_size > 1000
    with pytest.raises(ConfigError, match="dataset group"):
        bench.main(["--datasets", "walk999"])
    with pytest.raises(ConfigError, match="preset"):
        bench.main(["--presets", "nope"])


def test_datasets_of_each_split_are_named_and_disjoint() -> None:
    import argparse

    from common.scene import load_scene
    from common.synthetic import HARD_CASES
    from common.synthetic.realtex import EVAL_PHOTOS, TUNE_PHOTOS
    scene = load_scene(bench._scene_path(None))
    names = {}
    for split in ("eval", "tune"):
        args = argparse.Namespace(split=split, quick=True, frames=None, datasets=None,
                                  no_hard_cases=False, camera=None)
        ds = bench.build_datasets(args, scene)           # lazy: nothing is rendered yet
        looks, _, _ = bench.walk_split(split)
        photos = EVAL_PHOTOS if split == "eval" else TUNE_PHOTOS
        names[split] = [d.name for d in ds]
        assert names[split] == ([f"walk720_{lk}" for lk in looks]
                                + [f"walk256_{lk}" for lk in looks]
                                + [f"realtex_{p}" for p in photos[:2]]
                                + [f"hard_{c}" for c in HARD_CASES])
        assert all(d.roi == (not d.name.startswith("realtex_")) for d in ds)
    walk_and_photos = [n for n in names["eval"] if not n.startswith("hard_")]
    if bench.looks_module() is not None:
        assert not set(walk_and_photos) & set(names["tune"])
    else:
        assert not {n for n in walk_and_photos if n.startswith("realtex_")} & set(names["tune"])


@pytest.mark.parametrize("level", [0, 1])
def test_opencv_is_not_called_where_it_would_crash(level: int) -> None:
    # OpenCV 4.x SGBM_3WAY segfaults on a 15 px wide image with range -3..12 (the 'tiny'
    # hard case at half resolution): such rows get no estimate, and the process lives on
    rng = np.random.default_rng(0)
    for h, w, lo, hi in ((7, 9, -31, 2), (8, 30, -3, 12), (4, 15, -3, 12)):
        img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        f = bench.Frame(img, img, np.zeros((h, w), np.float32), np.ones((h, w), bool), None,
                        lo, hi)
        for kind in ("sgbm", "bm"):
            m = bench.cv2_method(kind, level=level)
            prep = m.prepare(f)
            d = prep.finish(m.call(*prep.args))
            assert d.shape == (h, w) and np.isnan(d).all()
    assert bench.opencv_fits(200, 64, 0, 32, 5) and not bench.opencv_fits(15, 8, -3, 16, 5)
