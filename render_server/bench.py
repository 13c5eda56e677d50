"""``relief bench render``: relief renderer speed and novel-view quality against ground truth.

Speed: median ms per frame (after a warm-up, ctx.finish() included) at 256x256 and 720x576
with 1, 4 and 5 faces of the five-pair scene (faces carry their silhouette crop, as the
server's do), on whatever GL the EGL context gets (Mesa llvmpipe on a CPU machine), with
the in-run baseline of the whole-box proxy (proxy='box') beside the tight proxy, and the
process CPU time per frame (less sensitive to a shared machine than wall time). Quality:
PSNR and SSIM of novel views at azimuths on and between the four pairs against the
synthetic walker's exact render of the same virtual camera on the same plate, scored over
the object itself (``region: "object"``: the union of the true silhouette and the pixels
the renderer drew the object on, so both a missed limb and a phantom one count), with the
old figure over that region's bounding rectangle beside it (``psnr_bbox_db``, mostly
plate). With ground-truth relief (depth='gt') and with the relief the product's real path
estimates (depth='estimated'): one recording per pair made by ``relief record --depth
estimated`` as a process (the synthetic cameras' raw frames through the real client: rectify,
matte, stereo core, post-processing, relief, encode; cached per commit), read back with
``common.protocol.tracks`` and decoded as the server's ingest does. The scene is recorded at
8 fps
(the walker does not depend on the rate) so its last frame is the walker at 0.5 s, and every
view (truth, ground-truth and estimated relief) is scored at that instant. Each marched in the input
cameras' frusta (projection='frustum', the renderer's way) and, for ground truth, also as
orthographic height fields per face (projection='ortho', DESIGN.md step 9's alternative).
Beside each estimated-relief view: the depth error of the faces that face it over the band
0-8 px inside their true silhouettes, in disparity px (``band_err_px`` median |error|,
``band_bias_px``, ``band_err_p90_px``, ``band_missing_pct``), so depth and picture sit in one
table.
With ``--depth-oracles``, the views between the pairs are drawn again from the estimated
faces with parts of their depth error taken away (true heights everywhere, on all faces but
one, or wherever the error exceeds 0.1 / 0.2 / 0.5 px; the estimate's silhouette and color
kept), so the table says which part of the depth error the picture pays for.
Writes the bench JSON, a plot, and a picture grid (ground truth | ours | error x4, missed
object red, phantom green) a person can look at.
"""

from __future__ import annotations

import dataclasses
import logging
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import moderngl
import numpy as np
from numpy.typing import NDArray

