"""``relief bench render``: relief renderer speed and novel-view quality against ground truth.

Speed: median ms per frame (after a warm-up, ctx.finish() included) at 256x256 and 720x576
with 1, 4 and 5 faces of the five-pair scene (faces carry their silhouette crop, as the
server's do), on whatever GL the EGL context gets (Mesa llvmpipe on a CPU machine), with
the in-run baseline of the whole-box proxy (proxy='box') beside the tight proxy, and the
process CPU time per frame (less sensitive to a shared machine than wall time). Quality:
PSNR and SSIM over the object's bounding region of novel views at azimuths on and between
the four pairs, against the synthetic walker's exact render of the same virtual camera on
the same plate, with ground-truth relief (depth='gt') and with relief estimated by the
client's chain (matte, stereo core, post-processing, wire codecs; depth='estimated'), each
marched in the input cameras' frusta (projection='frustum', the renderer's way) and, for
ground truth, also as orthographic height fields per face (projection='ortho', DESIGN.md
step 9's alternative). Writes the bench JSON, a plot, and a picture grid (ground truth |
ours | error x4) a person can look at.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import moderngl
import numpy as np
from numpy.typing import NDArray

from common import wire
from common.bench import format_table, time_call, write_report
from common.camera import PinholeCamera
from common.cli import summary
from common.geometry import StereoRig, scene_rigs
from common.scene import SceneConfig, load_scene
from render_server.render import (
    FaceTexture,
    ReliefConfig,
    ReliefRenderer,
    face_from_points,
    offscreen_target,
    orbit_camera,
    orthographic_face,
)
from render_server.render.proxy import face_bounds

log = logging.getLogger(__name__)

SCENES = Path(__file__).resolve().parents[1] / "common" / "scenes"


def ground_truth_faces(scene: SceneConfig, size: tuple[int, int], time_s: float
                       ) -> list[FaceTexture]:
    """One face per pair from exact renders through each pair's rectified left camera."""
    from common.groundtruth import walker_for
    walker = walker_for(scene)
    faces = []
    for rig in scene_rigs(scene, size=size):
        v = walker.render(rig.rect_left, time_s, noise=False)
        f = face_from_points(rig.rect_left, v.colour, v.silhouette, v.points_m, rig.face,
                             scene.box)
        faces.append(dataclasses.replace(f, crop=face_bounds(f.texel_heights()).crop))
    return faces


def estimated_faces(scene: SceneConfig, size: tuple[int, int], time_s: float
                    ) -> list[FaceTexture] | None:
    """Faces as the server gets them from the clients: each pair's rendered, rectified
    stereo frame (with sensor noise) through the client's chain — blue-screen matte,
    filter-bank stereo, post-processing, relief height, wire packet — decoded the way the
    ingest does. None when the capture client is not installed. (The bench may use the
    client package; the server itself never imports it.)"""
    try:
        from capture_client.pipeline import PairProcessor, PipelineConfig
        from common.groundtruth import stereo_sample
    except ImportError as exc:
        log.warning("estimated depth skipped: %s", exc)
        return None
    faces = []
    for pair in scene.pairs:
        s = stereo_sample(scene, pair.face, time_s, size=size, noise=True)
        rig: StereoRig = s.rig
        proc = PairProcessor(rig, PipelineConfig())
        try:
            # PairProcessor.process minus rectification (the sample is rectified already)
            proc.matte.fit(s.left)
            matte = proc.matte.apply(s.left)
            sil = np.asarray(matte.silhouette, dtype=bool)
            res = proc.matcher.match_full(s.left, s.right, proc.dmin, proc.dmax, mask=sil)
            disparity = proc.postprocessor(res.disparity, sil).disparity
        finally:
            proc.close()
        h = rig.disparity_to_height(disparity)
        h[~sil] = np.nan
        pkt = wire.FramePacket.from_images(
            pair=pair.face, trigger_index=0, capture_ns=0, send_ns=0,
            calibration_id=rig.calibration_id, bgr=np.ascontiguousarray(matte.object_bgr),
            mask=sil, height01=h, quality=proc.config.jpeg_quality)
        img = wire.parse(pkt.serialize()).decode()  # type: ignore[union-attr]
        faces.append(FaceTexture(camera=rig.rect_left, colour=img.bgr, alpha=img.mask,
                                 height01=img.height01.astype(np.float32, copy=False),
                                 face=pair.face, box=scene.box, crop=img.crop))
    return faces


