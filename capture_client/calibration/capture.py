"""Board views from every pair's own cameras at once, grouped by trigger index.

``capture_studio`` opens each pair's two sources (a synthetic pair must show the board:
``synthetic://front/left?board=charuco``), pairs left and right frames by trigger, finds
the board in both (OpenCV, on worker threads) and hands the views to a
``StudioCollector``. The collector is pure bookkeeping a test can drive without cameras: it
sees every trigger index once all pairs are past it, so it knows which pairs saw the board
at the same instant. It keeps, per pair, the views that add coverage (``ViewSelector``), the
first still run of the origin pair (the origin placement, ``common.studio_frame``) and every
frame two or more pairs saw together (which ties them together), and says when there is
enough: every pair has its views, the origin is seen, and every pair is linked to the
origin pairs through shared views. Progress goes to the terminal as one line per step, with
each pair's coverage map at the end.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import signal
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from capture_client.calibrate import BoardSpec, BoardView
from capture_client.calibration.views import Coverage, PairView, StillTracker, ViewSelector
from capture_client.sources import Frame, FrameSource, SourceConfig, SourceUri, open_source
from capture_client.sync import StereoPair, TriggerPairer, TriggerTickListener
from common.errors import CalibrationError, ConfigError, SourceEnded
from common.scene import PairConfig, SceneConfig
from common.studio_frame import nominal_cameras, placement_order

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class CaptureConfig:
    """views: stereo views to keep per pair; links: shared views wanted between two linked
    pairs; origin_frames: consecutive still frames that make the origin view; min_corners:
    corners both cameras of a pair must see for a view to count."""

    views: int = 20
    links: int = 8
    origin_frames: int = 8
    min_corners: int = 8


@dataclass(frozen=True)
class LinkView:
    """One trigger index at which two or more pairs saw the board (both cameras each)."""

    index: int
    views: dict[str, PairView]


@dataclass(frozen=True)
class OriginRun:
    """One origin placement held still: the diagonal it faced and, per pair that saw it,
    its views of the run."""

    diagonal: tuple[str, ...]
    views: dict[str, list[PairView]]


@dataclass(frozen=True)
class StudioViews:
    """What the capture kept: per pair its views and coverage, the origin pair's still run,
    the shared views, the image size and how many trigger indices were looked at."""

    size: tuple[int, int]
    faces: tuple[str, ...]
    kept: dict[str, list[PairView]]
    coverage: dict[str, Coverage]
    counts: dict[str, dict[str, int]]
    #: the origin placements found, in the order they were made (empty: none)
    origin: list[OriginRun]
    links: list[LinkView]
    frames: int
    #: ``capture_studio(only=...)``: every view in which a camera found the board
    recorded: dict[str, list[PairView]] | None = None

    def edge_counts(self) -> dict[tuple[str, str], int]:
        """Shared views per pair of pairs (names in scene order)."""
        out: dict[tuple[str, str], int] = {}
        for link in self.links:
            names = [f for f in self.faces if f in link.views]
            for i, a in enumerate(names):
                for b in names[i + 1:]:
                    out[(a, b)] = out.get((a, b), 0) + 1
        return out


def linked_faces(faces: Sequence[str], origins: Iterable[str],
                 edges: dict[tuple[str, str], int], min_views: int) -> set[str]:
    """Pairs reachable from the ``origins`` through edges with at least ``min_views``
    views."""
    reached = set(origins)
    changed = True
    while changed:
        changed = False
        for (a, b), n in edges.items():
            if n >= min_views and (a in reached) != (b in reached):
                reached |= {a, b}
                changed = True
    return reached & set(faces)


class StudioCollector:
    """Groups the pairs' views by trigger index and keeps what calibration needs (module
    docstring). ``add`` a pair's views in increasing index, ``end`` a pair whose cameras
    stopped; ``complete`` says when there is enough."""

    def __init__(self, faces: Sequence[str], size: tuple[int, int],
                 K_guess: dict[str, F64], config: CaptureConfig, *,
                 record: bool = False) -> None:
        self.faces = tuple(faces)
        #: with ``record``: every view in which a camera found the board, per pair
        self.recorded: dict[str, list[PairView]] | None = {f: [] for f in faces} \
            if record else None
        self.size = size
        self.config = config
        self.placements = placement_order(self.faces)
        self.origin: list[OriginRun] = []
        self._origin_open = True
        self._last_origin = -1
        self._recent: list[dict[str, PairView]] = []
        self._origin_run: set[int] = set()
        self.selectors = {f: ViewSelector(size, config.views, K_guess[f], config.min_corners)
                          for f in self.faces}
        self.still = StillTracker(config.origin_frames)
        self.links: list[LinkView] = []
        self._pending: dict[int, dict[str, PairView]] = {}
        self._last: dict[str, int] = {f: -1 for f in self.faces}
        self._ended: set[str] = set()
        self._settled = -1

    def add(self, face: str, view: PairView) -> None:
        if view.index <= self._last[face]:
            raise CalibrationError(f"pair '{face}': trigger index {view.index} came after "
                                   f"{self._last[face]}; its cameras' trigger counters "
                                   f"restarted. Restart the calibration")
        self._last[face] = view.index
        if self.recorded is not None and (view.left is not None or view.right is not None):
            self.recorded[face].append(view)
        self._pending.setdefault(view.index, {})[face] = view
        self._settle()

    def end(self, face: str) -> None:
        self._ended.add(face)
        self._settle()

    @property
    def frames(self) -> int:
        return self._settled + 1

    def _settle(self) -> None:
        live = [self._last[f] for f in self.faces if f not in self._ended]
        upto = min(live) if live else max(self._pending, default=self._settled)
        for index in sorted(i for i in self._pending if i <= upto):
            self._take(index, self._pending.pop(index))
            self._settled = max(self._settled, index)

    def _take(self, index: int, views: dict[str, PairView]) -> None:
        both = {}
        for face, view in views.items():
            self.selectors[face].offer(view)
            if view.common_corners() >= self.config.min_corners:
                both[face] = view
        if self._origin_open:
            self._track_origin(index, views, both)
        if len(both) >= 2 and index not in self._origin_run:
            self.links.append(LinkView(index=index, views=both))

    def _track_origin(self, index: int, views: dict[str, PairView],
                      both: dict[str, PairView]) -> None:
        """The origin placements: still runs, in turn, seen only by pairs of the next
        placement's diagonal; after the first, the next must follow within a few
        seconds (else the origin is done and the board is being walked)."""
        k = len(self.origin)
        if k and index - self._last_origin > max(4 * self.config.origin_frames, 100):
            self._origin_open = False
            return
        diagonal = self.placements[k]
        present = [f for f in diagonal if f in self.faces]
        self._recent = (self._recent + [views])[-self.config.origin_frames:]
        # only pairs of this diagonal see it (a pair there may be blind: it is then left
        # out, and refused for its own views later); a pair sees it when its left camera
        # does (its right one, 6 degrees further round, may see it too obliquely)
        seeing = [f for f in present if (v := views.get(f)) is not None and
                  v.left is not None and len(v.left.ids) >= self.config.min_corners]
        others = [f for f, v in both.items() if f not in present]
        if seeing and not others:
            self.still.offer(views[seeing[0]])
        else:
            self.still.offer(PairView(index, None, None))
        if self.still.found is None:
            return
        run = {v.index for v in self.still.found}
        seen = {}
        for face in present:
            mine = [r[face] for r in self._recent if face in r and r[face].index in run]
            if len(mine) == len(run):
                seen[face] = mine
        self.origin.append(OriginRun(diagonal=tuple(diagonal), views=seen))
        self._origin_run |= run
        # a still run ties its pairs to the studio frame itself: as shared views it would
        # count one pose many times
        self.links = [link for link in self.links if link.index not in run]
        self._last_origin = index
        self._recent = []
        self.still = StillTracker(self.config.origin_frames)
        if len(self.origin) == len(self.placements):
            self._origin_open = False

    @property
    def origin_faces(self) -> set[str]:
        """Pairs some origin placement ties to the studio frame."""
        return {f for run in self.origin for f in run.views}

    def edge_counts(self) -> dict[tuple[str, str], int]:
        return self.result().edge_counts()

    @property
    def complete(self) -> bool:
        if self._origin_open or not self.origin or \
                not all(s.done for s in self.selectors.values()):
            return False
        edges = self.edge_counts()
        reached = linked_faces(self.faces, self.origin_faces, edges, self.config.links)
        if reached != set(self.faces):
            return False
        # every pair also shares views of its own with a neighbour (the origin run alone
        # ties the origin pairs through one board pose)
        shared = {f: sum(n for e, n in edges.items() if f in e) for f in self.faces}
        return len(self.faces) == 1 or min(shared.values()) >= self.config.links

    def status_line(self) -> str:
        parts = [f"frame {self.frames:4d}"]
        if self._origin_open:
            origin = f"origin {len(self.origin)}/{len(self.placements)} placements " \
                     f"({len(self.still.run)}/{self.config.origin_frames} still)"
        else:
            origin = f"origin ok ({len(self.origin)} placements)" if self.origin else \
                "no origin"
        parts.append(origin)
        for f, s in self.selectors.items():
            parts.append(f"{f} {len(s.kept)}/{s.target} ({s.coverage.fraction:.0%})")
        edges = self.edge_counts()
        if edges:
            parts.append("links " + " ".join(f"{a}-{b}:{n}" for (a, b), n in edges.items()))
        return " | ".join(parts)

    def result(self) -> StudioViews:
        return StudioViews(
            size=self.size, faces=self.faces,
            kept={f: list(s.kept) for f, s in self.selectors.items()},
            coverage={f: s.coverage for f, s in self.selectors.items()},
            counts={f: {"seen": s.seen, "one_camera": s.one_camera, "poor": s.poor}
                    for f, s in self.selectors.items()},
            origin=list(self.origin), links=list(self.links),
            recorded=None if self.recorded is None else
            {f: list(v) for f, v in self.recorded.items()},
            frames=self.frames)


# --------------------------------------------------------------------------- the cameras

def open_pair_sources(scene: SceneConfig, pair: PairConfig,
                      listener: TriggerTickListener | None) -> tuple[FrameSource, FrameSource,
                                                                     str]:
    """The pair's two sources and the sync mode that pairs their frames ('index': by
    trigger index alone, ``IndexPairer``)."""
    schemes = {SourceUri.parse(pair.left).scheme, SourceUri.parse(pair.right).scheme}
    if "synthetic" in schemes:
        if schemes != {"synthetic"}:
            raise ConfigError("a pair cannot mix synthetic and real cameras",
                              key=f"pairs.{pair.face}")
        from capture_client.sources.synthetic_board import SyntheticBoardSource
        for side, uri in (("left", pair.left), ("right", pair.right)):
            if "board" not in SourceUri.parse(uri).params:
                raise ConfigError(f"synthetic camera '{uri}' shows the walker, not a "
                                  f"calibration board", file=str(scene.source_path or ""),
                                  key=f"pairs.{pair.face}.{side}",
                                  hint="add ?board=charuco to both of the pair's URIs for "
                                       "the synthetic studio's calibration")
        # the walk waits for the calibration (nothing is dropped) and numbers its frames
        sources = [SyntheticBoardSource.from_uri(uri, scene, pace=False)
                   for uri in (pair.left, pair.right)]
        return sources[0], sources[1], "index"
    # recorded takes are read as fast as they are taken (nothing lost); live cameras ignore
    # it; both of a pair's files rebase their media time at one instant
    epoch_ns = time.monotonic_ns()
    left, right = (open_source(uri, SourceConfig(name=f"{pair.face}.{side}",
                                                 fps=scene.frames.fps, pace=False,
                                                 epoch_ns=epoch_ns))
                   for side, uri in (("left", pair.left), ("right", pair.right)))
    if left.frame_locked and right.frame_locked:
        return left, right, "index"   # one take's two files: by frame index alone
    if "file" in schemes:
        raise ConfigError("a recorded calibration walk pairs its frames, in every pair, by "
                          "their index in the files", key=f"pairs.{pair.face}",
                          file=str(scene.source_path or ""),
                          hint="give every pair's two file:// URIs ?trigger=index")
    return left, right, scene.trigger.mode


class IndexPairer:
    """Pairs frame-locked cameras (the synthetic walk) by trigger index alone: their clocks
    say nothing, every frame has its index and its partner comes sooner or later."""

    def __init__(self) -> None:
        self._waiting: dict[str, dict[int, Frame]] = {"left": {}, "right": {}}

    def push(self, side: str, frame: Frame) -> list[StereoPair]:
        other = "right" if side == "left" else "left"
        index = frame.trigger_id if frame.trigger_id is not None else frame.sequence
        partner = self._waiting[other].pop(index, None)
        if partner is None:
            self._waiting[side][index] = frame
            return []
        left, right = (frame, partner) if side == "left" else (partner, frame)
        return [StereoPair(left=left, right=right, trigger_index=index,
                           skew_ns=right.timestamp_ns - left.timestamp_ns)]

    def flush(self) -> list[StereoPair]:
        for waiting in self._waiting.values():
            waiting.clear()
        return []


def _detect(board: BoardSpec, pair: StereoPair) -> tuple[BoardView | None, BoardView | None]:
    return board.detect(pair.left.image), board.detect(pair.right.image)


async def _read_pair(face: str, left: FrameSource, right: FrameSource,
                     pairer: TriggerPairer | IndexPairer,
                     out: asyncio.Queue[tuple[str, StereoPair | None]]) -> None:
    """Pair one pair's frames and hand them on (None when its cameras end)."""
    async def pump(side: str, source: FrameSource) -> None:
        while True:
            try:
                frame = await source.recv()
            except SourceEnded:
                return
            for pair in pairer.push(side, frame):  # type: ignore[arg-type]
                await out.put((face, pair))

    try:
        await asyncio.gather(pump("left", left), pump("right", right))
        for pair in pairer.flush():
            await out.put((face, pair))
    finally:
        await asyncio.gather(left.stop(), right.stop(), return_exceptions=True)
    await out.put((face, None))


