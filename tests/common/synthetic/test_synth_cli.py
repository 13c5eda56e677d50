"""`relief synth` writes a complete, self-consistent ground-truth dataset."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.app.cli import main as relief
from common.errors import ReliefError


def test_synth_writes_every_file_of_every_pair(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    assert relief(["synth", "--frames", "2", "--size", "128x96", "--out", str(out),
                   "--no-noise"]) == 0
    calib = json.loads((out / "calibration.json").read_text())
    assert set(calib["pairs"]) == {"front", "right", "back", "left"}
    for face, info in calib["pairs"].items():
        for i in range(2):
            stem = out / face / f"{i:04d}"
            left = cv2.imread(f"{stem}_left.png")
            assert left.shape == (96, 128, 3)
            disp = np.load(f"{stem}_disparity.npy")
            sil = cv2.imread(f"{stem}_silhouette.png", cv2.IMREAD_GRAYSCALE) > 0
            assert disp.dtype == np.float32 and disp.shape == (96, 128)
            assert np.isfinite(disp[sil]).all() and np.isnan(disp[~sil]).all()
            d = disp[sil]
            assert info["min_disparity"] <= d.min() and d.max() <= info["max_disparity"]
            depth = np.load(f"{stem}_depth_mm.npy")
            assert 1000 < np.nanmedian(depth) < 6000   # the rig stands 3.5 m from the box


def test_synth_rejects_bad_options(tmp_path: Path) -> None:
    assert relief(["synth", "--frames", "0", "--out", str(tmp_path)]) == 2
    with pytest.raises(ReliefError, match="720x576"):
        from common.cliargs import parse_size
        parse_size("720-576")
    assert relief(["synth", "--pairs", "middle", "--out", str(tmp_path)]) == 2


def test_synth_writes_a_named_look_through_the_dv_camera(tmp_path: Path) -> None:
    out = tmp_path / "look"
    assert relief(["synth", "--frames", "1", "--size", "128x96", "--out", str(out),
                   "--pairs", "front", "--look", "breton_stripes"]) == 0
    calib = json.loads((out / "calibration.json").read_text())
    assert calib["look"] == "breton_stripes" and calib["camera"] == "dv"
    look = cv2.imread(str(out / "front" / "0000_left.png"))
    plain = tmp_path / "plain"
    assert relief(["synth", "--frames", "1", "--size", "128x96", "--out", str(plain),
                   "--pairs", "front"]) == 0
    assert not np.array_equal(look, cv2.imread(str(plain / "front" / "0000_left.png")))
    np.testing.assert_array_equal(np.load(out / "front" / "0000_disparity.npy"),
                                  np.load(plain / "front" / "0000_disparity.npy"))
