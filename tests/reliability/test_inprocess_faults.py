"""Faults without whole processes: network partition and heal in the simulator, a recording
that hits the file size limit (RLIMIT_FSIZE in a child), a camera source that ends."""

from __future__ import annotations

import asyncio
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from capture_client.sources.base import Frame, FrameSource, SourceConfig
from capture_client.sync import StereoCapture, TriggerPairer
from common.errors import SourceEnded
from common.netsim import NetworkLink, VirtualScheduler, star_network
from common.protocol.recording import RecordingReader

FPS = 25.0
FRAME_BYTES = 80_000   # a 720x576 pair-frame (<= 100 kB per DESIGN.md)


def _stream(links: dict[str, NetworkLink], sched: VirtualScheduler, until_s: float) -> None:
    """Every pair sends one frame per 1/FPS s, its send time in the payload."""
    n = int(until_s * FPS)
    for link in links.values():
        for i in range(n):
            t = i / FPS
            sched.call_at(t, lambda link=link, t=t: link.send_nowait(
                [repr(t).encode(), bytes(FRAME_BYTES)]))


@pytest.mark.parametrize("how", ["manual", "spec"])
def test_partition_heal_resumes_within_a_second_without_backlog(how: str) -> None:
    sched = VirtualScheduler()
    arrivals: dict[str, list[tuple[float, float]]] = {p: [] for p in
                                                      ("front", "right", "back", "left", "top")}

    def deliver(name: str):  # type: ignore[no-untyped-def]
        return lambda parts: arrivals[name].append((float(parts[0]), sched.now()))

    spec = "rate=100mbit,delay=5ms,jitter=2ms" + (",partition=2s-4s" if how == "spec" else "")
    _, links = star_network(spec, list(arrivals), seed=1, scheduler=sched, on_deliver=deliver)
    _stream(links, sched, 8.0)
    if how == "manual":   # only the front pair's cable is pulled
        sched.call_at(2.0, links["front"].set_partitioned, True)
        sched.call_at(4.0, links["front"].set_partitioned, False)
    sched.run()
    cut = {"front"} if how == "manual" else set(arrivals)
    for name, got in arrivals.items():
        sent_t = np.array([s for s, _ in got])
        recv_t = np.array([r for _, r in got])
        if name in cut:
            # nothing sent during the cut arrives, nothing arrives during it
            assert not np.any((sent_t >= 2.0) & (sent_t < 4.0))
            assert not np.any((recv_t >= 2.0) & (recv_t < 4.0))
            after = recv_t[recv_t >= 4.0]
            resume_s = float(after.min()) - 4.0
            # the next frame or two after healing (DESIGN: within a second)
            assert resume_s < 2.0 / FPS + 0.04, resume_s
            # no backlog: frames after healing are as fresh as before the cut
            age = recv_t - sent_t
            late = age[recv_t >= 4.0]
            assert float(late.max()) <= float(age[recv_t < 2.0].max()) + 0.005
            assert links[name].stats.dropped_partition >= 49
        else:
            assert len(got) == int(8.0 * FPS)   # the other pairs never noticed
    lost = links["front"].stats.dropped_partition
    print(f"\n{how}: resume after heal {resume_s * 1e3:.1f} ms, max age after heal "
          f"{late.max() * 1e3:.1f} ms, lost during the cut {lost}")


_WRITER = """
import sys
from common.protocol.recording import RecordingWriter
from common.errors import RecordingError
w = RecordingWriter(sys.argv[1], scene="s", pairs=["front"])
n = 0
try:
    while True:
        w.write([b"h" * 100, bytes([n % 256]) * 3000], timestamp_ns=n)
        n += 1
except RecordingError as exc:
    print(n)
    print(exc)
    sys.exit(3)
"""


def test_recording_write_error_reported_earlier_records_readable(tmp_path: Path) -> None:
    path = tmp_path / "full.relrec"
    limit = 100_000

    def limit_file_size() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    proc = subprocess.run([sys.executable, "-c", _WRITER, str(path)],
                          preexec_fn=limit_file_size, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 3, proc.stderr
    written_s, message = proc.stdout.splitlines()[:2]
    written = int(written_s)
    assert "EFBIG" in message and f"{written} earlier records are kept" in message
    assert str(path) in message
    assert path.stat().st_size <= limit
    with RecordingReader(path) as reader:
        records = list(reader)
    assert len(records) == written > 20
    assert reader.tail_bytes == 0    # the torn record was trimmed
    for i, rec in enumerate(records):
        assert rec.timestamp_ns == i and rec.parts[1] == bytes([i % 256]) * 3000


class _FiniteSource(FrameSource):
    """A camera that delivers ``n`` frames at 25 fps and then disappears."""

    def __init__(self, name: str, n: int) -> None:
        super().__init__(SourceConfig(name=name, fps=FPS))
        self.n = n
        self.i = 0

    async def recv(self) -> Frame:
        if self.i >= self.n:
            raise SourceEnded(f"source '{self.name}' has no more frames")
        await asyncio.sleep(0.002)
        self.i += 1
        return Frame(image=np.zeros((8, 8, 3), np.uint8), timestamp_ns=self.i * 40_000_000,
                     sequence=self.i - 1, trigger_id=self.i, source=self.name)


def test_camera_that_ends_is_reported_and_pairs_before_it_kept() -> None:
    async def run() -> tuple[list[int], str]:
        cap = StereoCapture(_FiniteSource("front.left", 6), _FiniteSource("front.right", 30),
                            TriggerPairer("hardware", 5_000_000))
        got: list[int] = []
        await cap.start()
        try:
            while True:
                got.append((await asyncio.wait_for(cap.recv(), 2.0)).trigger_index)
        except SourceEnded as exc:
            reason = str(exc)
        finally:
            await cap.stop()
        return got, reason

    got, reason = asyncio.run(run())
    assert got == [1, 2, 3, 4, 5, 6]       # every pair before the camera vanished
    assert "ended" in reason
