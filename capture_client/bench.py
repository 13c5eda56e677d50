"""``relief bench client``: the client chain from raw camera frames, speed against error.

What a user gets from one pair's client PC: raw (unrectified) frames as the synthetic
cameras deliver them, rendered into memory first so capture costs nothing, go through the
very worker setup ``relief client`` runs (:func:`capture_client.pipeline.make_runner`:
rectify, matte, stereo, post-processing, relief, encode on ``workers`` threads), fed as
fast as a worker comes free. It reports the throughput (``fps``), the per-stage medians
(``ms_*``, as the workers measured them, so two workers sharing two cores show their
contention), the latency from hand-over to encoded packet, the process's CPU time per
frame (``cpu_ms_per_frame``: what a shared, noisy host distorts least), and the error of
what is streamed: each packet is parsed and decoded as the server does, its relief height turned
back into disparity through the rig, and scored against the exact ground truth of the
same instant (common.synthetic.groundtruth.stereo_sample; bad-1/2 with a missing estimate counted as
bad, MAE over the estimates, missing %). ``bad2_pre_encode`` scores the disparity just
before encoding, so the codec's share is visible. Then the client PC as the studio runs it:
``paced_s`` seconds of frames handed over at the camera rate (``fps``) the way ``relief
client`` gets them (a frame that finds every worker busy is dropped), with the share of
pairs processed and the client's own ``ms_capture_to_send_p50`` / ``_p95`` / ``_max``
counters of that pass beside the stage times. Records follow DESIGN.md "Bench JSON"
(client); rows for 720x576 and 256x256 by default.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from capture_client.pipeline import PipelineConfig, ProcessedPair, make_runner
from capture_client.sources.synthetic import SyntheticCycle, SyntheticCycleConfig
from capture_client.stereo import DEFAULT_PRESET
from common.bench import bench_parser, format_table, write_report
from common.bench.plots import pyplot, save_figure
from common.bench.timing import process_cpu_s
from common.cliargs import parse_size
from common.errors import ReliefError
from common.geometry import StereoRig
from common.protocol import wire
from common.scene import SceneConfig, load_scene
from common.synthetic.groundtruth import stereo_sample

SCENE_DEFAULT = Path(__file__).resolve().parents[1] / "common" / "scenes" / "one_pair.toml"
SIZES_DEFAULT = ((720, 576), (256, 256))
STAGES = ("rectify", "matte", "stereo", "postprocess", "relief", "encode")
#: the DESIGN.md client target (frames per second at one pair)
TARGET_FPS = 25.0
#: the client PC's target at the camera rate (issue 20): share of pairs processed (%) and
#: capture -> send p95 (ms)
TARGET_PROCESSED_PCT = 98.0
TARGET_CAPTURE_TO_SEND_P95_MS = 70.0

F32 = NDArray[np.float32]


@dataclass(frozen=True)
class ClientBenchConfig:
    """One row of the bench: which pair, size, preset and worker setup, how many frames."""

    size: tuple[int, int] = (720, 576)
    face: str = "front"
    preset: str = "default"
    frames: int = 25          # distinct pre-rendered frames (one second at 25 fps)
    repeat: int = 2           # passes of those frames in the timed run
    workers: int = 2
    stereo_threads: int = 1
    cache_dir: Path | None = None
    #: seconds of frames handed over at the camera rate ``fps`` after the throughput run
    paced_s: float = 4.0
    fps: float = TARGET_FPS


@dataclass(frozen=True)
class Truth:
    """Ground truth of one frame in rectified-left coordinates."""

    disparity: F32
    valid: NDArray[np.bool_]      # object, seen by both cameras, finite truth


def resolved_preset(name: str) -> str:
    return DEFAULT_PRESET if name == "default" else name


def raw_frames(scene: SceneConfig, cfg: ClientBenchConfig
               ) -> list[tuple[NDArray[np.uint8], NDArray[np.uint8]]]:
    """The pair's raw camera frames (left, right) as contiguous in-memory copies, exactly
    what ``synthetic://`` cameras deliver (same cycle, same cache)."""
    cycle = SyntheticCycle(scene, cfg.face, SyntheticCycleConfig(
        frames=cfg.frames, width=cfg.size[0], height=cfg.size[1], cache_dir=cfg.cache_dir))
    left, right = cycle.frames()
    return [(np.ascontiguousarray(left[i]), np.ascontiguousarray(right[i]))
            for i in range(cfg.frames)]


def truths(scene: SceneConfig, cfg: ClientBenchConfig) -> list[Truth]:
    """Exact truth of every cycle frame (the cycle renders frame i at i / fps)."""
    out = []
    for i in range(cfg.frames):
        s = stereo_sample(scene, cfg.face, i / scene.frames.fps, size=cfg.size,
                          seed=scene.seed)
        out.append(Truth(s.disparity_gt, s.valid))
    return out