async def capture_studio(scene: SceneConfig, board: BoardSpec, config: CaptureConfig, *,
                         progress: Callable[[str], None] = print, workers: int = 2,
                         only: str | None = None, seconds: float | None = None
                         ) -> StudioViews:
    """Read every pair's cameras until the collector has enough (or the cameras end) and
    return what it kept (module docstring). ``only``: read that pair's cameras alone (on
    its own client PC) and keep every view in which a camera found the board
    (``StudioViews.recorded``), until its cameras end, ``seconds`` pass or Ctrl-C."""
    pairs = [scene.pair(only)] if only else list(scene.pairs)
    faces = [p.face for p in pairs]
    size = (scene.frames.width, scene.frames.height)
    nominal = nominal_cameras(scene)
    collector = StudioCollector(faces, size, {f: nominal[f][0].K for f in faces}, config,
                                record=only is not None)
    real = any(SourceUri.parse(p.left).scheme not in ("synthetic", "file") for p in pairs)
    if real and scene.trigger.mode == "free" and len(scene.pairs) > 1:
        raise ConfigError("trigger mode 'free' numbers each pair's frames on its own, so no "
                          "frame of one pair can be matched with another's",
                          file=str(scene.source_path or ""), key="trigger.mode",
                          hint="calibrate the studio with mode = \"software\" (relief "
                               "trigger on the render host) or \"hardware\"")
    listener = None
    if scene.trigger.mode == "software" and real:
        listener = TriggerTickListener(scene.server.trigger_address)
        listener.start()
    queue: asyncio.Queue[tuple[str, StereoPair | None]] = asyncio.Queue(maxsize=2 * len(faces))
    readers = []
    for pair in pairs:
        left, right, mode = open_pair_sources(scene, pair, listener)
        pairer: TriggerPairer | IndexPairer = IndexPairer() if mode == "index" else \
            TriggerPairer(mode, int(scene.trigger.slop_ms * 1e6),
                          ticks=listener if mode == "software" else None)
        readers.append(asyncio.create_task(_read_pair(pair.face, left, right, pairer, queue)))
    stop = asyncio.Event()
    with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
        asyncio.get_running_loop().add_signal_handler(signal.SIGINT, stop.set)
    deadline = None if seconds is None else time.monotonic() + seconds
    loop = asyncio.get_running_loop()
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="board-detect")
    first = " and ".join(collector.placements[0])
    progress(f"studio calibration: {len(faces)} pairs ({', '.join(faces)}); step 1: the "
             f"board on its stand at the box centre, held still facing between the {first} "
             f"pairs, then each quarter turn ({len(collector.placements)} placements); step "
             f"2: the board walked in front of every pair and between neighbouring pairs")
    order: dict[str, list[tuple[int, asyncio.Future[tuple[BoardView | None,
                                                          BoardView | None]]]]] = {
        f: [] for f in faces}
    live = set(faces)
    last_print = 0.0
    try:
        while live and (only is not None or not collector.complete) and not stop.is_set():
            if deadline is not None and time.monotonic() > deadline:
                break
            try:
                face, pair = await asyncio.wait_for(queue.get(), timeout=0.5)
            except TimeoutError:
                continue
            if pair is None:
                for index, fut in order[face]:
                    lv, rv = await fut
                    collector.add(face, PairView(index, lv, rv))
                order[face].clear()
                collector.end(face)
                live.discard(face)
                continue
            shape = pair.left.image.shape[1], pair.left.image.shape[0]
            if shape != size:
                raise CalibrationError(f"pair '{face}': its cameras deliver {shape[0]}x"
                                       f"{shape[1]} frames but the scene streams {size[0]}x"
                                       f"{size[1]}; calibrate at the streaming resolution "
                                       f"(set the cameras' mode or the scene's [frames])")
            order[face].append((pair.trigger_index,
                                loop.run_in_executor(pool, _detect, board, pair)))
            # keep each pair's detections in trigger order, a few in flight
            while order[face] and (order[face][0][1].done() or len(order[face]) > 2):
                index, fut = order[face].pop(0)
                lv, rv = await fut
                collector.add(face, PairView(index, lv, rv))
            now = time.monotonic()
            if now - last_print >= 1.0:
                progress(collector.status_line())
                last_print = now
    finally:
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            asyncio.get_running_loop().remove_signal_handler(signal.SIGINT)
        for task in readers:
            task.cancel()
        await asyncio.gather(*readers, return_exceptions=True)
        for futs in order.values():
            for _i, fut in futs:
                fut.cancel()
        pool.shutdown(wait=True, cancel_futures=True)
        if listener is not None:
            listener.stop()
    progress(collector.status_line())
    # what was read so far counts too (Ctrl-C, the time limit)
    for face in live:
        collector.end(face)
    views = collector.result()
    for face in faces:
        cov = views.coverage[face]
        progress(f"{face}: {len(views.kept[face])} views kept, image coverage "
                 f"{cov.fraction:.0%}, {len(cov.tilts)} tilts, {len(cov.sizes)} distances")
        for line in cov.map_lines():
            progress(f"    {line}")
    return views


