"""``relief bench e2e``: the whole system against its latency and bandwidth targets.

Real processes on this machine, latency from the capture instant, every loss counted:

1. **replay** (default ``--replay-depth estimated``): each pair recorded with ``relief record``
   through the real client chain (rectify, matte, stereo, post-processing, relief, encode;
   pairs one after another, as each studio pair has its own PC), then all pairs replayed
   together at the scene rate through the simulated studio network (default
   ``rate=100mbit,delay=2ms,jitter=1ms``) into a headless server. Each frame keeps its
   recorded capture -> send interval, so the latency is capture -> display. With
   ``--replay-depth gt`` the recordings are the scene's exact relief (no stereo, send =
   capture): that run is ``replay_gt`` and its latency is reported as ``send -> display``
   (``send_to_display_ms_*``; ``latency_ms_*`` stay empty), a figure of network and server
   alone.
2. **live**: one synthetic pair per ``--live-sizes`` entry (default 256x256 and 720x576) end
   to end — capture, the client chain, stream, decode, render — client and server sharing
   this machine's cores. The client is stopped first and the server after a drain, so
   every frame it captured is either displayed or lost somewhere.

3. **render_pc** (``--render-pc``): the render server alone, as the studio's render PC runs it
   (``run_render_pc``): the replay's recordings fed at their recorded rate by
   ``common.app.render_pc_feed`` (the network modelled ahead of time, nothing but sends on
   the cores), reporting frame sets displayed, receive -> display, display fps, the server's
   CPU per set split into decode / assemble / render, the PSNR of the 45 deg view at the
   render scale used against the full-scale render, and the host's other load beside them.
   Each such run adds a ``studio`` record: the client PC's capture -> send p95 + the modelled
   network's p95 + the render PC's receive -> display p95 against 150 ms (the whole-host
   replay above stays as a stress figure). ``--render-scale``, ``--decode-reduction`` and
   ``--uniform-decode`` set what the server does, so each of its savings can be measured.

Every record carries ``lost_<place>`` for each place of ``common.losses.PLACES`` (camera,
client busy/stale/error, send, network, server late/superseded/skipped/other; frames a
recording lacks count at the client places its counters name) and ``drops`` is their sum;
the server counts from its start gate (every pair delivering) to its end, and the live
``displayed_fps`` is the capture rate times the share of the run's frames displayed.

A host-jitter probe (``common.app.host_jitter``) runs beside each run: the stalls it sees are
reported (count, longest, share of the run) with the latency of the frames that no stall
touched (``latency_ms_p95_clear``), and drawn on the latency plot, so a slow or shared host
shows as what it is. ``--inject-stall-ms MS --inject-every-s S`` adds stalls of a known size
(``common.app.stall_injector``: every process of the run frozen together), so what a stall
costs can be measured on a quiet host too. Writes the bench JSON
(``common.bench.write_report``) and a plot of latency and bandwidth over time.

To reproduce (recordings are kept in the work folder, keyed by scene, frames and commit)::

    relief bench e2e --json out/e2e.json --plot out/e2e.png             # 20 s runs
    relief bench e2e --json out/e2e.json --quick --repeat 3             # 6 s runs, 3 times
    relief bench e2e --json out/rpc.json --render-pc --no-replay --no-live --repeat 3
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from common.app.host_jitter import HostJitter
from common.app.host_jitter import load as load_jitter
from common.app.launch import ProcessGroup, free_port, write_run_scene
from common.app.stall_injector import StallInjector, StallPlan
from common.bench import bench_parser, format_table, write_report
from common.bench.plots import pyplot, save_figure
from common.bench.takes import record_pairs
from common.bench.timing import cpu_samples_ms, host_busy_s, pid_cpu_s
from common.cliargs import parse_size
from common.losses import (
    PLACES,
    attribute,
    client_losses,
    drops,
    link_dropped,
    server_losses,
    total,
)

COLUMNS = ("run", "repeat", "pairs", "fps", "width", "height", "net", "latency",
           "frames_sent", "frames_displayed", "drops", "mbit_per_s", "latency_ms_p50",
           "latency_ms_p95", "latency_ms_p99", "send_to_display_ms_p95", "latency_ms_p95_clear",
           "displayed_fps", "host_stalls", "host_stall_max_ms", "injected_stalls", "render_fps",
           "meets_target")
LOSS_COLUMNS = ("run", "repeat", "drops", *(f"lost_{p}" for p in PLACES))

#: the issue's targets, as each run is judged (``meets_target`` in the JSON)
TARGETS = {"replay": "no drops, < 100 Mbit/s, latency p95 <= 80 ms (from capture)",
           "replay_gt": "not judged: send -> display only (no capture instant)",
           "live": ">= 25 fps displayed, latency p95 <= 100 ms"}


def meets_target(rec: dict[str, Any]) -> bool | None:
    """Whether one run's record meets its target (``TARGETS``; None: not judged)."""
    if rec.get("latency") == "send -> display":   # no capture instant: not the target's figure
        return None
    p95 = rec.get("latency_ms_p95")
    if p95 is None:
        return False
    if rec["run"] == "replay":
        return rec["drops"] == 0 and rec["mbit_per_s"] < 100.0 and p95 <= 80.0
    # the displayed rate is measured to a few 0.01 fps: 25 fps of capture shown whole is
    # 24.99-25.01, so "every frame shown" is what the >= 25 fps target asks for
    return rec["drops"] == 0 and round(rec.get("displayed_fps") or 0.0, 1) >= 25.0 \
        and p95 <= 100.0


