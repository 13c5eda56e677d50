"""``relief bench e2e``: the whole system against its latency and bandwidth targets.

Two runs, real processes on this machine:

1. **replay**: the synthetic walker recorded for N pairs (ground-truth depth, so the stereo
   cost of a small machine is not what is measured), replayed at the scene rate through the
   simulated studio network (default ``rate=100mbit,delay=2ms,jitter=1ms``) into a headless
   server; frames sent / displayed, drops, Mbit/s, capture -> display latency, render fps.
2. **live**: one synthetic pair (256x256 by default) end to end — capture, rectify, matte,
   stereo, encode, stream, decode, render.

A host-jitter probe (``common.host_jitter``) runs beside each run: the stalls it sees are
reported (count, longest, share of the run) with the latency of the frames that no stall
touched (``latency_ms_p95_clear``), and drawn on the latency plot, so a slow or shared host
shows as what it is. ``--inject-stall-ms MS --inject-every-s S`` adds stalls of a known size
(``common.stall_injector``: every process of the run frozen together), so what a stall
costs can be measured on a quiet host too. Writes the bench JSON
(``common.bench.write_report``) and a plot of latency and bandwidth over time.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from common.bench import format_table, write_report
from common.cli import parse_size, summary
from common.host_jitter import HostJitter
from common.host_jitter import load as load_jitter
from common.launch import ProcessGroup, free_port, write_run_scene
from common.stall_injector import StallInjector, StallPlan

COLUMNS = ("run", "repeat", "pairs", "fps", "width", "height", "net", "frames_sent",
           "frames_displayed", "drops", "mbit_per_s", "latency_ms_p50", "latency_ms_p95",
           "latency_ms_p99", "latency_ms_p95_clear", "host_stalls", "host_stall_max_ms",
           "injected_stalls", "render_fps", "meets_target")

#: the issue's targets, as each run is judged (``meets_target`` in the JSON)
TARGETS = {"replay": "no drops, < 100 Mbit/s, latency p95 <= 80 ms",
           "live": ">= 25 fps displayed, latency p95 <= 100 ms"}


def meets_target(rec: dict[str, Any]) -> bool:
    """Whether one run's record meets its target (``TARGETS``)."""
    p95 = rec.get("latency_ms_p95")
    if p95 is None:
        return False
    if rec["run"] == "replay":
        return rec["drops"] == 0 and rec["mbit_per_s"] < 100.0 and p95 <= 80.0
    # the displayed rate is measured to a few 0.01 fps: 25 fps of capture shown whole is
    # 24.99-25.01, so "every frame shown" is what the >= 25 fps target asks for
    return rec["drops"] == 0 and round(rec.get("displayed_fps") or 0.0, 1) >= 25.0 \
        and p95 <= 100.0


def _record_all(scene_path: Path, faces: list[str], rec_dir: Path, frames: int) -> list[Path]:
    """Ground-truth recordings, one per pair (kept between runs: same scene, same frames)."""
    from capture_client.recording import record_ground_truth
    from common.scene import load_scene
    scene = load_scene(scene_path)
    key = f"{scene.scene_id}-{frames}"
    stamp = rec_dir / "key.txt"
    paths = [rec_dir / f"{f}.relrec" for f in faces]
    if stamp.exists() and stamp.read_text() == key and all(p.exists() for p in paths):
        return paths
    rec_dir.mkdir(parents=True, exist_ok=True)
    for face, path in tqdm(list(zip(faces, paths, strict=True)), desc="record pairs",
                           unit="pair"):
        record_ground_truth(scene, face, path, frames, progress=False)
    stamp.write_text(key)
    return paths


def _server_record(stats: dict[str, Any], **extra: Any) -> dict[str, Any]:
    lat = stats["latency_ms"]
    return {**extra, "frames_displayed": stats["frames_displayed"],
            "frames_received": stats["frames_received"],
            "server_drops": stats["drops"], "rejects": stats["rejects"],
            "latency_ms_p50": lat["p50"], "latency_ms_p95": lat["p95"],
            "latency_ms_p99": lat["p99"], "render_fps": stats["render_fps"],
            "deadline_swaps": stats.get("dual_buffer", {}).get("deadline_swaps")}


