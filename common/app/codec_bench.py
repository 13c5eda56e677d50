"""``relief bench codec``: sizes, speed and fidelity of the pair-frame codecs.

Encodes and decodes realistic pair-frames (the synthetic walker's rectified left view of
the front pair: color, silhouette and exact relief height) at 256x256 and 720x576 with
every depth coder (raw, zstd levels, lz4, left/gradient prediction, RVL, 12 and 16 bit)
and several JPEG qualities / background fills, against OpenCV's lossless 16-bit PNG as
the in-run baseline. A record is one whole pair-frame as it goes on the wire (color +
mask + depth payloads and the msgpack header): bytes, encode / decode ms, the depth
quantisation error (height error x ``--px-per-height``: disparity px per unit of relief
height; default 30 = a 1 m deep box at ~30 px disparity per metre, which matches the
default scene's front pair at 720x576, fitted value 28.7) and color PSNR inside the
silhouette. The budget is 100 kB per pair-frame (5 pairs x 25 fps in 100 Mbit/s).

Each size is measured twice (``depth`` in every record): on the scene's exact relief
(``gt``) and on the relief the client actually streams (``estimated``: frames recorded with
``relief record --depth estimated`` through the real client chain, decoded from its packets
and coded again with every variant). Estimated depth is noisier and its silhouette rougher,
so it costs more bytes; that is the figure the 100 kB budget is about. The estimated
frames' color was JPEG-coded once already by the client, so their ``color_psnr_db`` is a
second-generation figure; their ``depth_max_err_px`` is the codec's error on the estimate
(what quantisation adds to the matcher's own error).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from common.bench import bench_parser, format_table, time_call, write_report
from common.bench.plots import pyplot, save_figure
from common.bench.quality import psnr_db
from common.cliargs import parse_size
from common.protocol import codecs, wire
from common.protocol.codecs import DepthCodec

BUDGET_BYTES = 100_000


@dataclass(frozen=True)
class Frame:
    bgr: npt.NDArray[np.uint8]
    mask: npt.NDArray[np.bool_]
    height01: npt.NDArray[np.float32]
    source: str
    depth: str = "gt"


def synthetic_frames(width: int, height: int, count: int) -> list[Frame]:
    """The walker seen by the front pair's rectified left camera; falls back to a textured
    blob if the synthetic scene is not available."""
    try:
        from common.scene import default_scene_path, load_scene
        from common.synthetic.groundtruth import stereo_sample
    except ImportError:  # pragma: no cover - built in parallel by another engineer
        return [_blob(width, height, i) for i in range(count)]
    scene = load_scene(default_scene_path())
    out = []
    for i in range(count):
        s = stereo_sample(scene, "front", 0.4 * i + 0.2, size=(width, height))
        out.append(Frame(s.left, s.silhouette, s.height01.astype(np.float32), "walker"))
    return out


def estimated_frames(width: int, height: int, count: int) -> list[Frame]:
    """``count`` frames of the front pair as the client streams them: recorded through the
    real client chain (``relief record --depth estimated`` as a process, the CLI being the
    contract: ``common.bench.takes``) and decoded from its packets, spread over a short
    recording."""
    import tempfile

    from common.app.launch import free_port, write_run_scene
    from common.bench.takes import record_pairs
    from common.protocol.tracks import load_track
    with tempfile.TemporaryDirectory(prefix="codec-bench-") as tmp:
        folder = Path(tmp)
        scene = folder / "scene.toml"
        write_run_scene(scene, pairs=1, fps=25.0, size=(width, height),
                        server_port=free_port(), trigger_port=free_port())
        rec, = record_pairs(scene, ["front"], folder, frames=max(12, 6 * count),
                            depth="estimated", cache_dir=folder / "cache", progress=False)
        packets = list(load_track(rec).packets().values())   # a recording has >= 1 frame
    picks = [packets[round(i * (len(packets) - 1) / max(1, count - 1))] for i in range(count)]
    out = []
    for pkt in picks:
        dec = pkt.decode()
        out.append(Frame(dec.bgr, dec.mask.astype(bool), dec.height01.astype(np.float32),
                         "walker-client", depth="estimated"))
    return out


def _blob(width: int, height: int, seed: int) -> Frame:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((xx - width / 2) / (0.12 * width)) ** 2 + ((yy - height / 2) / (0.35 * height)) ** 2
    mask = r2 < 1
    h = np.where(mask, 0.3 + 0.6 * np.sqrt(np.clip(1 - r2, 0, 1)), np.nan).astype(np.float32)
    tex = cv2.GaussianBlur(rng.integers(0, 255, (height, width, 3)).astype(np.uint8), (0, 0), 2)
    bgr = np.where(mask[..., None], tex, np.uint8([185, 80, 25])).astype(np.uint8)
    return Frame(bgr, mask, h, "blob")


def _masked_psnr(mask: npt.NDArray[np.bool_], a: npt.NDArray[np.uint8],
                 b: npt.NDArray[np.uint8]) -> float:
    """PSNR of ``a`` against ``b`` inside ``mask`` (infinite for an empty mask)."""
    return psnr_db(a[mask], b[mask]) if mask.any() else float("inf")


def _packet(frame: Frame, quality: int, depth_codec: DepthCodec, fill: codecs.Fill
            ) -> list[bytes]:
    enc = codecs.encode_frame(frame.bgr, frame.mask, frame.height01, quality=quality,
                              depth_codec=depth_codec, fill=fill)
    h, w = frame.mask.shape
    return wire.FramePacket("front", 1, 1, 2, "bench", w, h, enc.crop, enc.color, enc.mask,
                            enc.depth).serialize()


def measure(frame: Frame, quality: int, depth_codec: DepthCodec, fill: codecs.Fill,
            repeats: int, px_per_height: float) -> dict[str, Any]:
    """One record: the whole pair-frame through encode -> serialize -> parse -> decode."""
    parts = _packet(frame, quality, depth_codec, fill)
    pkt = wire.parse(parts)
    assert isinstance(pkt, wire.FramePacket)
    dec = pkt.decode()
    x, y, w, h = pkt.crop
    m = frame.mask[y:y + h, x:x + w]
    crop_bgr = frame.bgr[y:y + h, x:x + w]
    crop_h = np.where(m, frame.height01[y:y + h, x:x + w], np.nan).astype(np.float32)
    valid = np.isfinite(crop_h)
    back_h = dec.height01[y:y + h, x:x + w]
    err_h = float(np.max(np.abs(back_h[valid] - crop_h[valid]))) if valid.any() else 0.0
    assert np.array_equal(np.isnan(back_h), ~valid), "depth validity must survive the codec"

    encode_ms, enc_spread = time_call(lambda: _packet(frame, quality, depth_codec, fill),
                                      repeats=repeats)
    decode_ms, dec_spread = time_call(lambda: wire.parse(parts).decode(),  # type: ignore[union-attr]
                                      repeats=repeats)
    d_enc_ms, _ = time_call(lambda: codecs.encode_depth(crop_h, depth_codec), repeats=repeats)
    d_dec_ms, _ = time_call(lambda: codecs.decode_depth(pkt.depth), repeats=repeats)
    c_enc_ms, _ = time_call(lambda: codecs.encode_color(crop_bgr, m, quality, fill=fill),
                            repeats=repeats)
    total = sum(len(p) for p in parts)
    hgt, wid = frame.mask.shape
    return {
        "width": wid, "height": hgt, "source": frame.source, "depth": frame.depth,
        "crop_w": w, "crop_h": h,
        "codec_color": f"jpeg-q{quality}-{fill}", "codec_depth": depth_codec.name,
        "codec_mask": pkt.codecs[1], "quality": quality, "fill": fill,
        "bytes_color": len(pkt.color), "bytes_mask": len(pkt.mask), "bytes_depth": len(pkt.depth),
        "bytes_header": len(parts[0]), "bytes_total": total,
        "fits_budget": total <= BUDGET_BYTES, "mbit_per_s_5x25": total * 8 * 5 * 25 / 1e6,
        "encode_ms": encode_ms, "encode_spread_ms": enc_spread,
        "decode_ms": decode_ms, "decode_spread_ms": dec_spread,
        "depth_encode_ms": d_enc_ms, "depth_decode_ms": d_dec_ms, "color_encode_ms": c_enc_ms,
        "depth_max_err_height": err_h, "depth_max_err_px": err_h * px_per_height,
        "color_psnr_db": _masked_psnr(m, dec.bgr[y:y + h, x:x + w], crop_bgr),
    }


def png16_baseline(frame: Frame, repeats: int) -> dict[str, Any]:
    """OpenCV's lossless 16-bit PNG of the same quantised depth crop (in-run baseline)."""
    x, y, w, h = codecs.silhouette_crop(frame.mask)
    m = frame.mask[y:y + h, x:x + w]
    q = codecs.quantise_height(np.where(m, frame.height01[y:y + h, x:x + w], np.nan), 16)
    buf = cv2.imencode(".png", q, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1]
    enc_ms, _ = time_call(lambda: cv2.imencode(".png", q, [cv2.IMWRITE_PNG_COMPRESSION, 1]),
                          repeats=repeats)
    dec_ms, _ = time_call(lambda: cv2.imdecode(buf, cv2.IMREAD_UNCHANGED), repeats=repeats)
    back = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    assert np.array_equal(back, q)
    return {"bytes": int(buf.size), "encode_ms": enc_ms, "decode_ms": dec_ms}