def _record(scene_path: Path, faces: list[str], rec_dir: Path, frames: int, depth: str,
            preset: str | None) -> list[Path]:
    """One recording per pair in ``rec_dir/<depth>`` (``common.bench.takes``): ``estimated``
    through the real client chain at ``preset``, ``gt`` the scene's exact relief (no stereo)."""
    estimated = depth == "estimated"
    return record_pairs(scene_path, faces, rec_dir / depth, frames=frames, depth=depth,
                        preset=preset if estimated else None,
                        cache_dir=rec_dir / "cache" if estimated else None)


def name_latency(rec: dict[str, Any], latency_from: dict[str, str]) -> None:
    """Name a replay record's latency by where its recordings start it (the replay's
    ``latency_from`` per pair): capture -> display, or send -> display for ground-truth
    recordings, whose figures move to ``send_to_display_ms_*`` (``latency_ms_*`` empty) so
    they are never read as latency from the capture instant."""
    origins = set(latency_from.values())
    if len(origins) != 1:
        raise RuntimeError(f"the recordings start their latency at different points "
                           f"({latency_from}): replay pipeline and ground-truth recordings apart")
    origin = origins.pop()
    rec["latency"] = f"{origin} -> display"
    if origin == "send":
        for q in ("p50", "p95", "p99"):
            rec[f"send_to_display_ms_{q}"] = rec.get(f"latency_ms_{q}")
            rec[f"latency_ms_{q}"] = None


def _loss_fields(losses: dict[str, int]) -> dict[str, int]:
    """The flat record's ``lost_<place>`` fields and ``drops`` (their sum)."""
    return {"drops": drops(losses), **{f"lost_{k}": v for k, v in losses.items()}}


def _server_record(stats: dict[str, Any], **extra: Any) -> dict[str, Any]:
    lat = stats["latency_ms"]
    return {**extra, "frames_displayed": stats["frames_displayed"],
            "frames_received": stats["frames_received"],
            "server_drops": stats["drops"], "rejects": stats["rejects"],
            "latency_ms_p50": lat["p50"], "latency_ms_p95": lat["p95"],
            "latency_ms_p99": lat["p99"], "render_fps": stats["render_fps"],
            "deadline_swaps": stats.get("dual_buffer", {}).get("deadline_swaps"),
            "frames_before_start": stats.get("frames_before_start"),
            "frames_after_end": stats.get("frames_after_end")}


def _wait_log(group: ProcessGroup, line: str, timeout_s: float = 60.0) -> None:
    """Until the server's log says ``line`` (it listens only after its renderer warmed up,
    seconds on a loaded host; its run starts when every pair has delivered)."""
    end = time.monotonic() + timeout_s
    log = group.log_dir / "server.log"
    while time.monotonic() < end:
        for name, proc in group.procs.items():
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited ({proc.returncode}) while the bench waited "
                                   f"for '{line}':\n{group.tail(name)}")
        if log.exists() and line in log.read_text(errors="replace"):
            return
        time.sleep(0.2)
    raise RuntimeError(f"the server did not say '{line}' within {timeout_s:g} s:\n"
                       f"{group.tail('server')}")


def _check_exits(run: str, group: ProcessGroup, codes: dict[str, int],
                 names: Sequence[str]) -> None:
    """Fail ``run`` with the tails of the logs of ``names`` unless each of them exited 0."""
    if any(codes.get(name) != 0 for name in names):
        raise RuntimeError(f"{run} failed {codes}:\n"
                           + "\n".join(group.tail(name) for name in names))


