"""Recording format: round trip, golden file, a recording cut at any byte still replays
every complete record, corruption stops cleanly, and write errors (ENOSPC, EFBIG) keep
earlier records readable."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import RecordingError
from common.protocol import wire
from common.protocol.recording import (
    FILE_HEADER,
    RECORD_HEADER,
    RecordingReader,
    RecordingWriter,
    encode_record,
)

FIXTURES = Path(__file__).parent / "fixtures"
_spec = importlib.util.spec_from_file_location("make_wire_fixtures_rec",
                                               FIXTURES / "make_wire_fixtures.py")
assert _spec and _spec.loader
recipe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(recipe)

MESSAGES = [[b"head-%d" % i, bytes(range(i % 7)) * (i + 1)] if i % 3 else [b"tick-%d" % i]
            for i in range(8)]


def write_sample(path: Path) -> list[int]:
    """Write MESSAGES; return the file offset where each record ends."""
    ends = []
    with RecordingWriter(path, scene="s1", pairs=("front", "top"), extra={"fps": 25}) as w:
        for i, parts in enumerate(MESSAGES):
            w.write(parts, timestamp_ns=1000 + i)
            ends.append(w.bytes_written)
    return ends


def read_all(path: Path) -> tuple[RecordingReader, list]:
    with RecordingReader(path) as r:
        return r, list(r)


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "a.relrec"
    write_sample(path)
    reader, records = read_all(path)
    assert [list(r.parts) for r in records] == MESSAGES
    assert [r.timestamp_ns for r in records] == list(range(1000, 1008))
    assert reader.header.scene == "s1" and reader.header.pairs == ("front", "top")
    assert reader.header.protocol == wire.PROTOCOL_VERSION
    assert reader.header.extra == {"fps": 25}
    assert (reader.records_read, reader.tail_bytes, reader.tail_reason) == (8, 0, None)


def test_golden_recording(tmp_path: Path) -> None:
    golden = FIXTURES / "recording_v1_0.relrec"
    reader, records = read_all(golden)
    assert reader.header.scene == "golden" and reader.header.created_ns == 1_700_000_000_000_000_000
    assert [r.timestamp_ns for r in records] == [1_700_000_000_100_000_000 + i * 40_000_000
                                                 for i in range(3)]
    kinds = [type(wire.parse(r.parts)).__name__ for r in records]
    assert kinds == ["TriggerTick", "ClientHello", "FramePacket"]
    assert list(records[2].parts) == recipe.read_parts(FIXTURES / "frame_v1_0.parts")
    # the writer reproduces the committed bytes
    again = tmp_path / "again.relrec"
    with RecordingWriter(again, scene="golden", pairs=("front", "left"),
                         created_ns=1_700_000_000_000_000_000) as w:
        for r in records:
            w.write(r.parts, timestamp_ns=r.timestamp_ns)
    assert again.read_bytes() == golden.read_bytes()


def test_cut_at_every_byte_replays_every_complete_record(tmp_path: Path) -> None:
    full = tmp_path / "full.relrec"
    ends = write_sample(full)
    data = full.read_bytes()
    start = ends[0] - len(encode_record(MESSAGES[0], 1000))  # end of the file header
    cut = tmp_path / "cut.relrec"
    for n in range(start, len(data) + 1):
        cut.write_bytes(data[:n])
        reader, records = read_all(cut)
        complete = sum(1 for e in ends if e <= n)
        assert len(records) == complete == reader.records_read, n
        assert [list(r.parts) for r in records] == MESSAGES[:complete]
        boundary = n == start or n in ends
        assert (reader.tail_reason is None) == boundary, (n, reader.tail_reason)
        assert reader.tail_bytes == n - (ends[complete - 1] if complete else start)


def test_cut_inside_file_header_is_not_a_recording(tmp_path: Path) -> None:
    full = tmp_path / "full.relrec"
    write_sample(full)
    data = full.read_bytes()
    with pytest.raises(RecordingError, match="too short for a recording header"):
        (tmp_path / "h").write_bytes(data[:FILE_HEADER.size - 1])
        RecordingReader(tmp_path / "h")
    with pytest.raises(RecordingError, match="header is truncated or corrupt"):
        (tmp_path / "h").write_bytes(data[:FILE_HEADER.size + 3])
        RecordingReader(tmp_path / "h")
    with pytest.raises(RecordingError, match="not a relief recording"):
        (tmp_path / "h").write_bytes(b"GIF89a" + data[6:])
        RecordingReader(tmp_path / "h")
    with pytest.raises(RecordingError, match=r"format 7\.0 not supported"):
        (tmp_path / "h").write_bytes(data[:8] + b"\x07\x00" + data[10:])
        RecordingReader(tmp_path / "h")


def test_bit_flip_skips_the_damaged_record_only(tmp_path: Path) -> None:
    path = tmp_path / "a.relrec"
    ends = write_sample(path)
    data = bytearray(path.read_bytes())
    data[ends[3] + RECORD_HEADER.size + 2] ^= 0x10  # inside record 4's body
    path.write_bytes(bytes(data))
    reader, records = read_all(path)
    # the reader resyncs at record 5: only the damaged record is lost, and counted
    assert [list(r.parts) for r in records] == MESSAGES[:4] + MESSAGES[5:]
    assert reader.skips == [(ends[3], ends[4] - ends[3], "CRC mismatch")]
    assert reader.skipped_bytes == ends[4] - ends[3]
    assert reader.tail_reason is None and reader.tail_bytes == 0
    assert reader.damage() == (f"CRC mismatch at byte {ends[3]}: {ends[4] - ends[3]} bytes "
                               f"skipped to the next valid record")


def test_huge_declared_length_not_allocated(tmp_path: Path) -> None:
    path = tmp_path / "a.relrec"
    ends = write_sample(path)
    data = bytearray(path.read_bytes())
    data[ends[0] + 4:ends[0] + 8] = (2**32 - 1).to_bytes(4, "little")
    path.write_bytes(bytes(data))
    reader, records = read_all(path)
    assert [list(r.parts) for r in records] == MESSAGES[:1] + MESSAGES[2:]
    assert len(reader.skips) == 1 and "record length 4294967295 outside" in reader.skips[0][2]


def test_writer_refuses_to_clobber_and_closes_idempotently(tmp_path: Path) -> None:
    path = tmp_path / "a.relrec"
    w = RecordingWriter(path)
    w.close()
    w.close()
    with pytest.raises(RecordingError, match="recording is closed"):
        w.write([b"x"])
    with pytest.raises(RecordingError, match="already exists"):
        RecordingWriter(path)
    with pytest.raises(RecordingError, match="cannot create recording"):
        RecordingWriter(tmp_path / "missing-dir" / "a.relrec")
    with pytest.raises(RecordingError, match="1 to 8 parts"):
        encode_record([], 0)


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_disk_full_raises_recording_error() -> None:
    with pytest.raises(RecordingError, match=r"/dev/full: writing the file header failed: .*"
                                             r"ENOSPC.*free disk space"):
        RecordingWriter("/dev/full", overwrite=True)


def test_file_size_limit_keeps_earlier_records(tmp_path: Path) -> None:
    path = tmp_path / "limited.relrec"
    script = textwrap.dedent(f"""
        import resource, sys
        from common.errors import RecordingError
        from common.protocol.recording import RecordingWriter
        resource.setrlimit(resource.RLIMIT_FSIZE, (5000, 5000))
        w = RecordingWriter({str(path)!r})
        n = 0
        try:
            while True:
                w.write([b"h" * 10, b"p" * 700], timestamp_ns=n)
                n += 1
        except RecordingError as exc:
            print(n)
            print(exc)
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=60, check=True)
    written, message = out.stdout.splitlines()[:2]
    assert "EFBIG" in message and f"the {written} earlier records are kept" in message
    reader, records = read_all(path)
    assert len(records) == int(written) > 0
    assert reader.tail_reason is None  # the torn piece was trimmed
    assert all(r.parts == (b"h" * 10, b"p" * 700) for r in records)


