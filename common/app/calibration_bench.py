"""``relief bench calibration``: what a studio calibration is worth in the novel view.

The studio calibration's end-to-end figure. A synthetic studio whose cameras stand off the
scene file's nominal rig (``synthetic://...?board=charuco``: the true cameras are moved by a
few cm and degrees) is calibrated by ``relief calibrate studio`` as a process (or its
``--calib-dir`` is reused). Then the walker is rendered through each pair's *true* physical
left camera, and the renderer's faces are built as the product would build them under three
calibrations: the true cameras, the recovered calibration files, and the scene file's
nominal rig (what an uncalibrated studio would use). Under each, the rectified left image
is what that calibration's rectification makes of the true camera (the walker ray-cast
along the true ray of every rectified pixel, ``seen_through``: no resampling, so the
figures differ by the calibration only), the relief comes from an exact matcher (each
pixel's true surface point found in both true frames and triangulated with that
calibration's rectified cameras), and the faces go through the server's relief renderer
(``render_server.render``). The novel views between the pairs are scored against the
walker's exact render over the object (``common.bench.quality.view_quality``), so the only
difference between the figures is the calibration. Records: ``kind: "calibration_view"``
with ``calibration`` (``true`` / ``recovered`` / ``nominal``), ``azimuth_deg``,
``psnr_db``, ``ssim``, ``width``, ``height``; one ``kind: "calibration_poses"`` per pair
with the recovered pose's error against the truth; and the studio report's cross-pair
figure.
"""

from __future__ import annotations

import dataclasses
import json
import re
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import moderngl
import numpy as np

from capture_client.sources import SourceUri
from capture_client.sources.synthetic_board import board_walk
from common.bench import bench_parser, format_table, write_report
from common.bench.quality import object_region, view_quality
from common.bench.takes import run_relief
from common.camera import PinholeCamera
from common.geometry import StereoRig, load_calibration, simple_rig_cameras
from common.scene import SceneConfig, load_scene
from common.synthetic.groundtruth import walker_for
from render_server.bench import truth_view
from render_server.gl import offscreen_target, release_target
from render_server.render import FaceTexture, ReliefRenderer, face_from_points
from render_server.render.proxy import face_bounds

SCENES = Path(__file__).resolve().parents[1] / "scenes"
#: the walker's instants every view is scored at (the mean over them is reported too: one
#: instant's figure moves by a few tenths of a dB with a sub-pixel shift of the texture grid)
TIMES_S = (0.3, 0.4, 0.5, 0.6, 0.7)


#: ``--quick``: a shorter calibration walk (and fewer views kept per pair)
QUICK_WALK = "&per_pair=14&per_link=8&origin_frames=6"


def board_scene_text(text: str, walk: str = "") -> str:
    """A scene TOML whose synthetic sources show the calibration board (``?board=charuco``
    and the walk parameters ``walk``)."""
    return re.sub(r'"(synthetic://[a-z]+/[a-z]+)"', rf'"\1?board=charuco{walk}"', text)


def true_cameras(scene: SceneConfig) -> dict[str, tuple[PinholeCamera, PinholeCamera]]:
    """Every pair's true cameras, as its synthetic board sources see the studio."""
    return {p.face: (board_walk(scene, p.face, "left", SourceUri.parse(p.left)).camera,
                     board_walk(scene, p.face, "right", SourceUri.parse(p.right)).camera)
            for p in scene.pairs}


def seen_through(rig: StereoRig, true_left: PinholeCamera) -> PinholeCamera:
    """The camera whose pixels are ``rig``'s rectified left pixels and whose rays are the
    true ones: rectified pixel -> (this calibration) physical pixel -> (the truth) world
    ray. This calibration's lens distortion is left out of the rays (it is a fraction of a
    pixel for a calibrated synthetic camera); the relief geometry keeps it."""
    R1 = rig._rectification[0]
    M = rig.rect_left.K @ R1 @ np.linalg.inv(rig.left.K) @ true_left.K @ true_left.R
    _angles, K, R = cv2.RQDecomp3x3(M)[:3]
    signs = np.diag(np.sign(np.diag(K)))  # K with a positive diagonal, R a rotation
    K, R = K @ signs, signs @ R
    if np.linalg.det(R) < 0:
        K, R = -K, -R
    K = K / K[2, 2]
    return PinholeCamera(K=K, R=R, t=-R @ true_left.centre_m, width=rig.left.width,
                         height=rig.left.height)