def _start_probe(group: ProcessGroup, work: Path, name: str, seconds: float) -> Path:
    out = work / f"host_jitter_{name}.json"
    out.unlink(missing_ok=True)
    group.start("host_jitter", "--seconds", str(seconds), "--json", str(out),
                module="common.app.host_jitter")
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
               depth: str = "estimated", preset: str | None = None,
               catch_up_ms: float | None = None,
               stalls: StallPlan | None = None) -> dict[str, Any]:
    port, tport = free_port(), free_port()
    scene_path = work / "replay_scene.toml"
    scene = write_run_scene(scene_path, pairs=pairs, fps=fps, size=size, server_port=port,
                            trigger_port=tport, trigger_mode="hardware",
                            catch_up_ms=catch_up_ms)
    faces = [p.face for p in scene.pairs]
    # a pipeline recording covers the whole run once (what the client lost is in it once);
    # a ground-truth one is short and loops
    frames = int(round((duration_s + 1) * fps)) if depth == "estimated" else record_frames
    recs = _record(scene_path, faces, work / "recordings", frames, depth, preset)
    group = ProcessGroup(work / "logs-replay")
    out = work / "replay_server"
    group.start("server", "server", "--scene", str(scene_path), "--headless", "--out",
                str(out), "--duration", str(duration_s + 6), "--no-video", "--save-every", "50",
                "--size", f"{view[0]}x{view[1]}", "--no-trigger", "--display-fps",
                str(fps))
    _wait_log(group, "server listening on")
    probe = _start_probe(group, work, "replay", duration_s + 2)
    group.start("replay", "replay", *map(str, recs), "--server", scene.server.address,
                "--net", net, *(["--loop"] if depth == "gt" else []), "--duration",
                str(duration_s), "--stats", str(work / "replay.json"))
    inj = _injector(group, stalls)
    for _ in tqdm(range(int(duration_s + 3)), desc="replay e2e", unit="s"):
        if group.wait("replay", 1.0) is not None:
            break
    time.sleep(1.0)   # drain: what is in flight is displayed before the server stops
    injected = _end_injection(inj)
    _check_exits("e2e replay", group, group.stop(), ("server", "replay"))
    stats = json.loads((out / "stats.json").read_text())
    rep = json.loads((work / "replay.json").read_text())
    sent = rep["frames_sent"]
    gt = depth == "gt"
    losses = total(server_losses(stats),
                   {"send": sum(rep["dropped_busy"].values()),
                    "network": sum(link_dropped(v) for v in rep["link"].values())},
                   # frames missing from a recording: where its client's counters say
                   *(attribute(rep["recorded_gaps"].get(f, 0),
                               client_losses(rep["client_counters"].get(f) or {}))
                     for f in faces))
    rec = _server_record(stats, run="replay_gt" if gt else "replay", pairs=pairs, fps=fps,
                         width=size[0], height=size[1], net=net, frames_sent=sent,
                         recording=depth, mbit_per_s=rep["mbit_per_s"],
                         mbit_per_s_per_pair=rep["mbit_per_s"] / pairs,
                         kb_per_pair_frame=rep["bytes_total"] / max(1, sent) / 1e3,
                         recorded_gaps=sum(rep["recorded_gaps"].values()),
                         **_loss_fields(losses), **injected)
    name_latency(rec, rep["latency_from"])
    rec["sets_skipped"] = stats.get("dual_buffer", {}).get("skipped_sets")
    return _run_result(rec, stats, json.loads((out / "timeline.json").read_text()), probe)


def run_live(work: Path, *, size: tuple[int, int], fps: float, duration_s: float,
             view: tuple[int, int], preset: str | None, workers: int = 2,
             stereo_threads: int = 1, stalls: StallPlan | None = None) -> dict[str, Any]:
    port, tport = free_port(), free_port()
    tag = f"{size[0]}x{size[1]}"
    scene_path = work / f"live_scene_{tag}.toml"
    scene = write_run_scene(scene_path, pairs=1, fps=fps, size=size, server_port=port,
                            trigger_port=tport)
    group = ProcessGroup(work / f"logs-live-{tag}")
    out = work / f"live_server_{tag}"
    client_json = work / f"live_client_{tag}.json"
    client_json.unlink(missing_ok=True)
    group.start("server", "server", "--scene", str(scene_path), "--headless", "--out",
                str(out), "--duration", str(duration_s + 700), "--no-video", "--save-every",
                "50", "--size", f"{view[0]}x{view[1]}", "--display-fps", str(fps))
    group.start("client", "client", "--scene", str(scene_path), "--pair",
                scene.pairs[0].face, *(["--preset", preset] if preset else []),
                "--synthetic-frames", "50", "--workers", str(workers), "--stereo-threads",
                str(stereo_threads), "--cache-dir", str(work / "recordings" / "cache"),
                "--stats", str(client_json))
    # the run starts at the server's start gate: the client's start-up (rendering its
    # synthetic loop the first time, compiling its kernels on the first frames) is not in it
    _wait_log(group, "run starts at trigger index", 600.0)
    probe = _start_probe(group, work, f"live_{tag}", duration_s + 2)
    inj = _injector(group, stalls)
    for _ in tqdm(range(int(duration_s)), desc=f"live e2e {tag}", unit="s"):
        if group.wait("server", 1.0) is not None:
            break
    injected = _end_injection(inj)
    # the client first (it drains what it has in flight), then the server after a drain:
    # every frame the client captured is then displayed or lost at a named place
    client_rc = group.stop(["client"], grace_s=10.0).get("client")
    time.sleep(1.5)
    codes = group.stop()
    codes["client"] = client_rc if client_rc is not None else -1
    _check_exits("e2e live run", group, codes, ("server", "client"))
    stats = json.loads((out / "stats.json").read_text())
    client = json.loads(client_json.read_text()) if client_json.exists() else {}
    face = scene.pairs[0].face
    pair = stats["pairs"].get(face, {})
    trig = stats.get("trigger", {})
    # the frames lost before the server, exactly (trigger gaps), where the counters say
    upstream = attribute(pair.get("upstream_gaps", 0),
                         client_losses(client, stats.get("client_stats_at_start", {}).get(face)),
                         {"camera": int(trig.get("skipped_ticks", 0))})
    losses = total(upstream, server_losses(stats))
    fields = _loss_fields(losses)
    in_run = pair.get("displayed", 0) + fields["drops"] + pair.get("after_end", 0)
    if not pair.get("displayed"):
        raise RuntimeError(f"the live {tag} run displayed no frame:\n{group.tail('client')}")
    rec = _server_record(stats, run="live", pairs=1, fps=fps, width=size[0], height=size[1],
                         net="loopback", latency="capture -> display",
                         frames_sent=client.get("frames_sent"),
                         mbit_per_s=pair.get("bytes", 0) * 8 / 1e6 / max(1.0, in_run / fps),
                         # over the whole run: every capture instant counts, shown or not
                         displayed_fps=fps * pair.get("displayed", 0) / max(1, in_run),
                         run_s=in_run / fps, client_processed=client.get("processed"),
                         stage_ms={k[3:]: v for k, v in client.items() if k.startswith("ms_")},
                         frame_sets=stats.get("frame_sets"), preset=preset or "default",
                         **fields, **injected)
    return _run_result(rec, stats, json.loads((out / "timeline.json").read_text()), probe)