def _ssim(a: NDArray[np.floating], b: NDArray[np.floating]) -> float:
    """Mean SSIM (Wang et al. 2004, Gaussian 11x11, sigma 1.5) of two grey images 0-255."""
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    blur = lambda x: cv2.GaussianBlur(x, (11, 11), 1.5)  # noqa: E731
    mu_a, mu_b = blur(a), blur(b)
    saa = blur(a * a) - mu_a ** 2
    sbb = blur(b * b) - mu_b ** 2
    sab = blur(a * b) - mu_a * mu_b
    num = (2 * mu_a * mu_b + c1) * (2 * sab + c2)
    den = (mu_a ** 2 + mu_b ** 2 + c1) * (saa + sbb + c2)
    return float(np.mean(num / den))


def view_quality(ours_bgr: NDArray[np.uint8], gt_bgr: NDArray[np.uint8],
                 region: NDArray[np.bool_]) -> tuple[float, float]:
    """(PSNR dB, SSIM) over the bounding rectangle of ``region`` (8 px margin)."""
    ys, xs = np.nonzero(region)
    if len(ys) == 0:
        return float("nan"), float("nan")
    m = 8
    y0, y1 = max(0, ys.min() - m), min(region.shape[0], ys.max() + m + 1)
    x0, x1 = max(0, xs.min() - m), min(region.shape[1], xs.max() + m + 1)
    a = ours_bgr[y0:y1, x0:x1].astype(np.float64)
    b = gt_bgr[y0:y1, x0:x1].astype(np.float64)
    mse = float(np.mean((a - b) ** 2))
    psnr = 99.0 if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)
    ga = cv2.cvtColor(ours_bgr[y0:y1, x0:x1], cv2.COLOR_BGR2GRAY).astype(np.float64)
    gb = cv2.cvtColor(gt_bgr[y0:y1, x0:x1], cv2.COLOR_BGR2GRAY).astype(np.float64)
    return psnr, _ssim(ga, gb)



def _quality_record(ctx: moderngl.Context, r: ReliefRenderer, view: PinholeCamera,
                    sil: NDArray[np.bool_], gt: NDArray[np.uint8], repeats: int,
                    **fields: Any) -> tuple[dict[str, Any], NDArray[np.uint8]]:
    """Render ``view``, score it against the ground truth over the object's region and time
    it: one 'quality' record (``fields`` name the configuration) and the rendered image."""
    ours = _render(r, view)
    covered = np.isfinite(r.read_depth_m())
    psnr, ssim = view_quality(ours, gt, sil | covered)
    ms, _, cpu_ms = _frame_times(ctx, r, view, repeats)
    rec = {"kind": "quality", "width": r.width, "height": r.height, **fields,
           "active_faces": len(r.active_faces(view)), "proxy": "tight",
           "psnr_db": psnr, "ssim": ssim, "ms_median": ms, "cpu_ms_median": cpu_ms,
           "fps": 1e3 / ms,
           "coverage_iou": float((sil & covered).sum() / max(1, (sil | covered).sum()))}
    return rec, ours

def _render(renderer: ReliefRenderer, view: Any) -> NDArray[np.uint8]:
    renderer.render(view)
    return renderer.read_rgb()[..., ::-1].copy()