from common.bench import bench_parser, format_table, time_call, write_report
from common.bench.plots import pyplot, save_figure
from common.bench.quality import object_region, view_quality
from common.bench.takes import record_pairs
from common.bench.timing import cpu_samples_ms
from common.camera import PinholeCamera
from common.errors import ConfigError, ReliefError
from common.geometry import StereoRig, scene_rigs
from common.protocol.tracks import load_track
from common.scene import SceneConfig, load_scene
from render_server.render import (
    FaceTexture,
    ReliefConfig,
    ReliefRenderer,
    face_from_decoded,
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
    from common.synthetic.groundtruth import walker_for
    walker = walker_for(scene)
    faces = []
    for rig in scene_rigs(scene, size=size):
        v = walker.render(rig.rect_left, time_s, noise=False)
        f = face_from_points(rig.rect_left, v.color, v.silhouette, v.points_m, rig.face,
                             scene.box)
        faces.append(dataclasses.replace(f, crop=face_bounds(f.texel_heights()).crop))
    return faces


#: the estimated-relief recordings are made of a copy of the scene run at RECORD_FPS, with a
#: synthetic loop of ESTIMATED_FRAMES frames, so trigger index i is the walker at
#: i / RECORD_FPS: the last frame (4) is 0.5 s, the instant the truth has always been
#: scored at. The client always delivers its last frame (a pending pair is processed, not
#: dropped) and its sync gate lets the third pair through, so frame 4 is in every recording
#: (the walker itself does not depend on the frame rate)
RECORD_FPS = 8.0
ESTIMATED_FRAMES = 5


def quality_instant(trigger_index: int = ESTIMATED_FRAMES - 1) -> float:
    """Synthetic time (s) of ``trigger_index`` in an estimated-relief recording: its camera
    loop is ``ESTIMATED_FRAMES`` long (``relief record --synthetic-frames``) at
    ``RECORD_FPS``, and frame i of it is the walker at i / fps."""
    return (trigger_index % ESTIMATED_FRAMES) / RECORD_FPS


def recording_scene(scene_path: Path, out: Path) -> Path:
    """A copy of the scene TOML whose ``[frames] fps`` is ``RECORD_FPS`` (written to ``out``)."""
    text = scene_path.read_text(encoding="utf-8")
    head, sep, tail = text.partition("[frames]")
    lines = tail.splitlines(keepends=True)
    ix = next((i for i, line in enumerate(lines) if line.split("=")[0].strip() == "fps"), None)
    if not sep or ix is None:
        raise ConfigError("the render bench's scene needs a [frames] fps", file=str(scene_path),
                          key="frames.fps")
    lines[ix] = f"fps = {RECORD_FPS}\n"
    out.write_text(head + sep + "".join(lines), encoding="utf-8")
    if load_scene(out).frames.fps != RECORD_FPS:
        raise ConfigError(f"could not set the frame rate to {RECORD_FPS}", file=str(out),
                          key="frames.fps")
    return out


def record_estimated(scene_path: Path, size: tuple[int, int], work: Path) -> list[Path]:
    """One recording per pair of the scene through the client's real path, made by
    ``relief record --depth estimated`` as a process (``common.bench.takes``), so this bench
    never imports the client: the raw camera frames (sensor noise included), rectify,
    blue-screen matte, stereo core, post-processing, relief height and the wire packet, as
    ``relief client`` makes them, of a copy of the scene at ``RECORD_FPS`` with a synthetic
    loop of ``ESTIMATED_FRAMES``. Kept between runs, keyed by scene, size, frames and commit."""
    scene = load_scene(scene_path)
    folder = work / f"estimated-{size[0]}x{size[1]}"
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    paths = record_pairs(recording_scene(scene_path, folder / "scene.toml"),
                         [pair.face for pair in scene.pairs], folder, frames=ESTIMATED_FRAMES,
                         depth="estimated", size=size, synthetic_frames=ESTIMATED_FRAMES,
                         cache_dir=work / "cache")
    log.info("recordings of %d pairs at %dx%d ready in %.1f s", len(paths), *size,
             time.perf_counter() - t0)
    return paths


def estimated_faces(scene: SceneConfig, size: tuple[int, int], recordings: Sequence[Path]
                    ) -> tuple[list[FaceTexture], float]:
    """Faces as the server gets them from the clients, read back from one recording per
    pair (``record_estimated``): the latest trigger index every recording holds (normally
    the last, ``ESTIMATED_FRAMES - 1``), parsed and decoded as the ingest does
    (``common.protocol.tracks``, ``codecs``) and turned into a face by ``face_from_decoded``,
    as the server's ``FaceCache`` does. Returns the faces and the synthetic instant (s) they
    were captured at."""
    frames = {path: load_track(path).packets() for path in recordings}
    common_ix = set.intersection(*(set(f) for f in frames.values())) if frames else set()
    if not common_ix:
        raise ReliefError("estimated relief: the recordings share no trigger index ("
                          + ", ".join(f"{p.name}: {sorted(f)}" for p, f in frames.items())
                          + "); delete them to record again")
    index = max(common_ix)
    faces = []
    for msgs in frames.values():
        msg = msgs[index]
        rig = StereoRig.from_pair(scene.pair(msg.pair), scene, size=size)
        if (msg.width, msg.height) != (rig.rect_left.width, rig.rect_left.height):
            raise ReliefError(f"estimated relief: pair '{msg.pair}' was recorded at "
                              f"{msg.width}x{msg.height}, the bench renders {size[0]}x{size[1]}")
        faces.append(face_from_decoded(rig.rect_left, msg.decode(), msg.pair, scene.box))
    return faces, quality_instant(index)


#: the band inside a face's true silhouette whose depth error is reported beside each view
BAND_PX = 8.0


@dataclasses.dataclass(frozen=True)
class BandError:
    """Disparity error (px) of a face's estimated relief against the true relief, over the
    band 0-``BAND_PX`` px inside the true silhouette: signed errors of the pixels with both,
    and the band's size. ``missing`` counts band pixels without an estimate."""

    errors_px: NDArray[np.float64]
    band_px: int
    missing: int


def face_disparity(rig: StereoRig, face: FaceTexture) -> NDArray[np.float64]:
    """A face's relief heights (H, W, in ``rig``'s rectified left camera) back to disparity
    through the rig (height -> depth -> disparity), NaN outside its silhouette."""
    h = np.where(np.asarray(face.alpha) != 0, face.height01, np.nan)
    return rig.depth_to_disparity(rig.height_to_depth(h))


def band_error(rig: StereoRig, truth: FaceTexture, estimated: FaceTexture,
               band_px: float = BAND_PX) -> BandError:
    """The estimated face's disparity error in the band inside ``truth``'s silhouette: both
    faces' heights (H, W, in ``rig``'s rectified left camera) back to disparity through the
    rig (height -> depth -> disparity), the estimate's minus the truth's, over the pixels of
    the true silhouette at most ``band_px`` from its outside (distance transform)."""
    sil = np.asarray(truth.alpha) != 0
    dist = cv2.distanceTransform(sil.astype(np.uint8), cv2.DIST_L2, 5)
    band = sil & (dist <= band_px)
    err = face_disparity(rig, estimated) - face_disparity(rig, truth)
    ok = band & np.isfinite(err)
    return BandError(err[ok], int(band.sum()), int((band & ~ok).sum()))


def band_fields(errors: Sequence[BandError]) -> dict[str, float | None]:
    """The record fields of the faces that face a view, pooled: median |error|, mean (bias)
    and 90th percentile of |error| in px, and the band's missing share (%)."""
    e = np.concatenate([b.errors_px for b in errors]) if errors else np.zeros(0)
    n = sum(b.band_px for b in errors)
    if e.size == 0:
        return {"band_err_px": None, "band_bias_px": None, "band_err_p90_px": None,
                "band_missing_pct": 100.0 if n else None}
    return {"band_err_px": float(np.median(np.abs(e))), "band_bias_px": float(np.mean(e)),
            "band_err_p90_px": float(np.percentile(np.abs(e), 90)),
            "band_missing_pct": 100.0 * sum(b.missing for b in errors) / max(1, n)}


#: ``--depth-oracles``: disparity errors (px) above which an oracle puts the truth back
ORACLE_PX = (0.1, 0.2, 0.5)


def with_true_heights(truth: FaceTexture, estimated: FaceTexture,
                      replace: NDArray[np.bool_]) -> FaceTexture:
    """``estimated`` with ``truth``'s relief height where ``replace`` (H, W) is True and the
    truth has one; its silhouette and color stay the estimate's."""
    h = np.where(replace & np.isfinite(truth.height01), truth.height01, estimated.height01)
    return dataclasses.replace(estimated, height01=h.astype(np.float32))


def oracle_sets(rigs: dict[str, StereoRig], truth: dict[str, FaceTexture],
                estimated: Sequence[FaceTexture]
                ) -> list[tuple[str, list[FaceTexture]]]:
    """The estimated faces with part of their depth error taken away, to see which part the
    picture pays for: all of it (true heights, the estimate's silhouette and color), all but
    one face's (``estimated: <face>``), and every error above each of ``ORACLE_PX``."""
    everywhere = {f.face: np.ones(f.height01.shape, bool) for f in estimated}
    err = {f.face: np.abs(face_disparity(rigs[f.face], f)
                          - face_disparity(rigs[f.face], truth[f.face])) for f in estimated}
    sets = [("true heights", [with_true_heights(truth[f.face], f, everywhere[f.face])
                              for f in estimated])]
    for kept in estimated:
        sets.append((f"estimated: {kept.face}",
                     [f if f.face == kept.face else
                      with_true_heights(truth[f.face], f, everywhere[f.face])
                      for f in estimated]))
    for px in ORACLE_PX:
        sets.append((f"error > {px:g} px: true",
                     [with_true_heights(truth[f.face], f, np.nan_to_num(err[f.face]) > px)
                      for f in estimated]))
    return sets


def _oracle_record(name: str, quality: dict[str, Any]) -> dict[str, Any]:
    """A 'depth_oracle' record: the oracle's name and a view's size, azimuth and scores."""
    keys = ("width", "height", "azimuth_deg", "psnr_db", "ssim", "missed_px", "phantom_px")
    return {"kind": "depth_oracle", "oracle": name, **{k: quality[k] for k in keys}}


def facing(view: PinholeCamera, camera: PinholeCamera) -> bool:
    """Whether ``camera`` colors the view: their optical axes less than the renderer's
    ``fade_zero_deg`` apart (beyond it a face's color weight is 0; a pair seen side-on
    colors nothing)."""
    cos_zero = float(np.cos(np.radians(ReliefConfig().fade_zero_deg)))
    return float(np.asarray(view.R)[2] @ np.asarray(camera.R)[2]) > cos_zero


def _scored_view(r: ReliefRenderer, view: PinholeCamera, sil: NDArray[np.bool_],
                 gt: NDArray[np.uint8]) -> tuple[NDArray[np.uint8], Any, NDArray[np.bool_]]:
    """``view`` rendered (BGR), its quality against ``gt`` over the object (the true
    silhouette ``sil`` and the pixels drawn) and the pixels the renderer drew."""
    ours = _render(r, view)
    depth_m = r.read_depth_m()
    return ours, view_quality(ours, gt, object_region(sil, depth_m)), np.isfinite(depth_m)


def _quality_record(ctx: moderngl.Context, r: ReliefRenderer, view: PinholeCamera,
                    sil: NDArray[np.bool_], gt: NDArray[np.uint8], repeats: int,
                    **fields: Any) -> tuple[dict[str, Any], NDArray[np.uint8]]:
    """Render ``view``, score it against the ground truth over the object and time it: one
    'quality' record (``fields`` name the configuration) and the picture-grid row."""
    ours, q, covered = _scored_view(r, view, sil, gt)
    ms, _, cpu_ms = _frame_times(ctx, r, view, repeats)
    rec = {"kind": "quality", "width": r.width, "height": r.height, **fields,
           "active_faces": len(r.active_faces(view)), "proxy": "tight", "region": "object",
           "psnr_db": q.psnr_db, "ssim": q.ssim, "psnr_bbox_db": q.psnr_bbox_db,
           "region_px": q.region_px, "missed_px": int((sil & ~covered).sum()),
           "phantom_px": int((covered & ~sil).sum()), "ms_median": ms, "cpu_ms_median": cpu_ms,
           "fps": 1e3 / ms,
           "coverage_iou": float((sil & covered).sum() / max(1, (sil | covered).sum()))}
    return rec, _grid_row(gt, ours, sil, covered,
                          f"{fields.get('depth')} {fields.get('projection')} az "
                          f"{fields.get('azimuth_deg'):g}: {q.psnr_db:.1f} dB over the object")


def _grid_row(gt: NDArray[np.uint8], ours: NDArray[np.uint8], sil: NDArray[np.bool_],
              covered: NDArray[np.bool_], title: str) -> NDArray[np.uint8]:
    """ground truth | ours | error x4 with the missed object red and the phantom green."""
    err = np.clip(np.abs(ours.astype(int) - gt.astype(int)) * 4, 0, 255).astype(np.uint8)
    err[sil & ~covered] = (0, 0, 255)
    err[covered & ~sil] = (0, 255, 0)
    row = np.concatenate([gt, ours, err], axis=1)
    cv2.putText(row, title, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                cv2.LINE_AA)
    cv2.putText(row, "ground truth | ours | error x4 (missed red, phantom green)",
                (6, gt.shape[0] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (200, 200, 200), 1,
                cv2.LINE_AA)
    return row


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
    return ms, spread, float(np.median(cpu_samples_ms(frame, repeats=max(1, repeats // 2))))


def speed_records(ctx: moderngl.Context, scene5: SceneConfig, in_size: tuple[int, int],
                  sizes: list[tuple[int, int]], counts: list[int], repeats: int,
                  time_s: float = 0.5, scales: Sequence[float] = (0.75, 0.5)
                  ) -> list[dict[str, Any]]:
    from common.synthetic.groundtruth import walker_for
    faces = ground_truth_faces(scene5, in_size, time_s)
    walker = walker_for(scene5)
    az, el = 30.0, 20.0
    out = []
    for w, h in sizes:
        fbo = offscreen_target(ctx, w, h)
        fbo.use()
        # 30 deg azimuth, 20 deg up: front, right and (with 5 faces) top are marched
        view, sil, gt = truth_view(scene5, walker, az, (w, h), time_s, el)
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
                region = object_region(sil, r.read_depth_m())
                q = view_quality(ours, gt, region)
                if proxy == "tight" and scale == 1.0:
                    full[n] = ours
                psnr_full = view_quality(ours, full[n], region).psnr_db if n in full else \
                    float("nan")
                ms, spread, cpu_ms = _frame_times(ctx, r, view, repeats)
                t0 = time.perf_counter()
                r.update_face(faces[0])
                upload_ms = (time.perf_counter() - t0) * 1e3
                out.append({"kind": "speed", "width": w, "height": h, "faces": n,
                            "active_faces": len(r.active_faces(view)), "proxy": proxy,
                            "render_scale": scale, "psnr_vs_full_db": psnr_full,
                            "projection": "frustum", "azimuth_deg": az, "elevation_deg": el,
                            "depth": "gt", "region": "object", "psnr_db": q.psnr_db,
                            "ssim": q.ssim, "psnr_bbox_db": q.psnr_bbox_db, "ms_median": ms,
                            "ms_spread": spread, "cpu_ms_median": cpu_ms, "fps": 1e3 / ms,
                            "upload_ms_per_face": upload_ms,
                            "gl_renderer": ctx.info["GL_RENDERER"]})
            r.release()
        fbo.release()
    return out


def truth_view(scene: SceneConfig, walker: Any, azimuth_deg: float, size: tuple[int, int],
               time_s: float, elevation_deg: float = 0.0
               ) -> tuple[PinholeCamera, NDArray[np.bool_], NDArray[np.uint8]]:
    """The bench's orbit view (``azimuth_deg``, ``elevation_deg``, 3.5 m, 50 deg) and the
    walker's exact render from it at ``time_s``: its silhouette and BGR on the plate."""
    view = orbit_camera(scene.box, azimuth_deg, elevation_deg, 3.5, size[0], size[1], 50.0)
    truth = walker.render(view, time_s, noise=False)
    plate = np.array(scene.background.plate_bgr, np.uint8)
    return view, truth.silhouette, np.where(truth.silhouette[..., None], truth.color,
                                            plate).astype(np.uint8)


def quality_records(ctx: moderngl.Context, scene4: SceneConfig, size: tuple[int, int],
                    azimuths: list[float], time_s: float,
                    estimated: list[FaceTexture] | None, repeats: int = 3,
                    scales: Sequence[float] = (0.75, 0.5), oracles: bool = False
                    ) -> tuple[list[dict[str, Any]], list[NDArray[np.uint8]]]:
    """Novel-view quality at ``time_s`` against the walker's exact render: ground-truth
    faces (frustum and ortho), ``estimated`` faces (``estimated_faces``, captured at
    ``time_s``) when given, and ground truth at each render scale. With ``oracles`` (and
    estimated faces), records of kind 'depth_oracle' for the views between the pairs: the
    estimated faces' own and each of ``oracle_sets``."""
    from common.synthetic.groundtruth import walker_for
    w, h = size
    walker = walker_for(scene4)
    fbo = offscreen_target(ctx, w, h)
    fbo.use()
    r = ReliefRenderer(ctx, w, h, scene4.box, background=scene4.background.plate_bgr)
    gt_faces = ground_truth_faces(scene4, size, time_s)
    t0 = time.perf_counter()
    ortho = [orthographic_face(f) for f in gt_faces]
    ortho_ms = (time.perf_counter() - t0) * 1e3 / len(gt_faces)
    sets: list[tuple[str, str, list[FaceTexture]]] = [("gt", "frustum", gt_faces),
                                                       ("gt", "ortho", ortho)]
    if estimated is not None:
        sets.append(("estimated", "frustum", estimated))
    truths = {az: truth_view(scene4, walker, az, size, time_s) for az in azimuths}
    # the estimated faces' depth error in the band inside the true silhouette, per face
    bands: dict[str, BandError] = {}
    if estimated is not None:
        rigs = {rig.face: rig for rig in scene_rigs(scene4, size=size)}
        truth_of = {f.face: f for f in gt_faces}
        bands = {f.face: band_error(rigs[f.face], truth_of[f.face], f) for f in estimated}
    records, rows = [], []
    for depth, projection, faces in sets:
        r.set_faces(faces)
        for az in azimuths:
            view, sil, gt = truths[az]
            rec, row = _quality_record(ctx, r, view, sil, gt, repeats, faces=len(faces),
                                        render_scale=1.0, projection=projection,
                                        azimuth_deg=az, depth=depth,
                                        convert_ms_per_face=ortho_ms
                                        if projection == "ortho" else 0.0)
            if depth == "estimated":
                rec.update(band_fields([bands[f.face] for f in faces
                                        if facing(view, f.camera)]))
            records.append(rec)
            rows.append(row)
    if oracles and estimated is not None:
        between = [az for az in azimuths if 0 < az < 90]
        records += [_oracle_record("estimated", x) for x in records
                    if x["depth"] == "estimated" and x["azimuth_deg"] in between]
        for name, faces in oracle_sets(rigs, truth_of, estimated):
            r.set_faces(faces)
            for az in between:
                view, sil, gt = truths[az]
                _, q, covered = _scored_view(r, view, sil, gt)
                records.append(_oracle_record(name, {
                    "width": w, "height": h, "azimuth_deg": az, "psnr_db": q.psnr_db,
                    "ssim": q.ssim, "missed_px": int((sil & ~covered).sum()),
                    "phantom_px": int((covered & ~sil).sum())}))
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
    plt = pyplot()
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
             and x["projection"] == projection and x.get("render_scale", 1.0) == 1.0]
        if q:
            b.plot([x["azimuth_deg"] for x in q], [x["psnr_db"] for x in q], "o-",
                   label=f"{depth} relief, {projection}")
    b.axhline(30, color="r", ls="--", label="30 dB target (true relief)")
    b.set_xlabel("view azimuth (deg; pairs at 0 and 90)")
    b.axhline(27, color="r", ls=":", label="27 dB target (estimated)")
    b.set_ylabel("PSNR over the object (dB)")
    b.legend()
    save_figure(fig, path, dpi=110)


def main(argv: Sequence[str]) -> int:
    ap = bench_parser("render", __doc__, plot="fps per size and faces, PSNR by azimuth",
                      quick="360x288 inputs, fewer repeats and views")
    ap.add_argument("--grid", type=Path, help="picture grid (default: next to --json)")
    ap.add_argument("--no-estimated", action="store_true", help="skip stereo-estimated relief")
    ap.add_argument("--depth-oracles", action="store_true",
                    help="also render the estimated faces with parts of their depth error "
                         "taken away (true heights; all but one face; errors above "
                         f"{', '.join(f'{p:g}' for p in ORACLE_PX)} px): which part the "
                         "picture pays for")
    ap.add_argument("--work", type=Path, default=None,
                    help="where the estimated-relief recordings are kept (default: next to "
                         "--json, else a temp folder)")
    args = ap.parse_args(list(argv))

    work = args.work or (args.json.parent / "render_work" if args.json else
                         Path(tempfile.gettempdir()) / "relief-render-bench")
    # the client's real path, as processes, before any timing starts
    recordings = None if args.no_estimated else record_estimated(
        SCENES / "four_pairs.toml", (360, 288) if args.quick else (720, 576), work)
    ctx = moderngl.create_standalone_context(backend="egl")
    scene5 = load_scene(SCENES / "five_pairs.toml")
    scene4 = load_scene(SCENES / "four_pairs.toml")
    in_size = (360, 288) if args.quick else (720, 576)
    repeats = 5 if args.quick else 15
    results = speed_records(ctx, scene5, in_size, [(256, 256), (720, 576)], [1, 4, 5], repeats)
    azimuths = [0.0, 45.0] if args.quick else [0.0, 22.5, 45.0, 67.5, 90.0]
    q_size = (360, 288) if args.quick else (720, 576)
    estimated, time_s = None, quality_instant()
    if recordings is not None:
        estimated, time_s = estimated_faces(scene4, q_size, recordings)
    q, rows = quality_records(ctx, scene4, q_size, azimuths, time_s, estimated,
                              repeats=3 if args.quick else 7, oracles=args.depth_oracles)
    results += q
    print(format_table([x for x in results if x["kind"] == "speed"],
                       ["width", "height", "faces", "active_faces", "proxy", "render_scale",
                        "ms_median", "cpu_ms_median", "fps", "psnr_db", "psnr_vs_full_db",
                        "upload_ms_per_face"]))
    print()
    print(format_table([x for x in q if x["kind"] == "quality"],
                       ["width", "height", "depth", "projection", "render_scale",
                        "azimuth_deg", "region", "psnr_db", "ssim", "band_err_px",
                        "band_bias_px", "band_missing_pct", "psnr_bbox_db", "missed_px",
                        "phantom_px", "ms_median", "convert_ms_per_face"]))
    oracles = [x for x in results if x["kind"] == "depth_oracle"]
    if oracles:
        print()
        print(format_table(oracles, ["oracle", "azimuth_deg", "psnr_db", "ssim", "missed_px",
                                     "phantom_px"]))
    write_report(args.json, results, bench="render", gl_renderer=ctx.info["GL_RENDERER"],
                 quick=args.quick)
    grid_path = args.grid or (args.json.with_name(args.json.stem + "_grid.png")
                              if args.json else None)
    if grid_path is not None and rows:
        grid_path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(grid_path), np.concatenate(rows, axis=0))
    if args.plot:
        _plot(args.plot, results)
    ctx.release()
    return 0
