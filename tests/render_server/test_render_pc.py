"""The render PC's parts, without processes: the decoded grid's camera, the per-pair
reduction the view asks for, the ingest decoding with it, the render loop's receive ->
display samples, the feed plan (recordings re-indexed, the network modelled on a virtual
clock) and the bench's render_pc / studio records."""

from __future__ import annotations

import time
from typing import Any

import msgpack
import numpy as np
import pytest

from common.app.e2e_bench import render_pc_meets_target, render_pc_record, studio_record
from common.app.render_pc_feed import Recorded, plan_feed, restamp
from common.camera import PinholeCamera
from common.geometry import StereoRig
from common.netsim import MTU_BYTES
from common.protocol import codecs, wire
from common.scene import SceneConfig
from render_server.dual_buffer import DualBuffer
from render_server.ingest import (
    IngestConfig,
    ViewInterest,
    ZmqFrameReceiver,
    decode_reduction,
    decoded_camera,
)
from render_server.render_loop import RedrawPolicy, RenderLoop
from render_server.services import ServerOptions, ViewControl
from render_server.stats import ServerStats


def _packet(pair: str = "front", index: int = 5, crop_xy: tuple[int, int] = (13, 7),
            size: tuple[int, int] = (64, 48)) -> wire.FramePacket:
    w, h = size
    mask = np.zeros((h, w), bool)
    x, y = crop_xy
    mask[y:y + 20, x:x + 16] = True
    height = np.full((h, w), 0.5, np.float32)
    bgr = np.full((h, w, 3), 100, np.uint8)
    return wire.FramePacket.from_images(pair=pair, trigger_index=index, capture_ns=1_000,
                                        send_ns=31_000_000, calibration_id="c", bgr=bgr,
                                        mask=mask, height01=height)


def test_the_decoded_grid_camera_sees_each_block_at_its_pixel(
        four_pair_scene: SceneConfig) -> None:
    """A 2x2 object block in the frame at an odd crop offset: the reduced decode has one
    object pixel, and the decoded camera projects the block's centre onto that pixel."""
    rig = StereoRig.from_pair(four_pair_scene.pairs[0], four_pair_scene, size=(64, 48))
    cam = rig.rect_left
    mask = np.zeros((48, 64), bool)
    mask[7:9, 13:15] = True   # crop (13, 7, 2, 2): odd on both axes
    enc = codecs.encode_frame(np.zeros((48, 64, 3), np.uint8), mask,
                              np.full((48, 64), 0.5, np.float32))
    img = codecs.decode_frame(enc, 64, 48, reduction=2)
    assert img.origin_px == (1, 1)
    (gy,), (gx,) = np.nonzero(img.mask)
    small = decoded_camera(cam, img)
    assert (small.width, small.height) == (img.mask.shape[1], img.mask.shape[0])
    X = cam.backproject(np.array([[13.5, 7.5]]), np.array([3.0]))   # the block's centre
    (u, v), = small.project(X)[0]
    assert (u, v) == pytest.approx((gx, gy), abs=1e-9)
    assert decoded_camera(cam, codecs.decode_frame(enc, 64, 48)) is cam


@pytest.mark.parametrize("scale,view,want", [(1.0, (720, 576), 1), (0.5, (720, 576), 1),
                                             (0.25, (720, 576), 2), (0.1, (720, 576), 4),
                                             (0.5, (360, 288), 2), (0.05, (720, 576), 8)])
def test_decode_reduction_keeps_two_frame_pixels_per_drawn_pixel(
        scale: float, view: tuple[int, int], want: int) -> None:
    assert decode_reduction(scale, view, (720, 576)) == want


def test_view_interest_decodes_what_the_view_sees_squarely_at_the_base_reduction() -> None:
    centres = {"front": np.array([0.0, 1.0, 3.5]), "right": np.array([3.5, 1.0, 0.0]),
               "back": np.array([0.0, 1.0, -3.5])}
    vi = ViewInterest(centres, np.array([0.0, 1.0, 0.0]), reduction=1)
    assert [vi.reduction_for(p) for p in centres] == [1, 1, 1]   # no view yet
    vi.look_from(np.array([0.0, 1.0, 4.0]))                       # from the front
    assert [vi.reduction_for(p) for p in centres] == [1, 2, 2]
    vi.look_from(np.array([2.0, 1.0, 2.0]))                       # 45 deg: front and right
    assert [vi.reduction_for(p) for p in centres] == [1, 1, 2]
    assert ViewInterest(centres, np.zeros(3), reduction=4, oblique=4).oblique_reduction == 8