def _exact_face(rig: StereoRig, true_left: PinholeCamera, true_right: PinholeCamera,
                scene: SceneConfig, time_s: float) -> FaceTexture:
    """The face the product would make of the true frames under ``rig``'s calibration, with
    an exact matcher (module docstring)."""
    walker = walker_for(scene)
    view = walker.render(seen_through(rig, true_left), time_s, noise=False)
    sil = np.asarray(view.silhouette, bool) & np.all(np.isfinite(view.points_m), axis=-1)
    ys, xs = np.nonzero(sil)
    # each pixel's true surface point as both true frames show it, placed where this
    # calibration's rectification puts those two image points, then triangulated with
    # this calibration's rectified cameras: the point an exact matcher gives under it
    surface = np.asarray(view.points_m, np.float64)[ys, xs]
    R1, R2, P1, P2, _ = rig._rectification
    rect = []
    for true_cam, cam, R, P in ((true_left, rig.left, R1, P1), (true_right, rig.right, R2, P2)):
        uv, _z = true_cam.project(surface)
        rect.append(cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist, R=R, P=P)
                    .reshape(-1, 2))
    depth = rig.disparity_to_depth(rect[0][:, 0] - rect[1][:, 0])
    points = np.full(view.points_m.shape, np.nan)
    points[ys, xs] = rig.rect_left.backproject(rect[0], depth)
    face = face_from_points(rig.rect_left, view.color, sil, points, rig.face, scene.box)
    return dataclasses.replace(face, crop=face_bounds(face.texel_heights()).crop)


def rigs_for(scene: SceneConfig, calibration: str, calib_dir: Path | None,
             truth: dict[str, tuple[PinholeCamera, PinholeCamera]]) -> list[StereoRig]:
    """Each pair's rig under ``calibration``: ``true``, ``recovered`` (``calib_dir``) or
    ``nominal`` (the scene file's rig)."""
    w, h = scene.frames.width, scene.frames.height
    rigs = []
    for pair in scene.pairs:
        if calibration == "true":
            left, right = truth[pair.face]
        elif calibration == "recovered":
            assert calib_dir is not None
            left, right, _cid = load_calibration(calib_dir / f"{pair.face}.json", w, h)
        else:
            assert pair.rig is not None
            left, right = simple_rig_cameras(pair.rig, scene.box, w, h)
        rigs.append(StereoRig(face=pair.face, box=scene.box, left=left, right=right,
                              calibration_id=calibration))
    return rigs


def calibrate(scene_path: Path, out_dir: Path, views: int, origin_frames: int = 8
              ) -> dict[str, Any]:
    """``relief calibrate studio`` as a process (its log beside ``out_dir``); its report."""
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    run_relief(["calibrate", "studio", "--scene", str(scene_path), "--out-dir", str(out_dir),
                "--views", str(views), "--origin-frames", str(origin_frames)],
               out_dir.parent / "calibrate.log", timeout_s=1800,
               what="relief calibrate studio")
    return dict(json.loads((out_dir / "report.json").read_text()))