def _frame_times(ctx: moderngl.Context, r: ReliefRenderer, view: Any, repeats: int
                 ) -> tuple[float, float, float]:
    """(median wall ms, spread ms, median process-CPU ms) of one rendered frame."""
    def frame() -> None:
        r.render(view)
        ctx.finish()

    ms, spread = time_call(frame, repeats=repeats, warmup=2)
    cpu = []
    for _ in range(max(1, repeats // 2)):
        c0 = time.process_time()
        frame()
        cpu.append((time.process_time() - c0) * 1e3)
    return ms, spread, float(np.median(cpu))


def speed_records(ctx: moderngl.Context, scene5: SceneConfig, in_size: tuple[int, int],
                  sizes: list[tuple[int, int]], counts: list[int], repeats: int,
                  time_s: float = 0.5, scales: Sequence[float] = (0.75, 0.5)
                  ) -> list[dict[str, Any]]:
    from common.groundtruth import walker_for
    faces = ground_truth_faces(scene5, in_size, time_s)
    walker = walker_for(scene5)
    plate = np.array(scene5.background.plate_bgr, np.uint8)
    az, el = 30.0, 20.0
    out = []
    for w, h in sizes:
        fbo = offscreen_target(ctx, w, h)
        fbo.use()
        # 30 deg azimuth, 20 deg up: front, right and (with 5 faces) top are marched
        view = orbit_camera(scene5.box, az, el, 3.5, w, h, 50.0)
        truth = walker.render(view, time_s, noise=False)
        gt = np.where(truth.silhouette[..., None], truth.colour, plate).astype(np.uint8)
        largest = (w, h) == max(sizes)
        # (proxy, render_scale): the whole-box proxy and the scaled renders as in-run
        # comparisons at the largest size
        variants = [("tight", 1.0)] + ([("box", 1.0)] + [("tight", s) for s in scales]
                                        if largest else [])
        full: dict[int, NDArray[np.uint8]] = {}
        for proxy, scale in variants:
            r = ReliefRenderer(ctx, w, h, scene5.box, background=scene5.background.plate_bgr,
                               config=ReliefConfig(proxy=proxy, render_scale=scale))
            for n in counts:
                r.set_faces(faces[:n])
                ours = _render(r, view)
                region = truth.silhouette | np.isfinite(r.read_depth_m())
                psnr, ssim = view_quality(ours, gt, region)
                if proxy == "tight" and scale == 1.0:
                    full[n] = ours
                psnr_full = view_quality(ours, full[n], region)[0] if n in full else \
                    float("nan")
                ms, spread, cpu_ms = _frame_times(ctx, r, view, repeats)
                t0 = time.perf_counter()
                r.update_face(faces[0])
                upload_ms = (time.perf_counter() - t0) * 1e3
                out.append({"kind": "speed", "width": w, "height": h, "faces": n,
                            "active_faces": len(r.active_faces(view)), "proxy": proxy,
                            "render_scale": scale, "psnr_vs_full_db": psnr_full,
                            "projection": "frustum", "azimuth_deg": az, "elevation_deg": el,
                            "depth": "gt", "psnr_db": psnr, "ssim": ssim, "ms_median": ms,
                            "ms_spread": spread, "cpu_ms_median": cpu_ms, "fps": 1e3 / ms,
                            "upload_ms_per_face": upload_ms,
                            "gl_renderer": ctx.info["GL_RENDERER"]})
            r.release()
        fbo.release()
    return out


def quality_records(ctx: moderngl.Context, scene4: SceneConfig, size: tuple[int, int],
                    azimuths: list[float], time_s: float, estimated: bool, repeats: int = 3,
                    scales: Sequence[float] = (0.75, 0.5)
                    ) -> tuple[list[dict[str, Any]], list[NDArray[np.uint8]]]:
    from common.groundtruth import walker_for
    w, h = size
    walker = walker_for(scene4)
    plate = np.array(scene4.background.plate_bgr, np.uint8)
    fbo = offscreen_target(ctx, w, h)
    fbo.use()
    r = ReliefRenderer(ctx, w, h, scene4.box, background=scene4.background.plate_bgr)
    gt_faces = ground_truth_faces(scene4, size, time_s)
    t0 = time.perf_counter()
    ortho = [orthographic_face(f) for f in gt_faces]
    ortho_ms = (time.perf_counter() - t0) * 1e3 / len(gt_faces)
    sets: list[tuple[str, str, list[FaceTexture]]] = [("gt", "frustum", gt_faces),
                                                       ("gt", "ortho", ortho)]
    if estimated:
        est = estimated_faces(scene4, size, time_s)
        if est is not None:
            sets.append(("estimated", "frustum", est))
    truths = {}
    for az in azimuths:
        view = orbit_camera(scene4.box, az, 0.0, 3.5, w, h, 50.0)
        truth = walker.render(view, time_s, noise=False)
        truths[az] = (view, truth.silhouette,
                      np.where(truth.silhouette[..., None], truth.colour, plate).astype(np.uint8))
    records, rows = [], []
    for depth, projection, faces in sets:
        r.set_faces(faces)
        for az in azimuths:
            view, sil, gt = truths[az]
            rec, ours = _quality_record(ctx, r, view, sil, gt, repeats, faces=len(faces),
                                        render_scale=1.0, projection=projection,
                                        azimuth_deg=az, depth=depth,
                                        convert_ms_per_face=ortho_ms
                                        if projection == "ortho" else 0.0)
            records.append(rec)
            psnr = rec["psnr_db"]
            err = np.clip(np.abs(ours.astype(int) - gt.astype(int)) * 4, 0, 255).astype(np.uint8)
            row = np.concatenate([gt, ours, err], axis=1)
            cv2.putText(row, f"{depth} {projection} az {az:g}: {psnr:.1f} dB", (6, 18),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
            cv2.putText(row, "ground truth | ours | error x4", (6, h - 8),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.4, (200, 200, 200), 1, cv2.LINE_AA)
            rows.append(row)
    r.release()
    # render_scale: ground-truth relief drawn smaller and upscaled, against the same truth
    for scale in scales:
        r = ReliefRenderer(ctx, w, h, scene4.box, background=scene4.background.plate_bgr,
                           config=ReliefConfig(render_scale=scale))
        r.set_faces(gt_faces)
        for az in azimuths:
            view, sil, gt = truths[az]
            rec, _ = _quality_record(ctx, r, view, sil, gt, repeats, faces=len(gt_faces),
                                     render_scale=scale, projection="frustum",
                                     azimuth_deg=az, depth="gt", convert_ms_per_face=0.0)
            records.append(rec)
        r.release()
    fbo.release()
    return records, rows


def _plot(path: Path, results: list[dict[str, Any]]) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    speed = [x for x in results if x["kind"] == "speed"]
    labels = [f"{x['width']}x{x['height']}\n{x['faces']} f {x['proxy']}"
              f"{'' if x.get('render_scale', 1.0) == 1.0 else ' x' + str(x['render_scale'])}"
              for x in speed]
    a.bar(range(len(speed)), [x["fps"] for x in speed],
          color=["C0" if x["proxy"] == "tight" else "C7" for x in speed])
    a.axhline(25, color="r", ls="--", label="25 fps target")
    a.set_xticks(range(len(speed)), labels, fontsize=7)
    a.set_ylabel("fps")
    a.set_title(f"render speed ({speed[0]['gl_renderer'][:24] if speed else ''})")
    a.legend()
    for depth, projection in (("gt", "frustum"), ("gt", "ortho"), ("estimated", "frustum")):
        q = [x for x in results if x["kind"] == "quality" and x["depth"] == depth
             and x["projection"] == projection]
        if q:
            b.plot([x["azimuth_deg"] for x in q], [x["psnr_db"] for x in q], "o-",
                   label=f"{depth} relief, {projection}")
    b.axhline(30, color="r", ls="--", label="30 dB target")
    b.set_xlabel("view azimuth (deg; pairs at 0 and 90)")
    b.set_ylabel("PSNR over object region (dB)")
    b.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="relief bench render", description=summary(__doc__))
    ap.add_argument("--json", type=Path, help="write results here")
    ap.add_argument("--plot", type=Path, help="figure: fps per size / faces, PSNR by azimuth")
    ap.add_argument("--grid", type=Path, help="picture grid (default: next to --json)")
    ap.add_argument("--quick", action="store_true", help="smaller inputs, fewer repeats/views")
    ap.add_argument("--no-estimated", action="store_true", help="skip stereo-estimated relief")
    args = ap.parse_args(list(argv))

    ctx = moderngl.create_standalone_context(backend="egl")
    scene5 = load_scene(SCENES / "five_pairs.toml")
    scene4 = load_scene(SCENES / "four_pairs.toml")
    in_size = (360, 288) if args.quick else (720, 576)
    repeats = 5 if args.quick else 15
    results = speed_records(ctx, scene5, in_size, [(256, 256), (720, 576)], [1, 4, 5], repeats)
    azimuths = [0.0, 45.0] if args.quick else [0.0, 22.5, 45.0, 67.5, 90.0]
    q, rows = quality_records(ctx, scene4, (360, 288) if args.quick else (720, 576), azimuths,
                              0.5, not args.no_estimated, repeats=3 if args.quick else 7)
    results += q
    print(format_table([x for x in results if x["kind"] == "speed"],
                       ["width", "height", "faces", "active_faces", "proxy", "render_scale",
                        "ms_median", "cpu_ms_median", "fps", "psnr_db", "psnr_vs_full_db",
                        "upload_ms_per_face"]))
    print()
    print(format_table(q, ["width", "height", "depth", "projection", "render_scale",
                           "azimuth_deg", "psnr_db",
                           "ssim", "coverage_iou", "ms_median", "convert_ms_per_face"]))
    write_report(args.json, results, bench="render", gl_renderer=ctx.info["GL_RENDERER"],
                 quick=args.quick)
    grid_path = args.grid or (args.json.with_name(args.json.stem + "_grid.png")
                              if args.json else None)
    if grid_path is not None and rows:
        grid_path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(grid_path), np.concatenate(rows, axis=0))
    if args.plot:
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        _plot(args.plot, results)
    ctx.release()
    return 0
