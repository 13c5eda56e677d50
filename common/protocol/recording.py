"""Recording file format: the exact wire messages of a stream, with receive timestamps.

``relief record`` / ``relief client --record`` append every multipart message (as
``common.protocol.wire`` serialises it) to a recording, and ``relief replay`` plays it back through
the network simulator. A finished recording can be reopened to append to
(:meth:`RecordingWriter.append`; ``relief record`` adds the client's final counters so a
replay knows what the client lost while recording). The file is append-only and survives
a crash: each record is written with a single unbuffered ``write`` and carries its own
CRC32, so a torn or corrupt tail is detected, counted and skipped while every earlier record
stays readable, and a damaged record inside the file is skipped (the reader resyncs at the
next record that passes its checks, counting what it skipped). All integers are little endian::

    file header
        0   8  magic b"\\x89RELREC\\n"
        8   2  format major (1)        10  2  format minor (0)
        12  4  meta length n (<= 65536) 16  4  CRC32 of meta
        20  n  meta: msgpack map {protocol: [major, minor], created_ns: int, scene: str,
               pairs: [str], extra: {str: str | int | float}}
    record (repeated)
        0   4  magic b"RREC"
        4   4  body length n (<= MAX_RECORD_BYTES)
        8   8  receive timestamp, ns (time.time_ns())
        16  4  CRC32 of bytes 4..16 and of the body
        20  n  body: part count k (u8, 1..8), k part lengths (u32), then the parts
"""

from __future__ import annotations

import errno
import os
import struct
import time
import zlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

import msgpack

from common.errors import RecordingError
from common.protocol.wire import MAX_MESSAGE_BYTES, PROTOCOL_VERSION

MAGIC = b"\x89RELREC\n"
FORMAT_VERSION: tuple[int, int] = (1, 0)
FILE_HEADER = struct.Struct("<8sHHII")
RECORD_HEADER = struct.Struct("<4sIQI")
RECORD_MAGIC = b"RREC"
MAX_META_BYTES = 65536
MAX_PARTS = 8
MAX_RECORD_BYTES = MAX_MESSAGE_BYTES + 1 + 4 * MAX_PARTS


@dataclass(frozen=True)
class RecordingHeader:
    """What a recording says about itself."""

    format_version: tuple[int, int]
    protocol: tuple[int, int]
    created_ns: int
    scene: str = ""
    pairs: tuple[str, ...] = ()
    extra: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Record:
    """One recorded wire message: receive time, the multipart parts, and its file offset."""

    timestamp_ns: int
    parts: tuple[bytes, ...]
    offset: int


def _errno_name(exc: OSError) -> str:
    return errno.errorcode.get(exc.errno or 0, "unknown error")


def encode_record(parts: Sequence[bytes | bytearray | memoryview], timestamp_ns: int) -> bytes:
    """The bytes of one record (header + body)."""
    if not 1 <= len(parts) <= MAX_PARTS:
        raise RecordingError(f"a record holds 1 to {MAX_PARTS} parts, got {len(parts)}")
    if not 0 <= timestamp_ns < 2**64:
        raise RecordingError(f"record timestamp {timestamp_ns} ns outside 0..2**64-1")
    views = [memoryview(p).cast("B") for p in parts]
    lengths = struct.pack(f"<B{len(views)}I", len(views), *(v.nbytes for v in views))
    size = len(lengths) + sum(v.nbytes for v in views)
    if size > MAX_RECORD_BYTES:
        raise RecordingError(f"record body is {size} bytes, limit {MAX_RECORD_BYTES}")
    fixed = struct.pack("<IQ", size, timestamp_ns)
    crc = zlib.crc32(fixed)
    crc = zlib.crc32(lengths, crc)
    for v in views:
        crc = zlib.crc32(v, crc)
    return b"".join([RECORD_MAGIC, fixed, struct.pack("<I", crc), lengths, *views])


