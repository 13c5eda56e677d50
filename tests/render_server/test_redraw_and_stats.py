"""RedrawPolicy (camera-only redraws between frame sets) and the stats the HUD and
stats.json read: latency stages, the cheap ``recent`` view, the reject count."""

from __future__ import annotations

import pytest

from common.errors import ConfigError
from render_server.render_loop import RedrawPolicy
from render_server.render_loop import hud_state as _hud_state
from render_server.stats import STAGES, ServerStats

DISPLAY_FPS, SET_FPS = 60.0, 25.0   # display period 16.7 ms, set period 40 ms


def test_without_sets_it_redraws_at_the_display_rate() -> None:
    p = RedrawPolicy(DISPLAY_FPS, SET_FPS)
    assert p.wait_s(10.0, 10.0, None) == pytest.approx(1 / 60)
    assert p.wait_s(10.01, 10.0, None) == pytest.approx(1 / 60 - 0.01)
    assert p.wait_s(10.5, 10.0, None) == 0.0   # overdue: no negative wait
    # a slow renderer changes nothing while no set has arrived
    p.rendered(0.2)
    assert p.wait_s(10.0, 10.0, None) == pytest.approx(1 / 60)


def test_slow_renderer_holds_for_the_next_set() -> None:
    p = RedrawPolicy(DISPLAY_FPS, SET_FPS, hold_periods=1.5, cheap_fraction=0.25)
    p.rendered(0.03)   # 30 ms >= 0.25 * 40 ms
    assert p.render_s == pytest.approx(0.03)
    # last set at 9.99 s: wait until 9.99 + 1.5 * 40 ms = 10.05 s, not 10.0167 s
    assert p.wait_s(10.0, 10.0, 9.99) == pytest.approx(0.05)
    # a set long ago: the display period rules again
    assert p.wait_s(10.0, 10.0, 5.0) == pytest.approx(1 / 60)
    assert p.wait_s(10.2, 10.0, 9.99) == 0.0


def test_cheap_rendering_goes_back_to_the_display_rate() -> None:
    p = RedrawPolicy(DISPLAY_FPS, SET_FPS)
    assert p.wait_s(10.0, 10.0, 9.99) == pytest.approx(1 / 60)   # nothing measured yet
    p.rendered(0.03)
    p.rendered(0.01)
    assert p.render_s == pytest.approx(0.9 * 0.03 + 0.1 * 0.01)   # running mean
    assert p.wait_s(10.0, 10.0, 9.99) == pytest.approx(0.05)
    for _ in range(40):
        p.rendered(0.001)
    assert p.render_s < 0.25 / SET_FPS
    assert p.wait_s(10.0, 10.0, 9.99) == pytest.approx(1 / 60)


@pytest.mark.parametrize(("display_fps", "set_fps"), [(0.0, 25.0), (60.0, 0.0), (-1.0, 25.0)])
def test_bad_rates_are_config_errors(display_fps: float, set_fps: float) -> None:
    with pytest.raises(ConfigError, match="rates must be positive"):
        RedrawPolicy(display_fps, set_fps)


def test_stage_samples_become_percentiles_in_the_snapshot() -> None:
    s = ServerStats(["front"])
    for ms in range(1, 101):
        s.stage("decode", ms * 1_000_000)
    s.stage("render", 7_000_000)
    stage_ms = s.snapshot()["stage_ms"]
    assert set(stage_ms) == set(STAGES)
    dec = stage_ms["decode"]
    assert dec["p50"] == pytest.approx(50.5)
    assert dec["mean"] == pytest.approx(50.5)
    assert dec["max"] == pytest.approx(100.0)
    assert dec["p95"] == pytest.approx(95.05)
    assert stage_ms["render"]["p50"] == pytest.approx(7.0)
    assert stage_ms["queue"]["p50"] is None and stage_ms["assemble"]["max"] is None


def test_recent_is_the_median_of_the_last_samples_and_the_drops() -> None:
    s = ServerStats(["front", "right"])
    for i, ms in enumerate((10, 20, 30, 100, 200)):
        s.displayed("front", capture_ns=i * 10**9, display_ns=i * 10**9 + ms * 10**6,
                    stale=False)
    s.displayed("front", 0, 10**12, stale=True)   # stale: no latency sample
    s.dropped("front", "late")
    s.dropped("front", "late")
    s.dropped("front", "superseded")
    assert s.recent(3)["front"] == {"latency_ms": pytest.approx(100.0), "drops": 3}
    assert s.recent(2)["front"]["latency_ms"] == pytest.approx(150.0)
    assert s.recent()["front"]["latency_ms"] == pytest.approx(30.0)   # all 5 (< 50)
    assert s.recent()["right"] == {"latency_ms": None, "drops": 0}
    # the same numbers the full snapshot has
    snap = s.snapshot()["pairs"]["front"]
    assert snap["latency_ms"]["p50"] == pytest.approx(s.recent()["front"]["latency_ms"])
    assert snap["dropped_late"] + snap["dropped_superseded"] == 3


def test_reject_count_and_the_hud_state() -> None:
    s = ServerStats(["front"])
    assert s.reject_count() == 0
    assert _hud_state(None, s, 25.0).extra == ()
    s.reject("malformed")
    s.reject("malformed")
    s.reject("size", "10.0.0.2")
    assert s.reject_count() == 3 == s.snapshot()["rejects"]
    s.displayed("front", 0, 40_000_000, stale=False)
    s.dropped("front", "late")
    hud = _hud_state(None, s, 25.0)
    assert hud.extra == ("rejects 3",)
    assert hud.latency_ms == {"front": pytest.approx(40.0)}
    assert hud.drops == {"front": 1}
    assert hud.sync == "waiting" and hud.trigger_index is None
