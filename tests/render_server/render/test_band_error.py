"""The render bench's depth error in the band inside the silhouette (render_server.bench):
a known disparity error planted in the band, and only there, is what it reports."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from common.geometry import StereoRig
from common.scene import load_scene
from render_server.bench import band_error, band_fields, facing
from render_server.render import FaceTexture, orbit_camera

SCENE = Path(__file__).resolve().parents[3] / "common" / "scenes" / "four_pairs.toml"


@pytest.fixture(scope="module")
def rig_and_faces() -> tuple[StereoRig, FaceTexture, FaceTexture, np.ndarray]:
    scene = load_scene(SCENE)
    rig = StereoRig.from_pair(scene.pair("front"), scene, size=(160, 128))
    cam = rig.rect_left
    sil = np.zeros((cam.height, cam.width), np.uint8)
    cv2.ellipse(sil, (80, 64), (30, 40), 0, 0, 360, 1, -1)
    sil_b = sil.astype(bool)
    dist = cv2.distanceTransform(sil, cv2.DIST_L2, 5)
    # the truth: a slanted surface, given as disparity and turned into relief heights
    xs = np.arange(cam.width, dtype=np.float64)[None, :]
    d_true = np.broadcast_to(rig.depth_to_disparity(3.4) + 0.02 * (xs - 80),
                             sil.shape).copy()
    d_true[~sil_b] = np.nan
    # the estimate: 0.3 px nearer in the outer 3 px of the band, 1 px farther deeper inside
    # (outside the 8 px band: must not count), one band pixel without an estimate
    d_est = d_true + np.where(dist <= 3, 0.3, np.where(dist > 8, -1.0, 0.0))
    hole = (64, 80 - 29)
    assert sil_b[hole] and dist[hole] <= 8
    d_est[hole] = np.nan
    color = np.zeros((cam.height, cam.width, 3), np.uint8)

    def face(d: np.ndarray) -> FaceTexture:
        return FaceTexture(camera=cam, color=color, alpha=sil_b,
                           height01=rig.disparity_to_height(d), face="front", box=scene.box)
    return rig, face(d_true), face(d_est), dist


def test_band_error_is_the_planted_disparity_error(rig_and_faces) -> None:  # type: ignore[no-untyped-def]
    rig, truth, est, dist = rig_and_faces
    b = band_error(rig, truth, est)
    sil = np.asarray(truth.alpha)
    band = sil & (dist <= 8)
    assert b.band_px == int(band.sum())
    assert b.missing == 1
    outer = int((sil & (dist <= 3)).sum())
    # 0.3 px where planted, 0 in the rest of the band (heights are float32: ~1e-4 px)
    assert np.count_nonzero(np.abs(b.errors_px - 0.3) < 2e-3) == outer - 1
    assert np.count_nonzero(np.abs(b.errors_px) < 2e-3) == b.band_px - outer
    f = band_fields([b])
    assert f["band_bias_px"] == pytest.approx(0.3 * (outer - 1) / (b.band_px - 1), abs=1e-3)
    assert f["band_missing_pct"] == pytest.approx(100.0 / b.band_px)
    # the same face twice pools its pixels: the same median, bias and missing share
    f2 = band_fields([b, b])
    assert f2["band_err_px"] == pytest.approx(f["band_err_px"])
    assert f2["band_missing_pct"] == pytest.approx(f["band_missing_pct"])


def test_facing_faces_are_the_ones_on_the_viewers_side(rig_and_faces) -> None:  # type: ignore[no-untyped-def]
    rig, truth, _, _ = rig_and_faces
    scene = load_scene(SCENE)
    cam = truth.camera
    assert facing(orbit_camera(scene.box, 0.0, 0.0, 3.5, 64, 64, 50.0), cam)
    assert facing(orbit_camera(scene.box, 60.0, 0.0, 3.5, 64, 64, 50.0), cam)
    assert not facing(orbit_camera(scene.box, 180.0, 0.0, 3.5, 64, 64, 50.0), cam)
    # a pair seen exactly side-on colors nothing (its axis at 90 deg, cos ~ 1e-16)
    assert not facing(orbit_camera(scene.box, 90.0, 0.0, 3.5, 64, 64, 50.0), cam)
    assert band_fields([])["band_err_px"] is None


def test_depth_oracles_take_away_the_part_of_the_error_they_name(rig_and_faces) -> None:  # type: ignore[no-untyped-def]
    """``relief bench render --depth-oracles``: true heights everywhere (the estimate's
    silhouette kept), every face but one, and only the errors above a threshold (the planted
    0.3 px ring and 1 px core: above 0.5 px only the core goes back, above 0.2 px both)."""
    import dataclasses

    from render_server.bench import ORACLE_PX, oracle_sets
    rig, truth, est, dist = rig_and_faces
    other = dataclasses.replace(est, face="left")
    rigs, truths = {"front": rig, "left": rig}, {"front": truth, "left": truth}
    sets = dict(oracle_sets(rigs, truths, [est, other]))
    assert list(sets) == ["true heights", "estimated: front", "estimated: left",
                          *(f"error > {px:g} px: true" for px in ORACLE_PX)]
    sil = np.asarray(truth.alpha)
    hole = ~np.isfinite(est.height01) & sil
    for f in sets["true heights"]:
        np.testing.assert_array_equal(f.height01[sil & ~hole], truth.height01[sil & ~hole])
        assert f.alpha is est.alpha and f.color is est.color
    front, left = sets["estimated: front"]
    assert front is est
    np.testing.assert_array_equal(left.height01[sil], truth.height01[sil])
    ring, core = sil & (dist <= 3), sil & (dist > 8)
    for name, back in (("error > 0.5 px: true", core), ("error > 0.2 px: true", ring | core)):
        f = sets[name][0]
        np.testing.assert_array_equal(f.height01[back & ~hole], truth.height01[back & ~hole])
        keep = sil & ~back
        np.testing.assert_array_equal(f.height01[keep], est.height01[keep])
