"""`relief depth` on image files, and the stereo bench's records, scoring and plot on a
tiny dataset (the full bench is `relief bench stereo`)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture_client.stereo import bench
from capture_client.stereo.cli import main as depth_main
from capture_client.stereo.testpairs import plane_pair, walker_pair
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


class _NullBar:
    def update(self, n: int) -> None:
        pass


def _frames() -> list[bench.Frame]:
    out = []
    for t in (0.2, 0.6):
        p = walker_pair(96, 96, t, seed=2)
        out.append(bench.Frame(p.left, p.right, p.disparity_gt, p.valid, p.silhouette,
                               p.min_disparity, p.max_disparity))
    return out


def test_bench_records_have_the_contract_fields(tmp_path: Path) -> None:
    methods = ["filterbank:fast", "filterbank:balanced+post", "cv2_bm", "cv2_sgbm_3way"]
    recs = bench.run_dataset("walk256_test", _frames(), methods, 1, True, _NullBar())
    assert [r["method"] for r in recs] == ["filterbank", "filterbank", "cv2_bm",
                                           "cv2_sgbm_3way"]
    for r in recs:
        for k in ("method", "preset", "dataset", "width", "height", "ms_median", "bad1",
                  "bad2", "mae_px", "missing_pct", "fps", "ms_ratio_vs_sgbm"):
            assert k in r, k
        assert 0.0 <= r["bad2"] <= r["bad1"] <= 100.0
        assert r["missing_pct"] <= r["bad2"] + 1e-9        # missing counts as bad
    ours = recs[0]
    assert ours["stage_filters_ms"] > 0 and ours["stage_cost_ms"] > 0
    assert recs[1]["missing_pct"] == 0.0 and "stage_post_fill_holes_ms" in recs[1]
    assert recs[-1]["ms_ratio_vs_sgbm"] == 1.0
    assert recs[1]["bad2"] < 20.0        # small 96x96 walker: SGBM_3WAY gets ~16 %
    bench.plot(recs, str(tmp_path / "p.png"))
    assert (tmp_path / "p.png").stat().st_size > 1000
    from common.bench import write_report
    write_report(tmp_path / "b.json", recs, bench="stereo")
    assert json.loads((tmp_path / "b.json").read_text())["results"][0]["method"] == "filterbank"


def test_score_counts_missing_as_bad() -> None:
    gt = np.full((4, 4), 2.0, np.float32)
    f = bench.Frame(gt, gt, gt, np.ones((4, 4), bool), None, 0, 4)
    d = gt.copy()
    d[0, :2] = np.nan
    d[1, 0] = 3.5
    d[1, 1] = 5.0
    s = bench.Score()
    s.add(d, f)
    r = s.fields()
    assert r["missing_pct"] == pytest.approx(12.5)
    assert r["bad1"] == pytest.approx(25.0) and r["bad2"] == pytest.approx(18.75)
    assert r["mae_px"] == pytest.approx(4.5 / 14)


def test_cv2_range_covers_the_scene_range() -> None:
    for lo, hi in ((-31, 2), (0, 64), (-5, -5), (3, 40)):
        mind, num = bench._cv2_range(lo, hi)
        assert num % 16 == 0 and mind <= lo and mind + num - 1 >= hi