def depth_variants(quick: bool) -> list[DepthCodec]:
    out = [DepthCodec(16, "none", "raw"), DepthCodec(16, "none", "zstd", 1),
           DepthCodec(16, "none", "zstd", 3), DepthCodec(16, "left", "zstd", 1),
           DepthCodec(16, "grad", "zstd", 1), DepthCodec(16, "grad", "zstd", 3),
           DepthCodec(16, "left", "rvl"), DepthCodec(12, "grad", "zstd", 1),
           DepthCodec(12, "left", "rvl")]
    if not quick:
        out += [DepthCodec(16, "none", "zstd", 9), DepthCodec(16, "grad", "zstd", 9),
                DepthCodec(12, "grad", "zstd", 3)]
    try:
        import lz4.block  # noqa: F401
        out += [DepthCodec(16, "none", "lz4"), DepthCodec(16, "grad", "lz4")]
    except ModuleNotFoundError:
        pass
    return out


def color_variants(quick: bool) -> list[tuple[int, codecs.Fill]]:
    out: list[tuple[int, codecs.Fill]] = [(80, "smear"), (90, "smear"), (95, "smear"),
                                          (90, "mean"), (90, "none")]
    if not quick:
        out += [(85, "smear"), (98, "smear")]
    return out


def run(sizes: Sequence[tuple[int, int]], frames_per_size: int, repeats: int, quick: bool,
        px_per_height: float, progress: bool = True, estimated: bool = True
        ) -> list[dict[str, Any]]:
    from tqdm import tqdm

    results: list[dict[str, Any]] = []
    default_quality = 90
    for width, height in sizes:
        frames = synthetic_frames(width, height, frames_per_size)
        if estimated:
            frames += estimated_frames(width, height, frames_per_size)
        jobs: list[tuple[int, codecs.Fill, DepthCodec]] = \
            [(default_quality, "smear", d) for d in depth_variants(quick)] + \
            [(q, f, codecs.DEFAULT_DEPTH_CODEC) for q, f in color_variants(quick)
             if (q, f) != (default_quality, "smear")]
        for fi, frame in enumerate(frames):
            base = png16_baseline(frame, repeats)
            for quality, fill, dc in tqdm(jobs, desc=f"codec {width}x{height} #{fi}",
                                          disable=not progress, leave=False):
                rec = measure(frame, quality, dc, fill, repeats, px_per_height)
                rec.update(frame=fi, png16_bytes=base["bytes"],
                           png16_encode_ms=base["encode_ms"], png16_decode_ms=base["decode_ms"],
                           depth_bytes_vs_png16=rec["bytes_depth"] / base["bytes"],
                           depth_encode_speedup_vs_png16=base["encode_ms"]
                           / max(rec["depth_encode_ms"], 1e-6),
                           px_per_height=px_per_height)
                results.append(rec)
    return results