def _start_probe(group: ProcessGroup, work: Path, name: str, seconds: float) -> Path:
    out = work / f"host_jitter_{name}.json"
    out.unlink(missing_ok=True)
    group.start("host_jitter", "--seconds", str(seconds), "--json", str(out),
                module="common.host_jitter")
    return out


def _injector(group: ProcessGroup, plan: StallPlan | None) -> StallInjector | None:
    """Freezes every process of the run together on ``plan`` (None: no injected stalls)."""
    if plan is None:
        return None
    inj = StallInjector(plan, lambda: [p.pid for p in group.procs.values() if p.poll() is None])
    inj.start()
    return inj


def _end_injection(inj: StallInjector | None) -> dict[str, Any]:
    """Stop the injector; what it did, for the run's record ({} without one)."""
    if inj is None:
        return {}
    inj.stop()
    return inj.summary()


def _run_result(rec: dict[str, Any], stats: dict[str, Any], timeline: dict[str, Any],
                probe_json: Path) -> dict[str, Any]:
    """What a run returns: its record (with stage p95s and the host's stalls), the server
    timeline, the probe's stalls and the timeline's origin (s since the epoch)."""
    rec["stage_ms_p95"] = {k: v["p95"] for k, v in stats.get("stage_ms", {}).items()}
    jitter = _host_figures(rec, stats, timeline, probe_json)
    rec["meets_target"] = meets_target(rec)
    return {"record": rec, "timeline": timeline,
            "jitter": jitter,
            "t0_unix_s": stats.get("started_unix_ns", 0) / 1e9}


def _host_figures(rec: dict[str, Any], stats: dict[str, Any],
                  timeline: dict[str, Any], probe_json: Path) -> HostJitter | None:
    """Add the probe's stalls to ``rec`` and the p95 latency of frames no stall touched."""
    if not probe_json.exists():
        return None
    jitter = load_jitter(probe_json)
    rec.update(jitter.summary())
    t0 = stats.get("started_unix_ns", 0) / 1e9
    lat = np.asarray([row for p in timeline.values() for row in p["latency"]],
                     float).reshape(-1, 2)
    if len(lat):
        shown = t0 + lat[:, 0]
        clear = jitter.clear_mask(shown - lat[:, 1] / 1e3, shown)
        rec["frames_clear_share"] = float(clear.mean())
        rec["latency_ms_p95_clear"] = float(np.percentile(lat[clear, 1], 95)) \
            if clear.any() else None
    return jitter


def run_replay(work: Path, *, pairs: int, fps: float, size: tuple[int, int], net: str,
               duration_s: float, record_frames: int, view: tuple[int, int],
               catch_up_ms: float | None = None,
               stalls: StallPlan | None = None) -> dict[str, Any]:
    port, tport = free_port(), free_port()
    scene_path = work / "replay_scene.toml"
    scene = write_run_scene(scene_path, pairs=pairs, fps=fps, size=size, server_port=port,
                            trigger_port=tport, trigger_mode="hardware",
                            catch_up_ms=catch_up_ms)
    faces = [p.face for p in scene.pairs]
    recs = _record_all(scene_path, faces, work / "recordings", record_frames)
    group = ProcessGroup(work / "logs-replay")
    out = work / "replay_server"
    group.start("server", "server", "--scene", str(scene_path), "--headless", "--out",
                str(out), "--duration", str(duration_s + 4), "--no-video", "--save-every", "50",
                "--size", f"{view[0]}x{view[1]}", "--no-trigger", "--display-fps",
                str(fps))
    time.sleep(2.0)
    probe = _start_probe(group, work, "replay", duration_s + 2)
    group.start("replay", "replay", *map(str, recs), "--server", scene.server.address,
                "--net", net, "--loop", "--duration", str(duration_s), "--stats",
                str(work / "replay.json"))
    inj = _injector(group, stalls)
    for _ in tqdm(range(int(duration_s + 6)), desc="replay e2e", unit="s"):
        if group.wait("server", 1.0) is not None:
            break
    injected = _end_injection(inj)
    codes = group.stop()
    if codes.get("server") != 0 or codes.get("replay") != 0:
        raise RuntimeError(f"e2e replay failed {codes}:\n{group.tail('server')}\n"
                           f"{group.tail('replay')}")
    stats = json.loads((out / "stats.json").read_text())
    rep = json.loads((work / "replay.json").read_text())
    sent = rep["frames_sent"]
    rec = _server_record(stats, run="replay", pairs=pairs, fps=fps, width=size[0],
                         height=size[1], net=net, frames_sent=sent,
                         mbit_per_s=rep["mbit_per_s"],
                         mbit_per_s_per_pair=rep["mbit_per_s"] / pairs,
                         kb_per_pair_frame=rep["bytes_total"] / max(1, sent) / 1e3,
                         **injected)
    rec["drops"] = sent - stats["frames_displayed"]
    rec["sets_skipped"] = stats.get("dual_buffer", {}).get("skipped_sets")
    rec["net_dropped"] = sum(v.get("dropped_loss", 0) + v.get("dropped_queue", 0)
                             + v.get("dropped_partition", 0) for v in rep["link"].values())
    return _run_result(rec, stats, json.loads((out / "timeline.json").read_text()), probe)


