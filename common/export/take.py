"""A take: one recording per camera pair, read back as frame sets in trigger order.

The exporters see a take the way the render server does: every pair's frame messages
(``common.protocol.recording`` + ``common.protocol.wire``), each pair's frames in trigger order
(one that is not newer than the last one of its pair is dropped as late, as the ingest
drops it), and a
*frame set* per trigger index holding every pair that delivered that index. A pair that
missed an index is simply absent from that set (an export shows what was captured, not the
server's stale repeat). The scene supplies the geometry: each pair's rig at the frame's
size, checked against the frame's calibration id exactly as the ingest checks it.

Opening a take scans every recording once (headers and CRCs, no decoding): a file that is
not a recording raises the reader's :class:`~common.errors.RecordingError` before anything is
written, and the scan finds where a torn tail or a malformed message stops a recording.
The frame sets before that point are exported; :attr:`Take.problem` then describes it and the
export ends with it as an error, so the output is valid and complete up to the bad record.

Frames carry wall-clock instants: a take whose capture clock is not the wall clock (a
ground-truth or offline take counts from 0) is placed at the time it was recorded
(:attr:`Take.clock_offset_ns`: the earliest recording's ``created_ns`` at its first frame),
the same offset for every pair, so a set's frames keep their common instant.
"""

from __future__ import annotations

import heapq
import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from common.camera import PinholeCamera
from common.errors import CodecError, ConfigError, RecordingError, WireError
from common.geometry import StereoRig
from common.points import PairPoints, pair_points
from common.protocol import wire
from common.protocol.codecs import CodecLimits, DecodedFrame
from common.protocol.recording import RecordingReader
from common.scene import FACES, SceneConfig, load_scene

log = logging.getLogger(__name__)

#: capture instants before this (2001-09-09) are not wall-clock time but counted from a start
WALL_CLOCK_MIN_NS = 10**18


@dataclass(frozen=True)
class PairFrame:
    """One decoded pair-frame of a take with its rig."""

    pair: str
    trigger_index: int
    capture_ns: int
    rig: StereoRig
    image: DecodedFrame

    @property
    def camera(self) -> PinholeCamera:
        """The rectified left camera the frame's pixels belong to."""
        return self.rig.rect_left

    @cached_property
    def points(self) -> PairPoints:
        """Colored world points of the frame (``common.points.pair_points``), once."""
        img = self.image
        return pair_points(self.camera, img.bgr, img.mask, img.height01, self.rig.box,
                           self.pair)


