"""Bounded soak: 5 replayed pairs at 25 fps into a headless server; is anything growing?

Records one short ground-truth clip per pair (``relief record --depth gt``), replays all
five in a loop (``relief replay --loop``, optionally through ``--net``) into ``relief
server --headless`` for ``--duration`` seconds, samples the server's and the replayer's
resident memory every second, and at the end reads the server's ``stats.json`` /
``timeline.json``. "Flat" means: the server's RSS in the last third of the run is within
``--rss-slack-mib`` of the middle third, the latency p95 of the last third is not more than
``--latency-slack-ms`` above the first third, and nothing was dropped as a backlog.
Queue lengths: the ingest's receive queue is bounded by its HWM; observable from outside
are the dual buffer's per-pair backlog at the end (taken in, neither shown nor dropped)
and the capture -> display latency over time (a growing queue would show as growth).

    python tests/reliability/soak.py --duration 180 --out /tmp/soak        # a few minutes
    python tests/reliability/soak.py --duration 20 --size 96x80 --out ...  # the slow test

Writes ``OUT/soak.json`` and prints a table; exits 1 if something was not flat.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from faultlib import Rig, read_stats, rss_kib  # noqa: E402

from common.cliargs import parse_size  # noqa: E402, summary
from common.scene import FACES  # noqa: E402


def _thirds(t: np.ndarray, v: np.ndarray) -> list[np.ndarray]:
    if t.size == 0:
        return [np.zeros(0)] * 3
    edges = np.linspace(t.min(), t.max(), 4)
    return [v[(t >= a) & (t <= b)] for a, b in zip(edges[:-1], edges[1:], strict=True)]


def run_soak(out: Path, *, duration_s: float, size: tuple[int, int], fps: float = 25.0,
             pairs: int = 5, clip_frames: int = 25, net: str = "",
             rss_slack_mib: float = 20.0, latency_slack_ms: float = 20.0) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    rig = Rig.make(out, pairs=pairs, fps=fps, size=size, trigger_mode="hardware")
    recs = []
    for face in FACES[:pairs]:
        rec = out / f"{face}.relrec"
        subprocess.run([sys.executable, "-m", "common.app.cli", "record", "--scene", str(rig.scene),
                        "--pair", face, "--out", str(rec), "--frames", str(clip_frames),
                        "--depth", "gt"], check=True, capture_output=True, timeout=600)
        recs.append(str(rec))
    server_out = out / "server"
    samples: list[dict[str, float]] = []
    try:
        rig.server("server", server_out, duration_s=duration_s + 60, view=f"{size[0]}x{size[1]}")
        args = ["replay", *recs, "--server", f"tcp://127.0.0.1:{rig.port}", "--loop",
                "--duration", str(duration_s), "--stats", str(out / "replay.json")]
        if net:
            args += ["--net", net]
        rig.group.start("replay", *args)
        t0 = time.monotonic()
        server_pid = rig.group.procs["server"].pid
        replay_pid = rig.group.procs["replay"].pid
        while rig.group.procs["replay"].poll() is None and time.monotonic() - t0 < duration_s + 30:
            try:
                samples.append({"t_s": time.monotonic() - t0,
                                "server_rss_mib": rss_kib(server_pid) / 1024,
                                "replay_rss_mib": rss_kib(replay_pid) / 1024})
            except OSError:
                break
            time.sleep(1.0)
        codes = rig.group.stop(["replay", "server"], grace_s=20)
    finally:
        rig.group.stop()
    stats, timeline = read_stats(server_out)
    t = np.array([s["t_s"] for s in samples])
    rss = np.array([s["server_rss_mib"] for s in samples])
    rss_thirds = _thirds(t, rss)
    lat_rows = [row for face in timeline.values() if isinstance(face, dict)
                for row in face.get("latency", [])]
    lat_t = np.array([r[0] for r in lat_rows]) if lat_rows else np.zeros(0)
    lat_ms = np.array([r[1] for r in lat_rows]) if lat_rows else np.zeros(0)
    lat_thirds = _thirds(lat_t, lat_ms)

    def p95(a: np.ndarray) -> float | None:
        return float(np.percentile(a, 95)) if a.size else None

    rss_growth = float(np.median(rss_thirds[2]) - np.median(rss_thirds[1])) \
        if rss_thirds[1].size and rss_thirds[2].size else None
    lat_first, lat_last = p95(lat_thirds[0]), p95(lat_thirds[2])
    per_pair = {name: {k: p[k] for k in ("received", "displayed", "dropped_late",
                                         "dropped_superseded", "stale_swaps")}
                for name, p in stats["pairs"].items()}
    # frames the dual buffer took in and has neither displayed nor dropped (for any reason it
    # counts, the start gate's included): its queue at the end
    buf = stats.get("dual_buffer", {}).get("pairs", {})
    backlog = {name: b["received"] - b["displayed"] - b["before_start"]
               - sum(v for k, v in b.items() if k.startswith("dropped_"))
               for name, b in buf.items()}
    flat_rss = rss_growth is not None and rss_growth <= rss_slack_mib
    flat_latency = lat_first is not None and lat_last is not None and \
        lat_last <= lat_first + latency_slack_ms
    result = {
        "duration_s": duration_s, "pairs": pairs, "fps": fps, "size": list(size), "net": net,
        "exit_codes": codes, "samples": samples,
        "server_rss_mib": {"start": float(rss[0]) if rss.size else None,
                           "middle_median": float(np.median(rss_thirds[1]))
                           if rss_thirds[1].size else None,
                           "end_median": float(np.median(rss_thirds[2]))
                           if rss_thirds[2].size else None,
                           "growth_last_vs_middle": rss_growth},
        "latency_ms_p95": {"first_third": lat_first, "last_third": lat_last},
        "frames_received": stats["frames_received"], "frames_displayed":
            stats["frames_displayed"], "drops": stats["drops"], "rejects": stats["rejects"],
        "render_fps": stats["render_fps"], "per_pair": per_pair,
        "buffer_backlog_at_end": backlog,
        # received but superseded before decoding, or swapped in and replaced before a render
        "received_not_displayed": {n: p["received"] - p["displayed"] for n, p in
                                   per_pair.items()},
        "flat": bool(flat_rss and flat_latency and max(backlog.values(), default=0) <= 2),
    }
    (out / "soak.json").write_text(json.dumps(result, indent=2))
    return result


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().split("\n")[0])
    parser.add_argument("--duration", type=float, default=180.0)
    parser.add_argument("--size", type=parse_size, default=(360, 288))
    parser.add_argument("--fps", type=float, default=25.0)
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--net", default="")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    r = run_soak(Path(args.out), duration_s=args.duration, size=args.size, fps=args.fps,
                 pairs=args.pairs, net=args.net)
    rs, lat = r["server_rss_mib"], r["latency_ms_p95"]
    print(f"soak {r['duration_s']:.0f} s, {r['pairs']} pairs @ {r['fps']:g} fps "
          f"{r['size'][0]}x{r['size'][1]}: received {r['frames_received']}, displayed "
          f"{r['frames_displayed']}, drops {r['drops']}, render {r['render_fps']:.1f} fps")
    print(f"server RSS MiB start {rs['start']}, middle {rs['middle_median']}, end "
          f"{rs['end_median']} (growth {rs['growth_last_vs_middle']})")
    print(f"latency p95 ms first third {lat['first_third']}, last third {lat['last_third']}")
    print(f"dual-buffer backlog at end per pair {r['buffer_backlog_at_end']}; flat: {r['flat']}")
    return 0 if r["flat"] else 1


if __name__ == "__main__":
    sys.exit(main())
