"""``relief bench render`` pieces: a phantom scored over the object region, the faces it
renders (ground truth and the client's real path), and the quality a known-good render of
the walker must keep (the region and the metric themselves: tests/common/test_bench_quality.py)."""

from __future__ import annotations

import dataclasses
from functools import lru_cache
from pathlib import Path

import moderngl
import numpy as np
import pytest
from guard_figures import GUARDS, true_relief_quality

from common.bench.quality import object_region, view_quality
from common.errors import ReliefError
from common.scene import SceneConfig, load_scene
from common.synthetic.groundtruth import walker_for
from render_server.bench import (
    SCENES,
    estimated_faces,
    ground_truth_faces,
    quality_instant,
    record_estimated,
    truth_view,
)
from render_server.render import ReliefRenderer, offscreen_target


@lru_cache(maxsize=1)
def _scene() -> SceneConfig:
    return load_scene(SCENES / "four_pairs.toml")


@pytest.mark.gl
def test_a_phantom_drawn_outside_the_silhouette_is_scored(gl_ctx: moderngl.Context) -> None:
    """Faces whose silhouettes are 3 px too wide draw the walker fatter than it is: those
    pixels lie outside the true silhouette, and the object region counts them (with the
    plate they should show), so the score drops against the faithful faces' render."""
    import cv2
    scene = _scene()
    w, h = 192, 160
    faces = ground_truth_faces(scene, (w, h), 0.5)
    kernel = np.ones((7, 7), np.uint8)
    fat = []
    for f in faces:
        alpha = cv2.dilate(np.asarray(f.alpha, np.uint8), kernel).astype(bool)
        grown = cv2.dilate(np.nan_to_num(f.height01, nan=-1.0), kernel)
        height = np.where(np.isfinite(f.height01), f.height01, grown).astype(np.float32)
        fat.append(dataclasses.replace(f, alpha=alpha, height01=np.where(alpha, height, np.nan)
                                       .astype(np.float32), crop=None))
    view, sil, gt = truth_view(scene, walker_for(scene), 45.0, (w, h), 0.5)
    fbo = offscreen_target(gl_ctx, w, h)
    fbo.use()
    r = ReliefRenderer(gl_ctx, w, h, scene.box, background=scene.background.plate_bgr)
    scores = {}
    for name, fs in (("faithful", faces), ("fat", fat)):
        r.set_faces(fs)
        r.render(view)
        ours = r.read_rgb()[..., ::-1].copy()
        depth = r.read_depth_m()
        region = object_region(sil, depth)
        phantom = np.isfinite(depth) & ~sil
        scores[name] = (view_quality(ours, gt, region), phantom.sum(),
                        view_quality(ours, gt, sil).psnr_db)
    r.release()
    fbo.release()
    (good, good_phantom, _), (bad, bad_phantom, bad_on_sil) = scores["faithful"], scores["fat"]
    assert bad_phantom > 4 * max(good_phantom, 50)
    assert bad.region_px >= int(sil.sum()) + bad_phantom
    # the phantom costs: scored over the silhouette only, most of that cost would be hidden
    assert bad.psnr_db < good.psnr_db - 2.0
    assert bad.psnr_db < bad_on_sil - 1.0


@pytest.mark.gl
@pytest.mark.parametrize("azimuth_deg", [22.5, 45.0])
def test_true_relief_between_pairs_keeps_its_quality(gl_ctx: moderngl.Context,
                                                     azimuth_deg: float) -> None:
    """The walker's ground-truth relief from every pair seen between two of them, 360x288:
    PSNR and SSIM over the object at their recorded figures with 15 % more error
    (tests/guard_figures.py); the faces facing away from the view carve what the facing
    ones cannot see through."""
    # resampling the inputs alone bounds the PSNR near 29-30 dB at this size; carving with
    # the facing faces only costs 1.4 dB at 22.5 deg, 0.6 dB at 45 (guard_figures.py)
    q = true_relief_quality(gl_ctx, azimuth_deg)
    for figure, value in (("psnr_db", q.psnr_db), ("ssim", q.ssim)):
        guard = GUARDS[f"render_true_{azimuth_deg:g}deg_{figure}"]
        assert guard.holds(value), (figure, q, guard)


def test_ground_truth_faces_carry_their_crop() -> None:
    scene = _scene()
    faces = ground_truth_faces(scene, (96, 80), 0.5)
    assert [f.face for f in faces] == [p.face for p in scene.pairs]
    for f in faces:
        assert f.crop is not None
        x, y, w, h = f.crop
        sil = np.asarray(f.alpha) != 0
        assert sil.sum() > 0 and sil[y:y + h, x:x + w].sum() == sil.sum()
        assert not sil[:, :x].any() and not sil[:y].any()


def test_estimated_faces_come_through_relief_record(tmp_path: Path) -> None:
    """One ``relief record --depth estimated`` process per pair (the client's real path),
    read back and decoded as the server's ingest does: faces in the rectified left cameras
    at the recorded frames' instant, whose silhouettes and relief match the ground truth's
    there (loosely: this is the stereo core's estimate at 192x160). A second call reuses
    the recordings (same scene, size, frames and commit)."""
    scene = _scene()
    size = (192, 160)
    recordings = record_estimated(SCENES / "four_pairs.toml", size, tmp_path)
    assert [p.stem for p in recordings] == [p.face for p in scene.pairs]
    stamps = [p.stat().st_mtime_ns for p in recordings]
    assert record_estimated(SCENES / "four_pairs.toml", size, tmp_path) == recordings
    assert [p.stat().st_mtime_ns for p in recordings] == stamps
    est, time_s = estimated_faces(scene, size, recordings)
    # the last frame of the 5-frame loop recorded at 8 fps: 4 / 8 fps, the bench's instant
    assert time_s == quality_instant() == 0.5
    gt = ground_truth_faces(scene, size, time_s)
    for e, g in zip(est, gt, strict=True):
        assert e.face == g.face
        assert np.allclose(e.camera.K, g.camera.K) and np.allclose(e.camera.R, g.camera.R)
        se, sg = np.asarray(e.alpha) != 0, np.asarray(g.alpha) != 0
        assert (se & sg).sum() / (se | sg).sum() > 0.8
        both = se & sg & np.isfinite(e.height01) & np.isfinite(g.height01)
        assert both.sum() > 0.7 * sg.sum()
        assert np.median(np.abs(e.height01[both] - g.height01[both])) < 0.03
        assert e.crop is not None   # as the wire carries it
    with pytest.raises(ReliefError, match="recorded at 192x160"):
        estimated_faces(scene, (96, 80), recordings)