class RecordingWriter:
    """Append wire messages to a new recording at ``path``.

    Each :meth:`write` goes to the kernel at once (no user-space buffer), so a crash of this
    process loses nothing already written; ``fsync=True`` also survives power loss at a cost
    in latency. A write error (disk full, file size limit) raises RecordingError, trims the
    torn record when it can, and leaves every earlier record readable."""

    def __init__(self, path: str | os.PathLike[str], *, scene: str = "",
                 pairs: Sequence[str] = (), extra: Mapping[str, Any] | None = None,
                 overwrite: bool = False, fsync: bool = False,
                 created_ns: int | None = None) -> None:
        self.path = Path(path)
        self.fsync = fsync
        self.records_written = 0
        self.records_before = 0   # records already in the file (append)
        self._failed: str | None = None
        created = time.time_ns() if created_ns is None else created_ns
        meta = msgpack.packb({"protocol": list(PROTOCOL_VERSION), "created_ns": created,
                              "scene": scene, "pairs": list(pairs), "extra": dict(extra or {})},
                             use_bin_type=True)
        if len(meta) > MAX_META_BYTES:
            raise RecordingError(f"{self.path}: recording meta is {len(meta)} bytes, limit "
                                 f"{MAX_META_BYTES}")
        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
        try:
            self._fd: int | None = os.open(self.path, flags | getattr(os, "O_CLOEXEC", 0), 0o644)
        except FileExistsError:
            raise RecordingError(f"{self.path}: recording already exists (choose another name "
                                 f"or pass overwrite)") from None
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot create recording: {exc.strerror} "
                                 f"({_errno_name(exc)})") from None
        self.bytes_written = 0
        head = FILE_HEADER.pack(MAGIC, *FORMAT_VERSION, len(meta), zlib.crc32(meta)) + meta
        self._append(head, "the file header")

    @classmethod
    def append(cls, path: str | os.PathLike[str], *, fsync: bool = False) -> RecordingWriter:
        """Reopen an existing recording to add records after its last complete one (a torn
        or corrupt tail is cut off first)."""
        with RecordingReader(path) as reader:
            end = reader._data_start
            for rec in reader:
                end = rec.offset + RECORD_HEADER.size + 1 + 4 * len(rec.parts) \
                    + sum(len(p) for p in rec.parts)
            written = reader.records_read
        self = cls.__new__(cls)
        self.path = Path(path)
        self.fsync = fsync
        self.records_written = 0
        self._failed = None
        try:
            self._fd = os.open(self.path, os.O_WRONLY | getattr(os, "O_CLOEXEC", 0))
            os.ftruncate(self._fd, end)
            os.lseek(self._fd, end, os.SEEK_SET)
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot reopen the recording to append: "
                                 f"{exc.strerror} ({_errno_name(exc)})") from None
        self.bytes_written = end
        self.records_before = written
        return self

    def _append(self, data: bytes, what: str) -> None:
        if self._fd is None:
            raise RecordingError(f"{self.path}: recording is closed"
                                 + (f" after an earlier error ({self._failed})"
                                    if self._failed else ""))
        view = memoryview(data)
        try:
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
            if self.fsync:
                os.fsync(self._fd)
        except OSError as exc:
            self._failed = f"{exc.strerror} ({_errno_name(exc)})"
            try:  # drop the torn piece so the file ends on a whole record
                os.ftruncate(self._fd, self.bytes_written)
            except OSError:
                pass  # the reader skips a torn tail anyway
            os.close(self._fd)
            self._fd = None
            hint = {errno.ENOSPC: "free disk space", errno.EFBIG: "raise the file size limit"
                    }.get(exc.errno or 0, "check the disk")
            raise RecordingError(f"{self.path}: writing {what} failed: {self._failed}; the "
                                 f"{self.records_written} earlier records are kept ({hint} "
                                 f"and start a new recording)") from None
        self.bytes_written += len(data)

    def write(self, parts: Sequence[bytes | bytearray | memoryview],
              timestamp_ns: int | None = None) -> None:
        """Append one multipart message, stamped ``timestamp_ns`` (default: now)."""
        ts = time.time_ns() if timestamp_ns is None else timestamp_ns
        self._append(encode_record(parts, ts), f"record {self.records_written}")
        self.records_written += 1

    def close(self) -> None:
        """Idempotent."""
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class RecordingReader:
    """Iterate the records of a recording; skip damaged records, stop cleanly at a torn tail.

    A record that fails its checks (magic, length, CRC, part table) is skipped: the reader
    looks for the next offset holding a record that passes every check and goes on from
    there, so a few flipped bytes cost the records they hit, not the rest of the file. After
    iterating, ``records_read`` says how many complete records came back, ``skips`` lists
    each damaged span as (offset, bytes, reason) with ``skipped_bytes`` their total, and
    ``tail_bytes`` / ``tail_reason`` describe what was cut off at the end, where no valid
    record follows (0 / None for a clean file). A bad *file header* raises RecordingError:
    that is not a recording."""

    #: bytes read at a time while looking for the next valid record
    RESYNC_CHUNK = 1 << 20

    def __init__(self, path: str | os.PathLike[str], *,
                 max_record_bytes: int = MAX_RECORD_BYTES) -> None:
        self.path = Path(path)
        self.max_record_bytes = max_record_bytes
        self.records_read = 0
        self.tail_bytes = 0
        self.tail_reason: str | None = None
        self.skips: list[tuple[int, int, str]] = []
        try:
            self._file: BinaryIO = open(self.path, "rb")  # noqa: SIM115 - closed by close()
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot open recording: {exc.strerror}") from None
        try:
            self.size = os.fstat(self._file.fileno()).st_size
            self.header = self._read_header()
            self._data_start = self._file.tell()
        except BaseException:
            self._file.close()
            raise

    @property
    def skipped_bytes(self) -> int:
        return sum(n for _, n, _ in self.skips)

    def damage(self) -> str | None:
        """One phrase for everything skipped or cut off (None for a clean file)."""
        said = [f"{reason} at byte {offset}: {n} bytes skipped to the next valid record"
                for offset, n, reason in self.skips[:3]]
        if len(self.skips) > 3:
            said.append(f"{len(self.skips) - 3} more damaged spans ({self.skipped_bytes} "
                        f"bytes skipped in all)")
        if self.tail_reason is not None:
            said.append(f"{self.tail_reason} ({self.tail_bytes} bytes cut off)")
        return "; ".join(said) if said else None

    def _read_header(self) -> RecordingHeader:
        raw = self._file.read(FILE_HEADER.size)
        if len(raw) < FILE_HEADER.size:
            raise RecordingError(f"{self.path}: {len(raw)} bytes, too short for a recording "
                                 f"header ({FILE_HEADER.size} bytes)")
        magic, major, minor, n, crc = FILE_HEADER.unpack(raw)
        if magic != MAGIC:
            raise RecordingError(f"{self.path}: not a relief recording (magic {magic!r})")
        if major != FORMAT_VERSION[0]:
            raise RecordingError(f"{self.path}: recording format {major}.{minor} not supported "
                                 f"(this build reads {FORMAT_VERSION[0]}.x)")
        if n > MAX_META_BYTES:
            raise RecordingError(f"{self.path}: header meta is {n} bytes, limit {MAX_META_BYTES}")
        meta_raw = self._file.read(n)
        if len(meta_raw) != n or zlib.crc32(meta_raw) != crc:
            raise RecordingError(f"{self.path}: recording header is truncated or corrupt "
                                 f"(CRC mismatch)")
        try:
            meta = msgpack.unpackb(meta_raw, raw=False, strict_map_key=True, max_bin_len=0,
                                   max_ext_len=0)
            protocol = tuple(int(v) for v in meta["protocol"])
            return RecordingHeader((major, minor), (protocol[0], protocol[1]),
                                   int(meta["created_ns"]), str(meta.get("scene", "")),
                                   tuple(str(p) for p in meta.get("pairs", ())),
                                   dict(meta.get("extra", {})))
        except (ValueError, TypeError, KeyError, IndexError, AttributeError,
                msgpack.UnpackException) as exc:
            raise RecordingError(f"{self.path}: recording header meta malformed ({exc})") \
                from None

    def _stop(self, offset: int, reason: str) -> None:
        self.tail_bytes = self.size - offset
        self.tail_reason = f"{reason} at byte {offset}"

    def _record_at(self, offset: int) -> tuple[Record, int] | str:
        """The record at ``offset`` and the offset after it, or why there is none."""
        f = self._file
        f.seek(offset)
        head = f.read(RECORD_HEADER.size)
        if len(head) < RECORD_HEADER.size:
            return "truncated record header"
        magic, size, ts, crc = RECORD_HEADER.unpack(head)
        if magic != RECORD_MAGIC:
            return f"bad record magic {magic!r}"
        if size > self.max_record_bytes or size < 5:
            return f"record length {size} outside 5..{self.max_record_bytes}"
        end = offset + RECORD_HEADER.size + size
        if end > self.size:
            self.size = os.fstat(f.fileno()).st_size  # a live recording may have grown
            if end > self.size:
                return "truncated record"
        body = f.read(size)
        if len(body) != size:
            return "truncated record"
        if zlib.crc32(body, zlib.crc32(head[4:16])) != crc:
            return "CRC mismatch"
        k = body[0]
        table_end = 1 + 4 * k
        if not 1 <= k <= MAX_PARTS or table_end > size:
            return f"record part count {k} invalid"
        lengths = struct.unpack_from(f"<{k}I", body, 1)
        if table_end + sum(lengths) != size:
            return "record part lengths do not add up"
        parts = []
        pos = table_end
        for n in lengths:
            parts.append(body[pos:pos + n])
            pos += n
        return Record(ts, tuple(parts), offset), end

    def _resync(self, start: int) -> int | None:
        """The first offset at or after ``start`` holding a valid record, or None."""
        f = self._file
        pos = start
        while pos + RECORD_HEADER.size <= self.size:
            f.seek(pos)
            chunk = f.read(self.RESYNC_CHUNK + len(RECORD_MAGIC) - 1)
            if len(chunk) < len(RECORD_MAGIC):
                return None
            hit = chunk.find(RECORD_MAGIC)
            while hit >= 0:
                if not isinstance(self._record_at(pos + hit), str):
                    return pos + hit
                hit = chunk.find(RECORD_MAGIC, hit + 1)
            pos += self.RESYNC_CHUNK
        return None

    def __iter__(self) -> Iterator[Record]:
        self.records_read = 0
        self.tail_bytes = 0
        self.tail_reason = None
        self.skips = []
        offset = self._data_start
        while True:
            if offset >= self.size:
                self.size = os.fstat(self._file.fileno()).st_size
                if offset >= self.size:
                    return
            got = self._record_at(offset)
            if isinstance(got, str):
                following = self._resync(offset + 1)
                if following is None:
                    return self._stop(offset, got)
                self.skips.append((offset, following - offset, got))
                offset = following
                continue
            rec, offset = got
            self.records_read += 1
            yield rec

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> RecordingReader:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