def run_live(work: Path, *, size: tuple[int, int], fps: float, duration_s: float,
             view: tuple[int, int], preset: str, workers: int = 2,
             stereo_threads: int = 1, stalls: StallPlan | None = None) -> dict[str, Any]:
    port, tport = free_port(), free_port()
    scene_path = work / "live_scene.toml"
    scene = write_run_scene(scene_path, pairs=1, fps=fps, size=size, server_port=port,
                            trigger_port=tport)
    group = ProcessGroup(work / "logs-live")
    out = work / "live_server"
    group.start("server", "server", "--scene", str(scene_path), "--headless", "--out",
                str(out), "--duration", str(duration_s + 5), "--no-video", "--save-every",
                "50", "--size", f"{view[0]}x{view[1]}", "--display-fps", str(fps))
    group.start("client", "client", "--scene", str(scene_path), "--pair",
                scene.pairs[0].face, "--preset", preset, "--synthetic-frames", "25",
                "--workers", str(workers), "--stereo-threads", str(stereo_threads),
                "--cache-dir", str(work / "cache"), "--stats", str(work / "live_client.json"))
    probe = _start_probe(group, work, "live", duration_s + 5)
    inj = _injector(group, stalls)
    for _ in tqdm(range(int(duration_s + 7)), desc="live e2e", unit="s"):
        if group.wait("server", 1.0) is not None:
            break
    injected = _end_injection(inj)
    codes = group.stop()
    if codes.get("server") != 0:
        raise RuntimeError(f"e2e live run failed {codes}:\n{group.tail('server')}")
    stats = json.loads((out / "stats.json").read_text())
    client = json.loads((work / "live_client.json").read_text()) \
        if (work / "live_client.json").exists() else {}
    pair = next(iter(stats["pairs"].values()), {})
    span = stats.get("frame_sets") or 0
    rec = _server_record(stats, run="live", pairs=1, fps=fps, width=size[0], height=size[1],
                         net="loopback", frames_sent=client.get("frames_sent"),
                         mbit_per_s=pair.get("bytes", 0) * 8 / 1e6 / max(1.0, duration_s + 5),
                         displayed_fps=pair.get("displayed", 0) / max(1.0, duration_s + 5),
                         client_processed=client.get("processed"),
                         client_dropped_busy=client.get("dropped_busy"),
                         stage_ms={k[3:]: v for k, v in client.items() if k.startswith("ms_")},
                         frame_sets=span, **injected)
    sent = client.get("frames_sent") or 0
    rec["drops"] = max(0, sent - stats["frames_displayed"]) if sent else stats["drops"]
    # the first seconds include the client's start-up (rendering its loop): count from the
    # first displayed frame
    lat = json.loads((out / "timeline.json").read_text())
    times = [t for p in lat.values() for t, _ in p["latency"]]
    if len(times) > 1:
        rec["displayed_fps"] = (len(times) - 1) / (max(times) - min(times))
    return _run_result(rec, stats, lat, probe)