# ------------------------------------------------------------------------ the render PC alone

#: the render PC's and the studio's targets (issue 20; DESIGN.md "Per machine")
RENDER_PC_TARGET = (">= 99 % of frame sets displayed, receive -> display p95 <= 60 ms, "
                    ">= 25 fps displayed, the 45 deg view within 1 dB of the full-scale render")
STUDIO_TARGET_MS = 150.0
RENDER_PC_COLUMNS = ("repeat", "render_scale", "decode_reduction", "uniform_decode",
                     "sets_total", "sets_displayed", "sets_displayed_pct",
                     "ms_receive_to_display_p50", "ms_receive_to_display_p95", "display_fps",
                     "cpu_ms_per_set_decode", "cpu_ms_per_set_assemble",
                     "cpu_ms_per_set_render", "sets_per_s_cpu_bound_2cores",
                     "server_cpu_cores", "feed_cpu_pct",
                     "psnr_db", "psnr_loss_db", "load_1m", "others_cpu_cores", "meets_target")
STUDIO_COLUMNS = ("repeat", "ms_client_p95", "ms_network_p95", "ms_render_p95",
                  "ms_total_p95", "target_ms", "meets_target", "client_source")


def render_pc_meets_target(rec: dict[str, Any]) -> bool:
    """The render PC's target (``RENDER_PC_TARGET``) on one ``render_pc`` record."""
    p95 = rec.get("ms_receive_to_display_p95")
    loss = rec.get("psnr_loss_db")
    return (rec["sets_displayed_pct"] >= 99.0 and p95 is not None and p95 <= 60.0
            and round(rec["display_fps"], 1) >= 25.0 and (loss is None or loss <= 1.0))


def studio_record(render_pc: dict[str, Any], client_p95_ms: float, client_source: str,
                  network_p95_ms: float) -> dict[str, Any]:
    """The studio's budget: the client PC's capture -> send p95, the network's p95 and the
    render PC's receive -> display p95, and their sum against ``STUDIO_TARGET_MS``. (A sum of
    p95s bounds the p95 of the sum from above: the parts are measured apart.)"""
    render = render_pc["ms_receive_to_display_p95"]
    total = client_p95_ms + network_p95_ms + (render if render is not None else float("nan"))
    return {"run": "studio", "kind": "studio", "repeat": render_pc.get("repeat"),
            "ms_client_p95": client_p95_ms, "ms_network_p95": network_p95_ms,
            "ms_render_p95": render, "ms_total_p95": total, "target_ms": STUDIO_TARGET_MS,
            "meets_target": bool(total <= STUDIO_TARGET_MS), "client_source": client_source,
            "net": render_pc.get("net")}


def client_p95(recordings: Sequence[Path], client_stats: Path | None = None
               ) -> tuple[float, str]:
    """The client PC's capture -> send p95 (ms) and where it came from: a ``relief client
    --stats`` JSON (``ms_capture_to_send_p95``), else the counters at the end of each
    recording (the worst pair), else the p95 of the recorded frames' capture -> send
    intervals (the worst pair): all measured by the real client chain, one pair at a time."""
    if client_stats is not None:
        counters = json.loads(client_stats.read_text())
        value = counters.get("ms_capture_to_send_p95")
        if value is None:
            raise RuntimeError(f"{client_stats}: no ms_capture_to_send_p95 in the client's "
                               f"--stats counters")
        return float(value), f"client stats {client_stats.name}"
    from common.app.render_pc_feed import load_recording
    recs = [load_recording(p) for p in recordings]
    counted = [r.counters.get("ms_capture_to_send_p95") for r in recs if r.counters]
    if counted and len(counted) == len(recs) and all(v is not None for v in counted):
        return float(max(counted)), "recordings' client counters (worst pair)"
    worst = max(float(np.percentile([iv for _, iv in r.frames.values()], 95)) / 1e6
                for r in recs)
    return worst, "recorded capture -> send intervals (worst pair)"