def summarise(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Median over frames per (size, color codec, depth codec)."""
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault((r["width"], r["height"], r["depth"], r["codec_color"],
                           r["codec_depth"]), []).append(r)
    out = []
    for recs in groups.values():
        row = dict(recs[0])
        for key, value in recs[0].items():
            if isinstance(value, float | int) and not isinstance(value, bool) \
                    and key not in ("width", "height", "quality", "frame"):
                row[key] = float(np.median([r[key] for r in recs]))
        row["frames"] = len(recs)
        out.append(row)
    return out


def plot(rows: list[dict[str, Any]], path: str | Path) -> None:
    plt = pyplot()

    sizes = sorted({(r["width"], r["height"], r["depth"]) for r in rows})
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5))
    ax = axes[0]
    for (w, h, depth), marker in zip(sizes, "os^vD<", strict=False):
        sub = [r for r in rows if (r["width"], r["height"], r["depth"]) == (w, h, depth)
               and r["codec_color"] == "jpeg-q90-smear"]
        ax.scatter([r["depth_encode_ms"] + r["depth_decode_ms"] for r in sub],
                   [r["bytes_depth"] / 1e3 for r in sub], marker=marker,
                   label=f"{w}x{h} {depth} depth")
        for r in sub:
            ax.annotate(r["codec_depth"], (r["depth_encode_ms"] + r["depth_decode_ms"],
                                           r["bytes_depth"] / 1e3), fontsize=7)
        png = sub[0]
        ax.scatter([png["png16_encode_ms"] + png["png16_decode_ms"]], [png["png16_bytes"] / 1e3],
                   marker="x", color="k")
        ax.annotate(f"OpenCV PNG16 {w}x{h}", (png["png16_encode_ms"] + png["png16_decode_ms"],
                                              png["png16_bytes"] / 1e3), fontsize=7)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("depth encode + decode, ms (median)")
    ax.set_ylabel("depth payload, kB")
    ax.set_title("Depth coders (silhouette crop)")
    ax.legend()
    ax = axes[1]
    for (w, h, depth), marker in zip(sizes, "os^vD<", strict=False):
        sub = [r for r in rows if (r["width"], r["height"], r["depth"]) == (w, h, depth)]
        ax.scatter([r["encode_ms"] for r in sub], [r["bytes_total"] / 1e3 for r in sub],
                   marker=marker, label=f"{w}x{h} {depth} depth")
        for r in sub:
            ax.annotate(f"{r['codec_color']}/{r['codec_depth']}",
                        (r["encode_ms"], r["bytes_total"] / 1e3), fontsize=6)
    ax.axhline(BUDGET_BYTES / 1e3, color="r", linestyle="--", label="100 kB budget")
    ax.set_xlabel("pair-frame encode, ms (median)")
    ax.set_ylabel("pair-frame on the wire, kB")
    ax.set_yscale("log")
    ax.set_title("Whole pair-frame: bytes against encode time")
    ax.legend()
    save_figure(fig, path, dpi=120)


def main(argv: Sequence[str]) -> int:
    parser = bench_parser("codec", __doc__, plot="bytes and codec times per variant",
                          quick="fewer variants, frames and runs",
                          frames="frames per size (default 3, quick 1)",
                          repeat="timed runs per value (default 7, quick 3)")
    parser.add_argument("--sizes", nargs="+", type=parse_size,
                        default=[(256, 256), (720, 576)],
                        metavar="WxH")
    parser.add_argument("--px-per-height", type=float, default=30.0,
                        help="disparity px per unit relief height (default 30: 1 m box, "
                             "~30 px/m)")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--gt-only", action="store_true",
                        help="exact relief only (no client recording: faster)")
    args = parser.parse_args(list(argv))
    frames = args.frames or (1 if args.quick else 3)
    repeats = args.repeat or (3 if args.quick else 7)
    results = run(args.sizes, frames, repeats, args.quick, args.px_per_height,
                  progress=not args.no_progress, estimated=not args.gt_only)
    rows = summarise(results)
    write_report(args.json, results, bench="codec", budget_bytes=BUDGET_BYTES,
                 default_depth_codec=codecs.DEFAULT_DEPTH_CODEC.name, summary=rows)
    cols = ["width", "height", "depth", "codec_color", "codec_depth", "bytes_color",
            "bytes_mask",
            "bytes_depth", "bytes_total", "encode_ms", "decode_ms", "depth_encode_ms",
            "depth_decode_ms", "depth_bytes_vs_png16", "depth_encode_speedup_vs_png16",
            "depth_max_err_px", "color_psnr_db"]
    print(format_table(rows, cols))
    if args.plot:
        plot(rows, args.plot)
    return 0
