"""``relief bench take``: what a take's streamed relief is worth in world space, against SGBM.

The unit a viewer sees is the millimetre on the person, not the pixel of disparity. A take
of the walker in one of the studio looks (synthetic DV cameras, raw verged frames with exact
ground truth at each instant) goes through the real client chain
(:func:`capture_client.pipeline.make_runner`: rectify, matte, stereo, post-processing,
relief, encode, every frame, as ``relief process`` runs it) at the default and the precise
preset, and once more with OpenCV's StereoSGBM (MODE_SGBM_3WAY, the stereo bench's settings)
in the matcher's seat, on the very same rectified images, silhouette, range and
post-processing. Each packet is decoded as the server does and lifted to world points
(``common.points``); each point is compared with the true surface point on its pixel's ray
at the instant its row was exposed (an interlaced DV camera's second field, rows 0, 2, 4 ...,
shows the figure 20 ms after the first):

- ``mm_median`` / ``mm_p90``: |error| in mm of the streamed points on the person (inside
  the true silhouette), ``within_20mm_pct`` the share within 20 mm;
- ``coverage_pct``: share of the true silhouette's pixels that got a point;
- ``stray_pct``: share of the streamed points off the person (outside the true silhouette);
- ``ms_per_frame``: wall time per frame of the chain on its workers (median of frames).

Looks and seeds come from the evaluation split by default (``--split tune`` for the tuning
split, which presets were chosen on). Records follow DESIGN.md "Bench JSON" with ``method``
(``filterbank`` / ``cv2_sgbm_3way``), ``preset``, ``dataset`` (``take_<look>_<seed>``),
``split``, ``width``, ``height`` and the figures above; ``--plot`` draws median error
against time.
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from capture_client.pipeline import PipelineConfig, ProcessedPair, make_runner
from capture_client.stereo.bench.datasets import Frame
from capture_client.stereo.bench.methods import cv2_method
from capture_client.stereo.matcher import MatchResult
from capture_client.stereo.row_alignment import AlignmentStep
from common.bench import bench_parser, format_table, write_report
from common.bench.plots import pyplot, save_figure
from common.cliargs import parse_size
from common.geometry import StereoRig
from common.points import lift_heights
from common.protocol import wire
from common.scene import FACE_NORMALS, SceneConfig, load_scene
from common.synthetic.groundtruth import camera_frames, stereo_sample
from common.synthetic.looks import EVAL_LOOKS, EVAL_SEEDS, TUNING_LOOKS, TUNING_SEEDS

SCENE_DEFAULT = Path(__file__).resolve().parents[1] / "common" / "scenes" / "one_pair.toml"
#: (method, preset) rows of every take
ROWS = (("filterbank", "default"), ("filterbank", "precise"), ("cv2_sgbm_3way", "default"))
COLUMNS = ("dataset", "method", "preset", "width", "height", "frames", "mm_median", "mm_p90",
           "within_20mm_pct", "coverage_pct", "stray_pct", "ms_per_frame")
WITHIN_MM = 20.0

F32 = NDArray[np.float32]


class SgbmInTheChain:
    """OpenCV's StereoSGBM_3WAY in the matcher's seat of a :class:`PairProcessor`: the same
    rectified images, silhouette and range, the stereo bench's settings (minDisparity = dmin,
    the range rounded up to 16 with padding), estimates kept inside the silhouette."""

    def __init__(self) -> None:
        self._method = cv2_method("sgbm", use_roi=True)

    @property
    def row_shift_px(self) -> float:
        return 0.0

    def match_full(self, left: NDArray[np.uint8], right: NDArray[np.uint8], min_disparity: int,
                   max_disparity: int, mask: NDArray[np.bool_] | None = None, *,
                   step: AlignmentStep | None = None) -> MatchResult:
        h, w = left.shape[:2]
        sil = np.ones((h, w), bool) if mask is None else mask
        frame = Frame(left=left, right=right, gt=np.full((h, w), np.nan, np.float32),
                      valid=sil, silhouette=sil, dmin=min_disparity, dmax=max_disparity)
        t0 = time.perf_counter()
        prep = self._method.prepare(frame)
        disparity = prep.finish(self._method.call(*prep.args))
        disparity[~sil] = np.nan
        conf = np.isfinite(disparity).astype(np.float32)
        return MatchResult(disparity, conf, {"match": (time.perf_counter() - t0) * 1e3})

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class TakeTruth:
    """A raw frame pair and the exact surface it shows, in the rectified left camera."""

    left: NDArray[np.uint8]
    right: NDArray[np.uint8]
    silhouette: NDArray[np.bool_]
    points_m: NDArray[np.float64]    # (H, W, 3) true world point per pixel (NaN off it)


def take(scene: SceneConfig, face: str, look: str, seed: int, frames: int,
         size: tuple[int, int], camera: str | None = None) -> list[TakeTruth]:
    """``frames`` instants of the walker (seed ``seed``, look ``look``) through the pair's
    cameras (``camera``: None = DV-PAL, interlaced), 0.2 s apart, with their truth."""
    scene = dataclasses.replace(scene, seed=seed)
    out = []
    for i in range(frames):
        t = 0.2 * i
        left, right = camera_frames(scene, face, t, size=size, look=look, camera=camera)
        first = stereo_sample(scene, face, t, size=size, seed=seed, look=look, camera=camera)
        points, sil = _true_points(first)
        if first.field_dt_s > 0:   # rows 0, 2, 4 ... are the second field's
            later = stereo_sample(scene, face, t + first.field_dt_s, size=size, seed=seed,
                                  look=look, camera=camera)
            points[0::2], sil[0::2] = (a[0::2] for a in _true_points(later))
        out.append(TakeTruth(left, right, sil, points))
    return out


def _true_points(sample: Any) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """(H, W, 3) world point of each rectified-left pixel's true surface, and the silhouette."""
    cam = sample.rig.rect_left
    ys, xs = np.mgrid[0:cam.height, 0:cam.width]
    rays = np.stack([(xs - cam.K[0, 2]) / cam.K[0, 0], (ys - cam.K[1, 2]) / cam.K[1, 1],
                     np.ones_like(xs, dtype=np.float64)], axis=-1)
    world_rays = rays @ cam.R          # R^T applied to each row vector
    z = sample.depth_mm.astype(np.float64) / 1e3
    return cam.centre_m + z[..., None] * world_rays, np.asarray(sample.silhouette, bool).copy()