def view_psnr(scene_path: Path, recordings: Sequence[Path], *, view: tuple[int, int],
              render_scale: float, reduction: int, uniform_decode: bool,
              synthetic_frames: int = 50) -> dict[str, float]:
    """PSNR over the object of the 45 deg view (between the front and right pairs) of the
    latest trigger index every recording holds, against the synthetic walker's exact render,
    as the server draws it (decoded at ``reduction``, the pairs the view sees obliquely or
    not at all coarser unless ``uniform_decode`` (``ingest.ViewInterest``), drawn at
    ``render_scale``) and at full scale (full decode, render scale 1): ``psnr_db``,
    ``psnr_full_db`` and ``psnr_loss_db`` (their difference).
    The recordings' synthetic loop is ``synthetic_frames`` long (relief record's default)."""
    from common.bench.quality import object_region, view_quality
    from common.geometry import StereoRig
    from common.protocol.codecs import EncodedFrame, decode_frame
    from common.protocol.tracks import load_track
    from common.scene import load_scene
    from common.synthetic.groundtruth import walker_for
    from render_server.bench import truth_view
    from render_server.gl import headless_context, offscreen_target, release_target
    from render_server.ingest import ViewInterest, decoded_camera
    from render_server.render import ReliefConfig, ReliefRenderer, face_from_decoded
    from render_server.render.face import FaceTexture
    scene = load_scene(scene_path)
    frames = {track.name: track.packets() for track in map(load_track, recordings)}
    index = max(set.intersection(*(set(f) for f in frames.values())))
    time_s = (index % synthetic_frames) / scene.frames.fps
    cameras = {p.face: StereoRig.from_pair(p, scene, size=(scene.frames.width,
                                                           scene.frames.height)).rect_left
               for p in scene.pairs}
    ctx = headless_context()
    target = offscreen_target(ctx, *view)
    target.use()
    cam, sil, truth = truth_view(scene, walker_for(scene), 45.0, view, time_s)
    def faces(r: int, per_pair: bool) -> list[FaceTexture]:
        interest = ViewInterest({k: c.centre_m for k, c in cameras.items()},
                                np.asarray(scene.box.centre_m), reduction=r)
        interest.look_from(cam.centre_m)
        out = []
        for pair, packets in frames.items():
            msg = packets[index]
            img = decode_frame(EncodedFrame(msg.crop, msg.color, msg.mask, msg.depth),
                               msg.width, msg.height,
                               reduction=interest.reduction_for(pair) if per_pair else r)
            out.append(face_from_decoded(decoded_camera(cameras[pair], img), img, pair,
                                         scene.box))
        return out

    def cpu_ms(fn: Any, repeats: int) -> float:
        """The least process CPU time (ms) of ``fn`` over ``repeats`` calls after one: what a
        shared host distorts least."""
        return min(cpu_samples_ms(fn, repeats=repeats, warmup=1))

    def psnr(scale: float, r: int, per_pair: bool) -> tuple[float, float, float]:
        renderer = ReliefRenderer(ctx, *view, scene.box, background=scene.background.plate_bgr,
                                  config=ReliefConfig(render_scale=scale))
        try:
            shown = faces(r, per_pair)
            renderer.set_faces(shown)
            renderer.render(cam)
            ours = renderer.read_rgb()[..., ::-1].copy()
            q = view_quality(ours, truth, object_region(sil, renderer.read_depth_m())).psnr_db

            def decode() -> None:
                for f in faces(r, per_pair):
                    f.crop_texels  # noqa: B018 - the texels, as the decode threads build them

            def draw() -> None:
                for f in shown:
                    renderer.update_face(f)
                renderer.render(cam)
                ctx.finish()
            return q, cpu_ms(decode, 4), cpu_ms(draw, 6)
        finally:
            renderer.release()
    try:
        used, dec_ms, draw_ms = psnr(render_scale, reduction, not uniform_decode)
        full, _, _ = psnr(1.0, 1, False)
    finally:
        release_target(target)
        ctx.release()
    # in-process CPU of one frame set: the five frames decoded into faces, their uploads and
    # one render of the view (least of several: the parts' own cost on a shared host)
    return {"psnr_db": used, "psnr_full_db": full, "psnr_loss_db": full - used,
            "psnr_time_s": time_s, "inproc_cpu_ms_decode_per_set": dec_ms,
            "inproc_cpu_ms_upload_render": draw_ms}