@settings(max_examples=60, deadline=None)
@given(garbage=st.binary(max_size=300), keep=st.integers(0, 8))
def test_fuzz_garbage_tail_never_raises(tmp_path_factory: pytest.TempPathFactory,
                                        garbage: bytes, keep: int) -> None:
    path = tmp_path_factory.mktemp("fz") / "a.relrec"
    ends = write_sample(path)
    data = path.read_bytes()
    good = ends[keep - 1] if keep else ends[0] - len(encode_record(MESSAGES[0], 1000))
    path.write_bytes(data[:good] + garbage)
    reader, records = read_all(path)
    assert len(records) >= keep
    assert [list(r.parts) for r in records[:keep]] == MESSAGES[:keep]


def test_append_adds_after_the_last_complete_record_and_cuts_a_torn_tail(
        tmp_path: Path) -> None:
    path = tmp_path / "a.relrec"
    with RecordingWriter(path, scene="s", pairs=["front"]) as w:
        w.write([b"one"], timestamp_ns=1)
        w.write([b"two", b"parts"], timestamp_ns=2)
    whole = path.stat().st_size
    with open(path, "ab") as f:   # a crash in the middle of a third record
        f.write(b"RREC\x10\x00")
    with RecordingWriter.append(path) as w:
        assert w.records_before == 2 and w.bytes_written == whole
        w.write([b"three"], timestamp_ns=3)
    with RecordingReader(path) as r:
        recs = list(r)
        assert [rec.parts for rec in recs] == [(b"one",), (b"two", b"parts"), (b"three",)]
        assert r.tail_reason is None and r.header.scene == "s"
    with pytest.raises(RecordingError, match="not a relief recording"):
        (tmp_path / "x.relrec").write_bytes(b"x" * 40)
        RecordingWriter.append(tmp_path / "x.relrec")