def plot(path: Path, runs: dict[str, dict[str, Any]]) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(len(runs), 2, figsize=(12, 3.6 * len(runs)), squeeze=False)
    for row, (name, run) in zip(axes, runs.items(), strict=True):
        rec = run["record"]
        for pair, tl in run["timeline"].items():
            lat = np.asarray(tl["latency"], float).reshape(-1, 2)
            if lat.size:
                row[0].plot(lat[:, 0], lat[:, 1], ".", ms=2, label=pair)
            rx = np.asarray(tl["received"], float).reshape(-1, 3)
            if rx.size:
                sec = np.floor(rx[:, 0])
                bins = np.unique(sec)
                row[1].plot(bins, [rx[sec == b, 1].sum() for b in bins], "-", label=pair)
        jitter = run.get("jitter")
        if jitter is not None:
            for i, (t, ms) in enumerate(jitter.stalls):
                end = t - run["t0_unix_s"]
                row[0].axvspan(end - ms / 1e3, end, color="0.6", alpha=0.5, lw=0,
                               label="host stall (probe)" if i == 0 else None)
        row[0].axhline(80 if rec["run"] == "replay" else 100, color="r", ls="--", lw=1,
                       label="p95 target")
        row[0].set(title=f"{name}: capture -> display latency (p95 "
                         f"{(rec['latency_ms_p95'] or 0):.0f} ms)",
                   xlabel="server time (s)", ylabel="ms")
        row[1].set(title=f"{name}: received Mbit/s per pair (total {rec['mbit_per_s']:.1f})",
                   xlabel="server time (s)", ylabel="Mbit/s")
        row[0].legend(fontsize=7, markerscale=4)
        row[1].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="relief bench e2e", description=summary(__doc__))
    parser.add_argument("--json", required=True, help="where to write the results")
    parser.add_argument("--plot", default=None, help="latency and bandwidth over time (PNG)")
    parser.add_argument("--quick", action="store_true", help="short runs (about 30 s)")
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--fps", type=float, default=25.0)
    parser.add_argument("--size", type=parse_size, default=(720, 576))
    parser.add_argument("--view-size", type=parse_size, default=(720, 576))
    parser.add_argument("--net", default="rate=100mbit,delay=2ms,jitter=1ms")
    parser.add_argument("--duration", type=float, default=None, help="seconds per run")
    parser.add_argument("--live-size", type=parse_size, default=(256, 256))
    parser.add_argument("--live-preset", default="fast")
    parser.add_argument("--live-workers", type=int, default=2)
    parser.add_argument("--live-stereo-threads", type=int, default=1)
    parser.add_argument("--catch-up-ms", type=float, default=None,
                        help="replay server's server.catch_up_ms (default: the scene's)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="run each this many times (a noisy host: report them all)")
    parser.add_argument("--inject-stall-ms", type=float, default=None,
                        help="freeze every process of a run for this long (SIGSTOP/SIGCONT), "
                             "as a host stall does (common.stall_injector)")
    parser.add_argument("--inject-every-s", type=float, default=2.0,
                        help="mean seconds between injected stalls (exponential, seeded)")
    parser.add_argument("--no-replay", action="store_true", help="skip the replay run")
    parser.add_argument("--no-live", action="store_true", help="skip the live run")
    parser.add_argument("--work", default=None, help="work folder (default: next to --json)")
    args = parser.parse_args(list(argv))
    duration = args.duration or (6.0 if args.quick else 20.0)
    work = Path(args.work) if args.work else Path(args.json).with_suffix("") .parent / "e2e_work"
    work.mkdir(parents=True, exist_ok=True)
    if args.repeat < 1:
        parser.error(f"--repeat must be >= 1, got {args.repeat}")
    runs: dict[str, dict[str, Any]] = {}
    for k in range(args.repeat):
        tag = f" #{k + 1}" if args.repeat > 1 else ""
        plan = StallPlan(args.inject_stall_ms, args.inject_every_s, seed=k) \
            if args.inject_stall_ms else None
        if not args.no_replay:
            runs["replay" + tag] = run_replay(
                work, pairs=args.pairs, fps=args.fps, size=args.size, net=args.net,
                duration_s=duration, record_frames=25 if args.quick else 50,
                view=args.view_size, catch_up_ms=args.catch_up_ms, stalls=plan)
        if not args.no_live:
            runs["live" + tag] = run_live(
                work, size=args.live_size, fps=args.fps, duration_s=duration,
                view=args.view_size, preset=args.live_preset, workers=args.live_workers,
                stereo_threads=args.live_stereo_threads, stalls=plan)
        for run in runs.values():
            run["record"].setdefault("repeat", k + 1)
    results = [r["record"] for r in runs.values()]
    write_report(args.json, results, bench="e2e", targets=TARGETS)
    if args.plot:
        plot(Path(args.plot), runs)
    print(format_table(results, COLUMNS))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