def run_render_pc(work: Path, *, pairs: int, fps: float, size: tuple[int, int],
                  view: tuple[int, int], net: str, duration_s: float, render_scale: float,
                  decode_reduction: int | None = None, uniform_decode: bool = False,
                  preset: str | None = None, quality: bool = True,
                  recordings: Sequence[Path] | None = None,
                  client_timing: str = "steady") -> dict[str, Any]:
    """The render server alone at studio load: ``pairs`` recordings of the real client chain
    (``relief record --depth estimated``, one pair after another) fed at their recorded rate
    by ``common.app.render_pc_feed`` (the studio network modelled ahead of time, no proxy in
    the path) into a headless server drawing ``view`` at ``render_scale``, decoding at
    ``decode_reduction`` (None: what the view needs), the pairs the view sees obliquely or
    not at all coarser unless ``uniform_decode``. Returns the ``render_pc`` record, the
    feed's figures and the recordings. The server's CPU is read from /proc over the feed, the decode
    workers' share from its own counters; the host's other load (every process but these
    two) is measured beside it. ``client_timing``: see ``render_pc_feed.plan_feed``.
    ``recordings`` (one per pair, of this bench's scene, e.g. an
    earlier run's) are fed instead of recording the pairs again."""
    from render_server.ingest import decode_reduction as needed_reduction
    port, tport = free_port(), free_port()
    scene_path = work / "render_pc_scene.toml"
    scene = write_run_scene(scene_path, pairs=pairs, fps=fps, size=size, server_port=port,
                            trigger_port=tport, trigger_mode="hardware")
    faces = [p.face for p in scene.pairs]
    recs = list(recordings) if recordings else _record(
        scene_path, faces, work / "recordings", int(round((duration_s + 1) * fps)),
        "estimated", preset)
    reduction = decode_reduction or needed_reduction(render_scale, view, size)
    group = ProcessGroup(work / "logs-render-pc")
    out = work / "render_pc_server"
    feed_json = work / "render_pc_feed.json"
    feed_json.unlink(missing_ok=True)
    server = group.start("server", "server", "--scene", str(scene_path), "--headless", "--out",
                         str(out), "--duration", str(duration_s + 60), "--no-video",
                         "--save-every", "100000", "--size", f"{view[0]}x{view[1]}",
                         "--no-trigger", "--display-fps", str(fps), "--render-scale",
                         str(render_scale), "--decode-reduction", str(reduction),
                         *(["--uniform-decode"] if uniform_decode else []))
    _wait_log(group, "server listening on")
    load0 = os.getloadavg()[0]
    cpu0, host0, t0 = pid_cpu_s(server.pid), host_busy_s(), time.monotonic()
    group.start("feed", *map(str, recs), "--server", scene.server.address, "--net", net,
                "--duration", str(duration_s), "--stats", str(feed_json), "--client-timing",
                client_timing, module="common.app.render_pc_feed")
    for _ in tqdm(range(int(duration_s + 30)), desc="render PC", unit="s"):
        if group.wait("feed", 1.0) is not None:
            break
    time.sleep(1.0)   # drain: what arrived is displayed before the server stops
    cpu1, host1, t1 = pid_cpu_s(server.pid), host_busy_s(), time.monotonic()
    load1 = os.getloadavg()[0]
    _check_exits("render PC run", group, group.stop(), ("server", "feed"))
    stats = json.loads((out / "stats.json").read_text())
    fed = json.loads(feed_json.read_text())
    rec = render_pc_record(stats, fed, pairs=pairs, fps=fps, size=size, view=view, net=net,
                           render_scale=render_scale, reduction=reduction,
                           uniform_decode=uniform_decode, server_cpu_s=cpu1 - cpu0,
                           wall_s=t1 - t0, host_busy_s=host1 - host0,
                           load_1m=max(load0, load1))
    if quality:
        rec.update(view_psnr(scene_path, recs, view=view, render_scale=render_scale,
                             reduction=reduction, uniform_decode=uniform_decode))
    rec["meets_target"] = render_pc_meets_target(rec)
    return {"record": rec, "feed": fed, "recordings": recs}