def streamed_disparity(packet_bytes: bytes, rig: StereoRig) -> F32:
    """Disparity (H, W) of what the server receives: the packet parsed and decoded, relief
    height -> rectified-left depth -> disparity; NaN where the packet has no depth."""
    msg = wire.parse(packet_bytes)
    if not isinstance(msg, wire.FramePacket):
        raise ReliefError(f"the client chain emitted a {type(msg).__name__}, not a frame")
    dec = msg.decode()
    h01 = np.where(dec.mask, dec.height01, np.nan)
    with np.errstate(invalid="ignore"):
        disp = rig.depth_to_disparity(rig.height_to_depth(h01))
    disp[~np.isfinite(h01)] = np.nan
    return disp.astype(np.float32)


def score(disparity: F32, truth: Truth) -> dict[str, float]:
    """bad1 / bad2 (% of valid truth pixels off by more than 1 / 2 px or missing), MAE over
    the estimates (px), missing % (valid pixels without an estimate)."""
    v = truth.valid
    n = int(v.sum())
    if n == 0:
        return {"bad1": float("nan"), "bad2": float("nan"), "mae_px": float("nan"),
                "missing_pct": float("nan"), "valid_px": 0}
    d, g = disparity[v], truth.disparity[v]
    have = np.isfinite(d)
    err = np.abs(d - g)
    bad1 = ~have | (np.where(have, err, 0) > 1.0)
    bad2 = ~have | (np.where(have, err, 0) > 2.0)
    return {"bad1": 100.0 * float(bad1.mean()), "bad2": 100.0 * float(bad2.mean()),
            "mae_px": float(err[have].mean()) if have.any() else float("nan"),
            "missing_pct": 100.0 * float((~have).mean()), "valid_px": n}


async def _stream(cfg: PipelineConfig, rig: StereoRig,
                  frames: list[tuple[NDArray[np.uint8], NDArray[np.uint8]]], repeat: int,
                  progress: bool, paced_s: float = 0.0, fps: float = TARGET_FPS
                  ) -> dict[str, Any]:
    """Warm the workers up, then stream ``repeat`` passes of ``frames`` through them as
    fast as a worker comes free, then ``paced_s`` seconds of them at ``fps``."""
    from tqdm import tqdm
    sent: dict[int, tuple[float, ProcessedPair, bytes]] = {}
    submitted: dict[int, float] = {}
    timed = False
    bar = tqdm(total=repeat * len(frames), desc=f"client {rig.left.width}x{rig.left.height}",
               unit="frame", disable=not progress, leave=False)

    paced_ms: list[float] = []

    async def send(out: ProcessedPair) -> None:
        paced_ms.append((time.time_ns() - out.packet.capture_ns) / 1e6)
        if timed:
            k = out.packet.trigger_index
            sent[k] = (time.perf_counter(), out, out.packet.serialize())
            bar.update(1)

    runner = make_runner(rig, cfg, send)
    try:
        # warm-up as relief client does it, then every worker processes a real frame once
        # (the 'auto' key fit of its matte) before anything is timed
        await runner.warm_up()
        for i in range(runner.workers):
            left, right = frames[i % len(frames)]
            await runner.submit_wait(left, right, i, time.time_ns())
        await runner.drain()
        timed = True
        base = runner.workers
        t0 = time.perf_counter()
        cpu0 = process_cpu_s()
        for k in range(repeat * len(frames)):
            left, right = frames[k % len(frames)]
            await runner.submit_wait(left, right, base + k, time.time_ns())
            submitted[base + k] = time.perf_counter()
        await runner.drain()
        wall_s = time.perf_counter() - t0
        cpu_s = process_cpu_s() - cpu0
        timed = False
        paced = await _paced(runner, frames, base + repeat * len(frames), paced_s, fps,
                             paced_ms) if paced_s > 0 else {}
    finally:
        bar.close()
        runner.close()
    stats = runner.stats
    lost = stats.dropped_busy + stats.dropped_stale + stats.errors
    return {"sent": sent, "submitted": submitted, "wall_s": wall_s, "cpu_s": cpu_s,
            "base": base, "lost": lost, "errors": stats.errors, "paced": paced}