def score(packets: list[wire.FramePacket], truths: list[TakeTruth], rig: StereoRig
          ) -> dict[str, float]:
    """World-space figures of the streamed packets against the truth (see the module doc)."""
    errors, off, streamed, covered, true_px = [], 0, 0, 0, 0
    cam = rig.rect_left
    for packet, truth in zip(packets, truths, strict=True):
        dec = packet.decode()
        known = dec.mask & np.isfinite(dec.height01)
        ys, xs = np.nonzero(known)
        pts, _ = lift_heights(cam, xs, ys, dec.height01[ys, xs], rig.box,
                              FACE_NORMALS[rig.face])
        on = truth.silhouette[ys, xs]
        ok = on & np.isfinite(pts).all(axis=1)
        errors.append(np.linalg.norm(pts[ok] - truth.points_m[ys[ok], xs[ok]], axis=1) * 1e3)
        streamed += len(xs)
        off += int((~on).sum())
        covered += int(on.sum())
        true_px += int(truth.silhouette.sum())
    err = np.concatenate(errors) if errors else np.zeros(0)
    if err.size == 0:
        return {"mm_median": float("nan"), "mm_p90": float("nan"), "within_20mm_pct": 0.0,
                "coverage_pct": 0.0, "stray_pct": 0.0}
    return {"mm_median": round(float(np.median(err)), 2),
            "mm_p90": round(float(np.percentile(err, 90)), 2),
            "within_20mm_pct": round(100.0 * float((err <= WITHIN_MM).mean()), 2),
            "coverage_pct": round(100.0 * covered / max(1, true_px), 2),
            "stray_pct": round(100.0 * off / max(1, streamed), 2)}