def render_pc_record(stats: dict[str, Any], fed: dict[str, Any], *, pairs: int, fps: float,
                     size: tuple[int, int], view: tuple[int, int], net: str,
                     render_scale: float, reduction: int, uniform_decode: bool,
                     server_cpu_s: float, wall_s: float, host_busy_s: float,
                     load_1m: float) -> dict[str, Any]:
    """The ``render_pc`` record from the server's ``stats.json`` and the feed's figures.

    sets_total: the sets fed from the run's first trigger index (the server's start gate)
    on; sets_displayed: the fronts handed to the renderer with every pair's frame of their
    own index (a set shown with a stale pair does not count). CPU per set: the decode
    workers' thread time (decode; assemble = building the relief face and the dual buffer),
    the rest of the server process (render: the GL thread, llvmpipe's threads, the ingest
    loop) per set fed."""
    dual = stats.get("dual_buffer", {})
    first = dual.get("gate_first_index") or 0
    sets_total = max(0, int(fed["last_index"]) - int(first) + 1)
    shown = int(dual.get("handed_out_complete", 0))
    cpu = stats.get("cpu_s", {})
    decode_s, deliver_s = float(cpu.get("decode", 0.0)), float(cpu.get("deliver", 0.0))
    sets = max(1, int(fed["sets"]))
    rx = stats["stage_ms"].get("receive_display", {})
    lost = server_losses(stats)
    lost["network"] = int(fed["network_dropped"])
    lost["send"] = int(sum(fed["dropped_busy"].values()))
    return {
        "run": "render_pc", "kind": "render_pc", "pairs": pairs, "fps": fps,
        "width": size[0], "height": size[1], "view_width": view[0], "view_height": view[1],
        "net": net, "render_scale": render_scale, "decode_reduction": reduction,
        "uniform_decode": uniform_decode, "sets_total": sets_total, "sets_displayed": shown,
        "sets_displayed_pct": 100.0 * shown / max(1, sets_total),
        "fronts_displayed": dual.get("handed_out"), "deadline_swaps": dual.get("deadline_swaps"),
        "sets_skipped": dual.get("skipped_sets"), "sets_left_out": fed["sets_left_out"],
        "ms_receive_to_display_p50": rx.get("p50"), "ms_receive_to_display_p95": rx.get("p95"),
        "ms_receive_to_display_max": rx.get("max"),
        "latency_ms_p95": stats["latency_ms"]["p95"], "display_fps": stats["render_fps"],
        "cpu_ms_per_set_decode": decode_s * 1e3 / sets,
        "cpu_ms_per_set_assemble": deliver_s * 1e3 / sets,
        "cpu_ms_per_set_render": max(0.0, server_cpu_s - decode_s - deliver_s) * 1e3 / sets,
        "cpu_ms_per_set_total": server_cpu_s * 1e3 / sets,
        # the sets per second two cores give at that CPU cost if nothing else runs (an upper
        # bound, as the client bench's fps_cpu_bound_2cores): what a shared host shows least
        "sets_per_s_cpu_bound_2cores": 2.0 * sets / max(server_cpu_s, 1e-9),
        "server_cpu_cores": server_cpu_s / max(wall_s, 1e-9),
        "feed_cpu_pct": fed["cpu_pct_of_core"], "feed_late_sends": fed["late_sends"],
        "network_ms_p95": fed["network_ms_p95"], "client_timing": fed.get("timing"),
        "load_1m": load_1m,
        "others_cpu_cores": max(0.0, host_busy_s - server_cpu_s - float(fed["cpu_s"]))
        / max(wall_s, 1e-9),
        **_loss_fields(lost)}


def plot(path: Path, runs: dict[str, dict[str, Any]]) -> None:
    plt = pyplot()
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
        p95 = rec.get("latency_ms_p95") or rec.get("send_to_display_ms_p95") or 0
        row[0].set(title=f"{name}: {rec['latency']} latency (p95 {p95:.0f} ms)",
                   xlabel="server time (s)", ylabel="ms")
        row[1].set(title=f"{name}: received Mbit/s per pair (total {rec['mbit_per_s']:.1f})",
                   xlabel="server time (s)", ylabel="Mbit/s")
        for ax in row:
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7, markerscale=4)
    save_figure(fig, path, dpi=110)