async def _paced(runner: Any, frames: list[tuple[NDArray[np.uint8], NDArray[np.uint8]]],
                 first: int, seconds: float, fps: float, sent_ms: list[float]
                 ) -> dict[str, Any]:
    """Frames handed over at ``fps`` as a camera delivers them (``submit``: dropped when every
    worker is busy), capture instant = hand-over; the share processed and the capture ->
    send latency of this pass (``sent_ms``: filled by the send callback the runner calls for
    each frame in order, the instant ``relief client``'s ``ms_capture_to_send_*`` end)."""
    stats = runner.stats
    sent_ms.clear()
    pairs0, done0 = stats.pairs_in, stats.processed
    n = max(1, int(round(seconds * fps)))
    t0 = time.perf_counter()
    for k in range(n):
        delay = t0 + k / fps - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        left, right = frames[k % len(frames)]
        runner.submit(left, right, first + k, time.time_ns())
    await runner.drain()
    pairs, done = stats.pairs_in - pairs0, stats.processed - done0
    lat = np.asarray(sent_ms, np.float64)
    p50, p95, top = (np.percentile(lat, 50), np.percentile(lat, 95), lat.max()) \
        if lat.size else (-1.0, -1.0, -1.0)
    return {"paced_fps": fps, "paced_pairs_in": pairs, "paced_processed": done,
            "pairs_processed_pct": 100.0 * done / max(1, pairs),
            "ms_capture_to_send_p50": float(p50), "ms_capture_to_send_p95": float(p95),
            "ms_capture_to_send_max": float(top)}


def run_row(scene: SceneConfig, cfg: ClientBenchConfig, *, progress: bool = True
            ) -> dict[str, Any]:
    """One bench record: ``cfg``'s frames through the client's workers, timed and scored."""
    if cfg.frames < 1 or cfg.repeat < 1:
        raise ReliefError("relief bench client: --frames and --repeat must be >= 1")
    rig = StereoRig.from_pair(scene.pair(cfg.face), scene, size=cfg.size)
    pipe = PipelineConfig(preset=cfg.preset, workers=cfg.workers,
                          stereo_threads=cfg.stereo_threads)
    frames = raw_frames(scene, cfg)
    gt = truths(scene, cfg)
    run = asyncio.run(_stream(pipe, rig, frames, cfg.repeat, progress, cfg.paced_s, cfg.fps))
    sent: dict[int, tuple[float, ProcessedPair, bytes]] = run["sent"]
    if not sent:
        raise ReliefError("relief bench client: no frame came out of the client chain "
                          f"({run['errors']} errors; see the log)")
    stage = {s: [o.stage_ms.get(s, float("nan")) for _, o, _ in sent.values()] for s in STAGES}
    total = [sum(o.stage_ms.values()) for _, o, _ in sent.values()]
    latency = [t - run["submitted"][k] for k, (t, _, _) in sent.items()]
    # every distinct frame once (later passes give the same result: the chain is
    # deterministic), scored on what the server decodes and on the disparity before encode
    scores, pre = [], []
    for k in sorted(sent)[-len(frames):]:
        _, out, data = sent[k]
        truth = gt[(k - run["base"]) % len(frames)]
        scores.append(score(streamed_disparity(data, rig), truth))
        if out.disparity is not None:
            pre.append(score(out.disparity, truth))
    n = len(sent)
    rec: dict[str, Any] = {
        "width": cfg.size[0], "height": cfg.size[1], "preset": resolved_preset(cfg.preset),
        "scene": scene.name, "pair": cfg.face, "workers": cfg.workers,
        "stereo_threads": cfg.stereo_threads, "frames": cfg.frames, "frames_timed": n,
        "frames_lost": run["lost"], "fps": n / run["wall_s"],
        # CPU time of the whole process per frame (every thread): on a host shared with
        # other work the wall-clock fps says more about the neighbours than about the chain
        "cpu_ms_per_frame": 1e3 * run["cpu_s"] / n,
        # what two cores give at that CPU cost if nothing else runs (an upper bound: it
        # assumes the workers scale perfectly)
        "fps_cpu_bound_2cores": 2e3 * n / max(1e3 * run["cpu_s"], 1e-9),
        **{f"ms_{s}": float(np.nanmedian(v)) for s, v in stage.items()},
        "ms_total": float(np.median(total)),
        "latency_ms_p50": 1e3 * float(np.percentile(latency, 50)),
        "latency_ms_p95": 1e3 * float(np.percentile(latency, 95)),
        "bytes_per_frame": float(np.mean([len(d) for _, _, d in sent.values()])),
        "bad1": float(np.mean([s["bad1"] for s in scores])),
        "bad2": float(np.mean([s["bad2"] for s in scores])),
        "mae_px": float(np.nanmean([s["mae_px"] for s in scores])),
        "missing_pct": float(np.mean([s["missing_pct"] for s in scores])),
        "bad2_pre_encode": float(np.mean([s["bad2"] for s in pre])) if pre else None,
        "scored_on": "decoded packet",
        "meets_target": bool(n / run["wall_s"] >= TARGET_FPS),
        **run["paced"],
    }
    if run["paced"]:
        rec["meets_client_pc_target"] = bool(
            rec["pairs_processed_pct"] >= TARGET_PROCESSED_PCT
            and 0 <= rec["ms_capture_to_send_p95"] <= TARGET_CAPTURE_TO_SEND_P95_MS)
    return rec