# --------------------------------------------------------------------------- views files

VIEWS_FORMAT = "relief-board-views/1"


def _view_dict(v: BoardView | None) -> dict[str, Any] | None:
    if v is None:
        return None
    return {"ids": v.ids.tolist(), "px": np.round(v.image_px.astype(np.float64), 4).tolist()}


def save_views(path: Path, face: str, views: Sequence[PairView], size: tuple[int, int],
               board: BoardSpec) -> None:
    """One pair's board views (``capture_studio(only=...)``) as JSON, for
    ``load_views`` on the machine that runs the studio calibration."""
    data = {"format": VIEWS_FORMAT, "pair": face, "image_size": list(size),
            "board": board.to_dict(),
            "views": [{"index": v.index, "left": _view_dict(v.left),
                       "right": _view_dict(v.right)} for v in views]}
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data))
    tmp.replace(path)


def load_views(path: Path, board: BoardSpec) -> tuple[str, tuple[int, int], list[PairView]]:
    """(pair, image size, views) of a ``save_views`` file made with the same ``board``."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError("board views file not found", file=str(path),
                          hint="run 'relief calibrate studio --pair P' on that pair's client "
                               "PC and copy its file here") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"cannot read board views: {exc}", file=str(path)) from None
    if data.get("format") != VIEWS_FORMAT:
        raise ConfigError(f"not a relief board views file (format {data.get('format')!r})",
                          file=str(path))
    if data.get("board") != board.to_dict():
        raise ConfigError(f"captured with another board ({data.get('board')})",
                          file=str(path), key="board",
                          hint="give the same --board/--squares/--square-mm/--marker-mm/"
                               "--dictionary as the capture")
    corners = board.charuco_board().getChessboardCorners() if board.kind == "charuco" \
        else None

    def view(d: dict[str, Any] | None) -> BoardView | None:
        if d is None:
            return None
        ids = np.asarray(d["ids"], np.int32)
        if corners is not None:
            obj = corners[ids].astype(np.float32)
        else:
            nx = board.squares_x - 1
            obj = np.stack([(ids % nx + 1) * board.square_m, (ids // nx + 1) * board.square_m,
                            np.zeros(len(ids))], axis=1).astype(np.float32)
        return BoardView(ids=ids, object_m=obj,
                         image_px=np.asarray(d["px"], np.float32).reshape(-1, 2))

    views = [PairView(int(v["index"]), view(v["left"]), view(v["right"]))
             for v in data["views"]]
    w, h = (int(x) for x in data["image_size"])
    return str(data["pair"]), (w, h), views