def main(argv: Sequence[str]) -> int:
    parser = bench_parser("e2e", __doc__, json_required=True,
                          plot="latency and bandwidth over time",
                          quick="6 s runs instead of 20 s, 25 recorded frames instead of 50",
                          repeat="run each this many times (a noisy host: report them all; "
                                 "default 1)")
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--fps", type=float, default=25.0)
    parser.add_argument("--size", type=parse_size, default=(720, 576))
    parser.add_argument("--view-size", type=parse_size, default=(720, 576))
    parser.add_argument("--net", default="rate=100mbit,delay=2ms,jitter=1ms")
    parser.add_argument("--duration", type=float, default=None, help="seconds per run")
    parser.add_argument("--replay-depth", choices=("estimated", "gt"), default="estimated",
                        help="recordings through the client chain (latency from capture) or "
                             "the exact relief (send -> display; network and server only)")
    parser.add_argument("--record-preset", default=None,
                        help="stereo preset of the recording clients (default: the client's)")
    parser.add_argument("--live-sizes", default="256x256,720x576",
                        help="one live one-pair run per size, comma-separated")
    parser.add_argument("--live-preset", default=None,
                        help="stereo preset of the live client (default: the client's)")
    parser.add_argument("--live-workers", type=int, default=2)
    parser.add_argument("--live-stereo-threads", type=int, default=1)
    parser.add_argument("--catch-up-ms", type=float, default=None,
                        help="replay server's server.catch_up_ms (default: the scene's)")
    parser.add_argument("--inject-stall-ms", type=float, default=None,
                        help="freeze every process of a run for this long (SIGSTOP/SIGCONT), "
                             "as a host stall does (common.app.stall_injector)")
    parser.add_argument("--inject-every-s", type=float, default=2.0,
                        help="mean seconds between injected stalls (exponential, seeded)")
    parser.add_argument("--render-pc", action="store_true",
                        help="also measure the render server alone at studio load (a "
                             "render_pc and a studio record per repeat)")
    parser.add_argument("--render-scale", type=float, default=0.4,
                        help="render PC run: the server's --render-scale (default 0.4, the "
                             "server's auto at 720x576)")
    parser.add_argument("--decode-reduction", type=int, default=None, choices=(1, 2, 4, 8),
                        help="render PC run: the server's --decode-reduction (default: what "
                             "the view needs at the render scale)")
    parser.add_argument("--uniform-decode", action="store_true",
                        help="render PC run: decode every pair at --decode-reduction, whatever "
                             "the view sees of it")
    parser.add_argument("--recordings", nargs="+", default=None, metavar="REC",
                        help="render PC run: feed these recordings (one per pair, of the "
                             "bench's scene) instead of recording the pairs")
    parser.add_argument("--client-timing", choices=("steady", "recorded"), default="steady",
                        help="render PC run: every frame sent the recordings' median capture "
                             "-> send interval after capture (steady: the render PC alone), or "
                             "each its own (recorded: the recording clients' jitter too)")
    parser.add_argument("--client-stats", default=None,
                        help="a relief client --stats JSON whose ms_capture_to_send_p95 is "
                             "the studio sum's client figure (default: the recordings')")
    parser.add_argument("--no-replay", action="store_true", help="skip the replay run")
    parser.add_argument("--no-live", action="store_true", help="skip the live run")
    parser.add_argument("--work", default=None, help="work folder (default: next to --json)")
    args = parser.parse_args(list(argv))
    duration = args.duration or (6.0 if args.quick else 20.0)
    work = Path(args.work) if args.work else Path(args.json).with_suffix("") .parent / "e2e_work"
    work.mkdir(parents=True, exist_ok=True)
    repeat = args.repeat or 1
    live_sizes = [parse_size(t.strip()) for t in args.live_sizes.split(",") if t.strip()]
    runs: dict[str, dict[str, Any]] = {}
    render_pc: dict[str, dict[str, Any]] = {}
    studio: dict[str, dict[str, Any]] = {}
    for k in range(repeat):
        tag = f" #{k + 1}" if repeat > 1 else ""
        plan = StallPlan(args.inject_stall_ms, args.inject_every_s, seed=k) \
            if args.inject_stall_ms else None
        if not args.no_replay:
            name = "replay" if args.replay_depth == "estimated" else "replay_gt"
            runs[name + tag] = run_replay(
                work, pairs=args.pairs, fps=args.fps, size=args.size, net=args.net,
                duration_s=duration, record_frames=25 if args.quick else 50,
                view=args.view_size, depth=args.replay_depth, preset=args.record_preset,
                catch_up_ms=args.catch_up_ms, stalls=plan)
        if not args.no_live:
            for live_size in live_sizes:
                runs[f"live {live_size[0]}x{live_size[1]}{tag}"] = run_live(
                    work, size=live_size, fps=args.fps, duration_s=duration,
                    view=args.view_size, preset=args.live_preset, workers=args.live_workers,
                    stereo_threads=args.live_stereo_threads, stalls=plan)
        if args.render_pc:
            rpc = run_render_pc(work, pairs=args.pairs, fps=args.fps, size=args.size,
                                view=args.view_size, net=args.net, duration_s=duration,
                                render_scale=args.render_scale,
                                decode_reduction=args.decode_reduction,
                                uniform_decode=args.uniform_decode, preset=args.record_preset,
                                recordings=[Path(r) for r in args.recordings]
                                if args.recordings else None,
                                client_timing=args.client_timing)
            rpc["record"]["repeat"] = k + 1
            client_ms, source = client_p95(
                rpc["recordings"], Path(args.client_stats) if args.client_stats else None)
            studio[f"studio{tag}"] = studio_record(rpc["record"], client_ms, source,
                                                   rpc["feed"]["network_ms_p95"])
            render_pc[f"render_pc{tag}"] = rpc["record"]
        for run in runs.values():
            run["record"].setdefault("repeat", k + 1)
    results = [r["record"] for r in runs.values()] + list(render_pc.values()) \
        + list(studio.values())
    write_report(args.json, results, bench="e2e",
                 targets={**TARGETS, "render_pc": RENDER_PC_TARGET,
                          "studio": f"client p95 + network p95 + render PC p95 <= "
                                    f"{STUDIO_TARGET_MS:g} ms"})
    if args.plot and runs:
        plot(Path(args.plot), runs)
    whole = [r["record"] for r in runs.values()]
    if whole:
        print(format_table(whole, COLUMNS))
        print("\nwhere frames were lost (drops = their sum):")
        print(format_table(whole, LOSS_COLUMNS))
    if render_pc:
        print(f"\nrender PC alone ({RENDER_PC_TARGET}):")
        print(format_table(list(render_pc.values()), RENDER_PC_COLUMNS))
        print(f"\nstudio budget (target {STUDIO_TARGET_MS:g} ms):")
        print(format_table(list(studio.values()), STUDIO_COLUMNS))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