def test_the_ingest_decodes_each_pair_at_the_reduction_the_view_asks() -> None:
    vi = ViewInterest({"front": np.array([0.0, 0.0, 3.0]), "back": np.array([0.0, 0.0, -3.0])},
                      np.zeros(3), reduction=1)
    vi.look_from(np.array([0.0, 0.0, 5.0]))
    rx = ZmqFrameReceiver(IngestConfig(bind="tcp://127.0.0.1:0"), ServerStats(["front"]),
                          lambda f: None, interest=vi)
    try:
        front = rx.decode(_packet("front"))
        back = rx.decode(_packet("back"))
    finally:
        rx._pool.shutdown()
    assert front.reduction == 1 and front.mask.shape == (48, 64)
    assert back.reduction == 2 and back.mask.shape == (24, 32) and back.origin_px == (1, 1)
    assert int(back.mask.sum()) == 8 * 10 and int(front.mask.sum()) == 16 * 20


class _Viewer:
    should_close = False

    def show(self, draw: Any, hud: Any = None, keep: bool = True) -> None:
        draw()

    def poll_events(self) -> list[Any]:
        return []


class _Renderer:
    def update_face(self, face: Any) -> None: ...

    def render(self, view: PinholeCamera) -> None: ...


class _Interest:
    def __init__(self) -> None:
        self.eyes: list[Any] = []

    def look_from(self, eye_m: Any) -> None:
        self.eyes.append(eye_m)


def test_the_render_loop_records_receive_to_display_and_tells_the_view(
        four_pair_scene: SceneConfig) -> None:
    pairs = [p.face for p in four_pair_scene.pairs]
    stats = ServerStats(pairs)
    buffer = DualBuffer(pairs, 1.0, on_drop=stats.dropped)
    opts = ServerOptions(bind="tcp://127.0.0.1:0", headless=True, out=None, frames=None,
                         duration_s=None, width=64, height=48, display_fps=200.0,
                         save_every=1, orbit_deg_per_s=20.0, trigger=False)
    interest = _Interest()
    loop = RenderLoop(buffer, _Renderer(), _Viewer(), stats, ViewControl(four_pair_scene, opts),
                      RedrawPolicy(200.0, four_pair_scene.frames.fps), finish=lambda: None,
                      plate_bgr=(0, 0, 0), interest=interest)
    loop.begin()
    now = time.time_ns()
    for i, pair in enumerate(pairs):   # received 30, 20, 10, 0 ms ago
        buffer.put(pair, 1, pair, now - 50_000_000,
                   receive_wall_ns=now - (30 - 10 * i) * 1_000_000)
    assert loop.step()
    rx = stats.snapshot()["stage_ms"]["receive_display"]
    # one display instant for all four: the samples are 30, 20, 10 and 0 ms apart
    assert rx["max"] >= 30.0 and rx["max"] - rx["mean"] == pytest.approx(15.0, abs=0.5)
    assert len(interest.eyes) == 1
    np.testing.assert_allclose(interest.eyes[0],
                               ViewControl(four_pair_scene, opts).camera(0.0, 0.0).centre_m,
                               atol=0.5)
    assert buffer.stats.handed_out == 1 and buffer.stats.handed_out_complete == 1


def _recorded(pair: str, indices: list[int], interval_ns: int) -> Recorded:
    frames = {i: (_packet(pair, i).serialize(), interval_ns) for i in indices}
    return Recorded(pair, frames, None, 40_000_000, None)


def test_the_feed_plan_keeps_complete_sets_and_models_the_network() -> None:
    recs = [_recorded("front", [3, 4, 5, 6], 30_000_000),
            _recorded("back", [3, 5, 6, 7], 50_000_000)]
    steady = plan_feed(recs, duration_s=0.24, net="delay=5ms", lead_in_s=0.0)
    # by default every frame leaves its client the median recorded interval after capture
    assert steady.client_interval_ms == pytest.approx(40.0)
    assert sorted(d.due_ns / 1e6 for d in steady.deliveries) == pytest.approx(
        sorted(40.0 * k + 40.0 + 5.0 for k in range(6) for _ in range(2)), abs=1e-3)
    plan = plan_feed(recs, duration_s=0.24, net="delay=5ms", lead_in_s=0.0, timing="recorded")
    assert plan.sets == 6 and plan.sets_left_out == 5 - 3   # 3, 5, 6 are in both
    by_pair: dict[str, list[Any]] = {"front": [], "back": []}
    for d in plan.deliveries:
        by_pair[d.pair].append(d)
    for pair, interval in (("front", 30.0), ("back", 50.0)):
        got = by_pair[pair]
        assert [d.trigger_index for d in got] == list(range(6))   # numbered anew, looped
        for k, d in enumerate(got):
            assert d.due_ns / 1e6 == pytest.approx(40.0 * k + interval + 5.0, abs=1e-3)
            assert d.since_send_ns / 1e6 == pytest.approx(5.0, abs=1e-3)
    assert np.percentile(plan.network_ns, 95) / 1e6 == pytest.approx(5.0, abs=1e-3)
    # the message as sent: same payloads, the new index, both intervals kept
    d = by_pair["back"][4]
    msg = wire.parse(restamp(d.parts, d, d.trigger_index, 10**18))
    assert isinstance(msg, wire.FramePacket) and msg.trigger_index == 4
    assert (msg.send_ns, msg.capture_ns) == (10**18 - 5_000_000, 10**18 - 55_000_000)
    assert msg.depth == d.parts[3] and msg.color == d.parts[1]
    assert msgpack.unpackb(d.parts[0])["trigger_index"] == 5   # the recording's own index