async def _stream(rig: StereoRig, config: PipelineConfig, method: str,
                  truths: list[TakeTruth]) -> tuple[list[wire.FramePacket], list[float]]:
    """Every frame of the take through the client chain's workers (lossless hand-over)."""
    packets: list[wire.FramePacket] = []
    done_at: dict[int, float] = {}
    started: dict[int, float] = {}

    async def send(out: ProcessedPair) -> None:
        done_at[out.packet.trigger_index] = time.perf_counter()
        msg = wire.parse(out.packet.serialize())   # what the server would read
        assert isinstance(msg, wire.FramePacket)
        packets.append(msg)

    runner = make_runner(rig, config, send)
    try:
        if method == "cv2_sgbm_3way":
            for proc in runner.processors:
                proc.matcher.close()
                proc.matcher = SgbmInTheChain()  # type: ignore[assignment]
        await runner.warm_up()
        for i, t in enumerate(truths):
            await runner.submit_wait(t.left, t.right, i, 0)
            started[i] = time.perf_counter()
        await runner.drain()
    finally:
        runner.close()
    wall = [done_at[i] - started[i] for i in sorted(done_at)]
    return sorted(packets, key=lambda p: p.trigger_index), wall


def run_take(scene: SceneConfig, face: str, look: str, seed: int, split: str, frames: int,
             size: tuple[int, int], rows: Sequence[tuple[str, str]] = ROWS,
             workers: int = 2, camera: str | None = None) -> list[dict[str, Any]]:
    truths = take(scene, face, look, seed, frames, size, camera)
    rig = StereoRig.from_pair(scene.pair(face), scene, size=size)
    records = []
    for method, preset in rows:
        config = PipelineConfig(preset=preset, workers=workers, matte=scene.background.matte)
        packets, wall = asyncio.run(_stream(rig, config, method, truths))
        rec: dict[str, Any] = {"dataset": f"take_{look}_{seed}", "split": split,
                               "camera": camera or "dv",
                               "method": method, "preset": preset, "width": size[0],
                               "height": size[1], "frames": len(packets),
                               **score(packets, truths, rig),
                               "ms_per_frame": round(1e3 * float(np.median(wall)), 1)}
        records.append(rec)
    return records


def plot(records: list[dict[str, Any]], path: str) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for (method, preset), marker in zip(ROWS, "os^", strict=False):
        rows = [r for r in records if r["method"] == method and r["preset"] == preset]
        ax.scatter([r["ms_per_frame"] for r in rows], [r["mm_median"] for r in rows],
                   marker=marker, label=f"{method} {preset}")
    ax.set_xlabel("ms per frame through the client chain (wall, on its workers)")
    ax.set_ylabel("median |error| on the person (mm)")
    ax.set_title("streamed relief in world space, evaluation takes")
    ax.grid(alpha=0.3)
    ax.legend()
    save_figure(fig, path, dpi=120)


def main(argv: Sequence[str]) -> int:
    ap = bench_parser("take", __doc__, json_required=True, plot="median mm against ms per frame",
                      quick="one look, one seed, 3 frames at 360x288",
                      frames="frames per take (default 6, quick 3)")
    ap.add_argument("--scene", default=str(SCENE_DEFAULT), help="scene TOML (synthetic pair)")
    ap.add_argument("--pair", default="front")
    ap.add_argument("--split", choices=("eval", "tune"), default="eval")
    ap.add_argument("--takes", type=int, default=None,
                    help="looks x seeds taken from the split (default 4, quick 1)")
    ap.add_argument("--size", type=parse_size, default=None, help="WxH (default 720x576)")
    ap.add_argument("--workers", type=int, default=PipelineConfig.workers)
    ap.add_argument("--camera", choices=("dv", "dv_progressive", "ideal"), default="dv",
                    help="the synthetic cameras (default: interlaced DV-PAL)")
    args = ap.parse_args(list(argv))
    scene = load_scene(args.scene)
    scene.pair(args.pair)
    looks, seeds = (EVAL_LOOKS, EVAL_SEEDS) if args.split == "eval" else (TUNING_LOOKS,
                                                                          TUNING_SEEDS)
    n_takes = args.takes if args.takes is not None else (1 if args.quick else 4)
    frames = args.frames if args.frames is not None else (3 if args.quick else 6)
    size = args.size or ((360, 288) if args.quick else (720, 576))
    records: list[dict[str, Any]] = []
    plan = [(looks[i % len(looks)], seeds[i % len(seeds)]) for i in range(n_takes)]
    for look, seed in tqdm(plan, desc="takes", unit="take"):
        records += run_take(scene, args.pair, look, seed, args.split, frames, size,
                            workers=max(1, args.workers), camera=args.camera)
    write_report(args.json, records, bench="take", scene=str(args.scene), split=args.split)
    print(format_table(records, COLUMNS))
    if args.plot:
        plot(records, args.plot)
    return 0