@dataclass(frozen=True)
class FrameSet:
    """The frames of every pair that delivered ``trigger_index``, in scene order;
    ``index`` is the set's position in the take (0 = its first trigger)."""

    index: int
    trigger_index: int
    frames: dict[str, PairFrame]

    @property
    def capture_ns(self) -> int:
        """The earliest capture instant of the set's frames."""
        return min(f.capture_ns for f in self.frames.values())

    def fused_points(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) float32 world points and (N, 3) uint8 RGB of every pair, fused."""
        parts = [f.points for f in self.frames.values()]
        if not parts:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
        return (np.concatenate([p.points_m for p in parts]),
                np.concatenate([p.colors_rgb for p in parts]))


@dataclass
class _Track:
    """What the scan learnt about one recording."""

    path: Path
    pair: str
    triggers: list[int] = field(default_factory=list)
    late: int = 0
    #: (trigger index before which the recording stops being usable, why) or None
    stop: tuple[int, str] | None = None
    #: the first frame's capture instant and the header's creation time (wall clock)
    first_capture_ns: int = 0
    created_ns: int = 0


def parse_frames(text: str | None) -> tuple[int, int | None]:
    """``--frames A:B`` (positions in the take, B exclusive; either side may be empty, one
    number N means the first N) -> (start, stop)."""
    if text is None or text == "":
        return 0, None
    try:
        if ":" not in text:
            return 0, int(text)
        a, b = text.split(":", 1)
        start, stop = int(a) if a else 0, int(b) if b else None
    except ValueError:
        raise ConfigError(f"must look like A:B (frame-set positions), got '{text}'",
                          key="--frames") from None
    if start < 0 or (stop is not None and stop <= start):
        raise ConfigError(f"'{text}' is empty or negative", key="--frames",
                          hint="give 0 <= A < B, e.g. 0:100")
    return start, stop


def resolve_scene(paths: Sequence[Path], scene: str | Path | None) -> SceneConfig:
    """The scene given, or the bundled scene (``common/scenes/NAME.toml``) the recordings'
    headers name."""
    if scene is not None:
        return load_scene(scene)
    names = set()
    for p in paths:
        with RecordingReader(p) as r:
            names.add(r.header.scene)
    if len(names) != 1:
        raise ConfigError(f"the recordings name different scenes ({', '.join(sorted(names))})",
                          key="--scene", hint="export the recordings of one take together")
    name = names.pop()
    bundled = Path(__file__).resolve().parents[1] / "scenes" / f"{name}.toml"
    if not bundled.is_file():
        raise ConfigError(f"the recordings were made with scene '{name}', which is not a "
                          f"bundled scene", key="--scene",
                          hint="pass the scene TOML they were recorded with: --scene S.toml")
    return load_scene(bundled)


class Take:
    """The recordings of one take (one per pair) and the scene that gives their geometry."""

    def __init__(self, paths: Sequence[str | Path], scene: SceneConfig) -> None:
        if not paths:
            raise ConfigError("no recordings given", key="REC",
                              hint="give one .relrec file per pair")
        self.paths = [Path(p) for p in paths]
        self.scene = scene
        self.limits = CodecLimits(max_width_px=4096, max_height_px=4096)
        self._rigs: dict[tuple[str, int, int], StereoRig] = {}
        self.tracks: list[_Track] = []
        for path in self.paths:
            self.tracks.append(self._scan(path))
        pairs = [t.pair for t in self.tracks]
        if len(set(pairs)) != len(pairs):
            raise ConfigError(f"two recordings are of the same pair: {pairs}", key="REC",
                              hint="give one recording per pair of the take")
        order = {p.face: i for i, p in enumerate(scene.pairs)}
        self.tracks.sort(key=lambda t: order[t.pair])
        #: the trigger index at which the take stops (a bad record), and why
        self.stop_trigger: int | None = None
        self.problem: RecordingError | None = None
        stops = [(t.stop[0], t) for t in self.tracks if t.stop is not None]
        if stops:
            trig, track = min(stops, key=lambda s: s[0])
            self.stop_trigger = trig
            assert track.stop is not None
            self.problem = RecordingError(f"{track.path}: {track.stop[1]}; the export stops "
                                          f"there (what was exported before it is complete)")
        #: added to the capture instants of a take not on the wall clock (else 0)
        self.clock_offset_ns = 0
        counted = [t for t in self.tracks if t.first_capture_ns < WALL_CLOCK_MIN_NS
                   <= t.created_ns]
        if counted:
            self.clock_offset_ns = min(t.created_ns - t.first_capture_ns for t in counted)
        every = sorted({i for t in self.tracks for i in t.triggers})
        if self.stop_trigger is not None:
            every = [i for i in every if i < self.stop_trigger]
        self.triggers: list[int] = every

    @property
    def pairs(self) -> list[str]:
        return [t.pair for t in self.tracks]

    def _scan(self, path: Path) -> _Track:
        track: _Track | None = None
        with RecordingReader(path) as reader:
            header_pairs = reader.header.pairs
            for rec in reader:
                try:
                    msg = wire.parse(rec.parts)
                except WireError as exc:
                    if track is None:
                        raise RecordingError(f"{path}: record at byte {rec.offset} is not a "
                                             f"valid wire message ({exc})") from None
                    track.stop = (track.triggers[-1] + 1 if track.triggers else 0,
                                  f"record at byte {rec.offset} is not a valid wire message "
                                  f"({exc})")
                    return track
                if not isinstance(msg, wire.FramePacket):
                    continue   # hello / client stats: not part of the picture
                if track is None:
                    track = self._new_track(path, msg.pair, header_pairs)
                    track.first_capture_ns = msg.capture_ns
                    track.created_ns = reader.header.created_ns
                elif msg.pair != track.pair:
                    raise RecordingError(f"{path}: holds frames of pairs '{track.pair}' and "
                                         f"'{msg.pair}'; a take has one recording per pair")
                if track.triggers and msg.trigger_index <= track.triggers[-1]:
                    track.late += 1
                    continue
                track.triggers.append(msg.trigger_index)
            if track is None:
                raise RecordingError(f"{path}: holds no frame messages"
                                     + (f" ({reader.tail_reason})" if reader.tail_reason else ""))
            if reader.tail_reason:
                track.stop = (track.triggers[-1] + 1,
                              f"{reader.tail_reason} ({reader.tail_bytes} bytes cut off)")
        return track

    def _new_track(self, path: Path, pair: str, header_pairs: tuple[str, ...]) -> _Track:
        if pair not in FACES or pair not in {p.face for p in self.scene.pairs}:
            raise ConfigError(f"{path}: frames of pair '{pair}', which scene "
                              f"'{self.scene.name}' does not have", key="--scene",
                              hint="pass the scene the take was recorded with")
        if header_pairs and pair not in header_pairs:
            log.warning("%s: header names pairs %s but its frames are of '%s'", path,
                        list(header_pairs), pair)
        return _Track(path=path, pair=pair)

    def rig(self, pair: str, width: int, height: int) -> StereoRig:
        key = (pair, width, height)
        rig = self._rigs.get(key)
        if rig is None:
            rig = StereoRig.from_pair(self.scene.pair(pair), self.scene, size=(width, height))
            self._rigs[key] = rig
        return rig

    def select(self, start: int = 0, stop: int | None = None) -> list[int]:
        """Trigger indices of the frame sets at positions start..stop-1."""
        return self.triggers[start:stop]

    def _packets(self, track: _Track, wanted: set[int]) -> Iterator[wire.FramePacket]:
        last = -1
        with RecordingReader(track.path) as reader:
            for rec in reader:
                try:
                    msg = wire.parse(rec.parts)
                except WireError:
                    return   # the scan found it: the take stops before it
                if not isinstance(msg, wire.FramePacket) or msg.trigger_index <= last:
                    continue
                last = msg.trigger_index
                if self.stop_trigger is not None and last >= self.stop_trigger:
                    return
                if last in wanted:
                    yield msg

    def frame(self, pkt: wire.FramePacket) -> PairFrame:
        rig = self.rig(pkt.pair, pkt.width, pkt.height)
        if pkt.calibration_id != rig.calibration_id:
            raise ConfigError(f"pair '{pkt.pair}' was recorded with calibration "
                              f"'{pkt.calibration_id}', the scene gives '{rig.calibration_id}'",
                              key="--scene", hint="pass the scene the take was recorded with")
        try:
            image = pkt.decode(self.limits)
        except CodecError as exc:
            raise RecordingError(f"pair '{pkt.pair}' frame {pkt.trigger_index}: {exc}") \
                from None
        ns = pkt.capture_ns
        if ns < WALL_CLOCK_MIN_NS:
            ns += self.clock_offset_ns
        return PairFrame(pkt.pair, pkt.trigger_index, ns, rig, image)

    def frame_sets(self, start: int = 0, stop: int | None = None) -> Iterator[FrameSet]:
        """Decoded frame sets at positions start..stop-1, in trigger order."""
        triggers = self.select(start, stop)
        wanted = set(triggers)
        position = {t: start + i for i, t in enumerate(triggers)}
        streams = [((p.trigger_index, k, p) for p in self._packets(t, wanted))
                   for k, t in enumerate(self.tracks)]
        current: int | None = None
        frames: dict[str, PairFrame] = {}
        for trig, _k, pkt in heapq.merge(*streams, key=lambda e: (e[0], e[1])):
            if current is not None and trig != current:
                yield FrameSet(position[current], current, frames)
                frames = {}
            current = trig
            frames[pkt.pair] = self.frame(pkt)
        if current is not None:
            yield FrameSet(position[current], current, frames)