def test_render_pc_and_studio_records() -> None:
    stats = {"dual_buffer": {"gate_first_index": 4, "handed_out": 95, "handed_out_complete": 95,
                             "deadline_swaps": 0, "skipped_sets": 1},
             "cpu_s": {"decode": 1.0, "deliver": 0.5},
             "stage_ms": {"receive_display": {"p50": 30.0, "p95": 50.0, "max": 70.0}},
             "latency_ms": {"p95": 120.0}, "render_fps": 25.0, "losses": {},
             "pairs": {}}
    fed = {"last_index": 99, "sets": 100, "sets_left_out": 3, "network_dropped": 0,
           "dropped_busy": {"front": 0}, "cpu_pct_of_core": 2.0, "late_sends": 0,
           "network_ms_p95": 8.0, "cpu_s": 0.1}
    rec = render_pc_record(stats, fed, pairs=5, fps=25.0, size=(720, 576), view=(720, 576),
                           net="rate=100mbit", render_scale=0.5, reduction=1,
                           uniform_decode=False, server_cpu_s=6.0, wall_s=4.0,
                           host_busy_s=7.0, load_1m=2.0)
    assert rec["sets_total"] == 96 and rec["sets_displayed"] == 95
    assert rec["sets_displayed_pct"] == pytest.approx(100 * 95 / 96)
    assert rec["cpu_ms_per_set_decode"] == pytest.approx(10.0)
    assert rec["cpu_ms_per_set_assemble"] == pytest.approx(5.0)
    assert rec["cpu_ms_per_set_render"] == pytest.approx(45.0)
    assert rec["server_cpu_cores"] == pytest.approx(1.5)
    assert rec["sets_per_s_cpu_bound_2cores"] == pytest.approx(2 * 100 / 6.0)
    assert rec["others_cpu_cores"] == pytest.approx((7.0 - 6.0 - 0.1) / 4.0)
    assert not render_pc_meets_target(rec)    # 98.96 % of the sets
    assert render_pc_meets_target({**rec, "sets_displayed_pct": 99.0, "psnr_loss_db": 0.4})
    assert not render_pc_meets_target({**rec, "sets_displayed_pct": 99.0,
                                       "psnr_loss_db": 1.2})
    studio = studio_record(rec, 62.0, "client stats", 8.0)
    assert studio["kind"] == "studio" and studio["ms_total_p95"] == pytest.approx(120.0)
    assert studio["meets_target"] and studio["target_ms"] == 150.0
    assert not studio_record(rec, 95.0, "client stats", 8.0)["meets_target"]


def test_the_studio_network_delays_frame_sets_through_one_switch() -> None:
    """Five pairs' frames leave at the same instant: the 100 Mbit/s switch serialises them,
    so the last of each set arrives about 5 x its transmission time later."""
    size = 25_000   # bytes of each pair-frame message (2 ms at 100 Mbit/s)
    recs = [Recorded(p, {i: ([b"h", bytes(size - 1)], 0) for i in range(3)}, None,
                     40_000_000, None) for p in ("front", "right", "back", "left", "top")]
    plan = plan_feed(recs, duration_s=0.12, net="rate=100mbit", lead_in_s=0.0)
    one_ms = size * 8 / 100e6 * 1e3
    net = np.sort(np.asarray(plan.network_ns) / 1e6)
    first_ms = (size - MTU_BYTES) * 8 / 100e6 * 1e3   # the bucket starts with one MTU
    assert len(net) == 15
    assert net[0] == pytest.approx(first_ms, rel=0.01)
    assert net[-1] == pytest.approx(first_ms + 4 * one_ms, rel=0.01)