def plot(records: list[dict[str, Any]], path: str) -> None:
    """fps (x) against bad-2 of the streamed depth (y), one point per row."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for r in records:
        line, = ax.plot([r["fps"]], [r["bad2"]], "o", markersize=8,
                        label=f"{r['width']}x{r['height']} {r['preset']}")
        ax.plot([r["fps_cpu_bound_2cores"]], [r["bad2"]], "o", markersize=8, mfc="none",
                color=line.get_color(), label="  same, CPU-time bound on 2 cores")
        ax.plot([r["fps"], r["fps_cpu_bound_2cores"]], [r["bad2"]] * 2, ":",
                color=line.get_color(), linewidth=1)
        ax.annotate(f"{r['width']}x{r['height']}", (r["fps"], r["bad2"]),
                    textcoords="offset points", xytext=(6, 4), fontsize=8)
    ax.axvline(TARGET_FPS, color="grey", linestyle="--", linewidth=1)
    ax.text(TARGET_FPS, ax.get_ylim()[1], " 25 fps", va="top", fontsize=8, color="grey")
    ax.set_xlabel("client chain throughput (fps, raw frames -> encoded packets)")
    ax.set_ylabel("bad-2 of the streamed disparity (%, missing = bad)")
    ax.set_title("relief bench client: speed against error")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, path, dpi=120)


COLUMNS = ("width", "height", "preset", "workers", "fps", "cpu_ms_per_frame",
           "fps_cpu_bound_2cores", "ms_rectify",
           "ms_matte", "ms_stereo", "ms_postprocess", "ms_relief", "ms_encode", "ms_total",
           "latency_ms_p95", "pairs_processed_pct", "ms_capture_to_send_p50",
           "ms_capture_to_send_p95", "ms_capture_to_send_max", "bad2", "bad2_pre_encode",
           "mae_px", "missing_pct")


def main(argv: Sequence[str]) -> int:
    ap = bench_parser("client", __doc__, json_required=True, plot="fps against bad-2",
                      quick="fewer frames (a smoke run)",
                      frames="distinct raw frames rendered into memory (default 25, quick 8)",
                      repeat="passes of those frames in the timed run (default 2, quick 1)")
    ap.add_argument("--scene", default=str(SCENE_DEFAULT), help="scene TOML (synthetic pair)")
    ap.add_argument("--pair", default="front", help="which pair of the scene")
    ap.add_argument("--size", type=parse_size, action="append",
                    help="WxH, repeatable (default: 720x576 and 256x256)")
    ap.add_argument("--preset", default="default", help="stereo preset (default: the core's)")
    ap.add_argument("--workers", type=int, default=PipelineConfig.workers,
                    help="pairs processed in parallel (as relief client --workers)")
    ap.add_argument("--stereo-threads", type=int, default=PipelineConfig.stereo_threads)
    ap.add_argument("--cache-dir", default=None,
                    help="where rendered camera loops are cached (default: none)")
    ap.add_argument("--paced-seconds", type=float, default=4.0,
                    help="then this long at the camera rate, as relief client gets frames "
                         "(share processed, capture -> send p50/p95/max; 0: skip)")
    ap.add_argument("--fps", type=float, default=TARGET_FPS,
                    help="camera rate of the paced run (default 25)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(list(argv))
    scene = load_scene(args.scene)
    scene.pair(args.pair)   # a clear error for a pair the scene does not have
    base = ClientBenchConfig(
        face=args.pair, preset=args.preset,
        frames=args.frames if args.frames is not None else (8 if args.quick else 25),
        repeat=args.repeat if args.repeat is not None else (1 if args.quick else 2),
        workers=max(1, args.workers), stereo_threads=max(1, args.stereo_threads),
        paced_s=max(0.0, args.paced_seconds), fps=args.fps,
        cache_dir=Path(args.cache_dir) if args.cache_dir else None)
    records = [run_row(scene, replace(base, size=size), progress=not args.no_progress)
               for size in (args.size or SIZES_DEFAULT)]
    write_report(args.json, records, bench="client", scene=str(args.scene))
    print(format_table(records, COLUMNS))
    if args.plot:
        plot(records, args.plot)
    return 0