def view_records(scene: SceneConfig, calib_dir: Path, azimuths: Sequence[float],
                 times_s: Sequence[float] = TIMES_S,
                 calibrations: Sequence[str] = ("true", "recovered", "nominal")
                 ) -> list[dict[str, Any]]:
    """One ``calibration_view`` record per calibration, azimuth and instant, and one with
    ``time_s: "mean"`` (PSNR and SSIM averaged over the instants) per calibration and
    azimuth."""
    w, h = scene.frames.width, scene.frames.height
    truth = true_cameras(scene)
    walker = walker_for(scene)
    ctx = moderngl.create_standalone_context(backend="egl")
    fbo = offscreen_target(ctx, w, h)
    fbo.use()
    renderer = ReliefRenderer(ctx, w, h, scene.box, background=scene.background.plate_bgr)
    records: list[dict[str, Any]] = []
    try:
        for t in times_s:
            views = {az: truth_view(scene, walker, az, (w, h), t) for az in azimuths}
            for calibration in calibrations:
                rigs = rigs_for(scene, calibration, calib_dir, truth)
                renderer.set_faces([_exact_face(rig, *truth[rig.face], scene, t)
                                    for rig in rigs])
                for az in azimuths:
                    view, sil, gt = views[az]
                    renderer.render(view)
                    ours = renderer.read_rgb()[..., ::-1].copy()
                    q = view_quality(ours, gt, object_region(sil, renderer.read_depth_m()))
                    records.append({"kind": "calibration_view", "calibration": calibration,
                                    "azimuth_deg": az, "time_s": t, "width": w, "height": h,
                                    "region": "object", "psnr_db": q.psnr_db, "ssim": q.ssim,
                                    "region_px": q.region_px})
    finally:
        renderer.release()
        release_target(fbo)
        ctx.release()
    for calibration in calibrations:
        for az in azimuths:
            mine = [r for r in records if r["calibration"] == calibration
                    and r["azimuth_deg"] == az]
            records.append({"kind": "calibration_view", "calibration": calibration,
                            "azimuth_deg": az, "time_s": "mean", "width": w, "height": h,
                            "region": "object",
                            "psnr_db": float(np.mean([r["psnr_db"] for r in mine])),
                            "ssim": float(np.mean([r["ssim"] for r in mine])),
                            "region_px": int(np.mean([r["region_px"] for r in mine]))})
    return records


def pose_records(report: dict[str, Any]) -> list[dict[str, Any]]:
    out = []
    for face, p in report["pairs"].items():
        t = p.get("truth", {})
        out.append({"kind": "calibration_poses", "pair": face, "rms_px": p["rms_px"],
                    "views": p["views"], "position_error_mm": t.get("position_error_mm"),
                    "rotation_error_deg": t.get("rotation_error_deg"),
                    "position_sigma_mm": p["position_sigma_mm"],
                    "rotation_sigma_deg": p["rotation_sigma_deg"],
                    "cross_pair_mm_p95": report["cross_pair_mm_p95"]})
    return out


def main(argv: Sequence[str]) -> int:
    parser = bench_parser("calibration", __doc__,
                          quick="a shorter calibration walk, 12 views per pair, one instant")
    parser.add_argument("--scene", type=Path, default=SCENES / "four_pairs.toml",
                        help="a synthetic scene; its sources are switched to the board")
    parser.add_argument("--calib-dir", type=Path, default=None,
                        help="reuse this relief calibrate studio output (else calibrate now)")
    parser.add_argument("--views", type=int, default=20, help="board views per pair")
    parser.add_argument("--azimuth", type=float, action="append", default=None,
                        help="novel-view azimuth (deg); repeatable (default 45)")
    args = parser.parse_args(list(argv))
    azimuths = args.azimuth or [45.0]
    with tempfile.TemporaryDirectory(prefix="relief-calbench-") as tmp:
        work = Path(tmp)
        text = board_scene_text(args.scene.read_text(encoding="utf-8"),
                                QUICK_WALK if args.quick else "")
        scene_path = work / "scene.toml"
        scene_path.write_text(text, encoding="utf-8")
        scene = load_scene(scene_path)
        calib_dir = args.calib_dir
        if calib_dir is None:
            calib_dir = work / "calibration"
            report = calibrate(scene_path, calib_dir, 12 if args.quick else args.views,
                               origin_frames=6 if args.quick else 8)
        else:
            report = dict(json.loads((calib_dir / "report.json").read_text()))
        results = pose_records(report)
        views = view_records(scene, calib_dir, azimuths,
                             times_s=(TIMES_S[2],) if args.quick else TIMES_S)
        results += views
    print(format_table([r for r in results if r["kind"] == "calibration_poses"],
                       ["pair", "views", "rms_px", "position_error_mm", "rotation_error_deg",
                        "position_sigma_mm", "rotation_sigma_deg"]))
    print()
    print(format_table(views, ["calibration", "azimuth_deg", "time_s", "width", "height",
                               "psnr_db", "ssim"]))
    print(f"cross-pair p95 {report['cross_pair_mm_p95']:.2f} mm")
    write_report(args.json, results, bench="calibration", scene=str(args.scene),
                 cross_pair_mm_p95=report["cross_pair_mm_p95"])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
