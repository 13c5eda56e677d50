"""Board views of one pair: what each frame shows, and which frames are worth keeping.

A calibration is as good as the spread of its views: corners over the whole image (for the
distortion and principal point), tilts in every direction (for the focal length) and a range
of distances. ``ViewSelector`` keeps a stereo view (the board found by both cameras of the
pair at one trigger index) only when it adds to that coverage, until the pair has the
number of views asked for; ``Coverage`` holds what the kept views cover and draws it as a
small map for the terminal. ``StillTracker`` recognises the board held still (the origin
placement) from consecutive views.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from capture_client.calibrate import BoardView, stereo_common

F64 = NDArray[np.float64]

#: the coverage grid over the left image (columns, rows)
GRID = (8, 6)
#: tilt bins: fronto-parallel, then four directions at two magnitudes
TILT_EDGES_DEG = (12.0, 28.0)
#: apparent size bins: the board's width over the image width
SIZE_EDGES = (0.28, 0.45)


@dataclass(frozen=True)
class PairView:
    """The board in one frame of a pair: trigger index, left and right detections (None
    where that camera did not find it)."""

    index: int
    left: BoardView | None
    right: BoardView | None

    def common_corners(self) -> int:
        if self.left is None or self.right is None:
            return 0
        return len(stereo_common(self.left, self.right)[0])


@dataclass(frozen=True)
class ViewFeatures:
    """Where a view falls: grid cells its corners touch, tilt bin and size bin."""

    cells: frozenset[int]
    tilt_bin: int
    size_bin: int


def view_features(view: BoardView, size: tuple[int, int], K_guess: F64) -> ViewFeatures:
    """The coverage a left-camera view adds; ``K_guess`` is a rough camera matrix (the tilt
    binning needs only a rough focal length)."""
    w, h = size
    px = view.image_px.astype(np.float64)
    cx = np.clip((px[:, 0] / w * GRID[0]).astype(int), 0, GRID[0] - 1)
    cy = np.clip((px[:, 1] / h * GRID[1]).astype(int), 0, GRID[1] - 1)
    cells = frozenset((cy * GRID[0] + cx).tolist())
    ok, rvec, _tvec = cv2.solvePnP(view.object_m.astype(np.float64), px, K_guess, None)
    tilt_bin = 0
    if ok:
        R, _ = cv2.Rodrigues(rvec)
        n = R[:, 2]
        tilt = math.degrees(math.acos(min(1.0, abs(float(n[2])))))
        if tilt >= TILT_EDGES_DEG[0]:
            quadrant = int(((math.degrees(math.atan2(n[1], n[0])) + 45) % 360) // 90)
            tilt_bin = 1 + quadrant + (4 if tilt >= TILT_EDGES_DEG[1] else 0)
    span = float(px[:, 0].max() - px[:, 0].min()) / w
    size_bin = int(np.searchsorted(SIZE_EDGES, span))
    return ViewFeatures(cells=cells, tilt_bin=tilt_bin, size_bin=size_bin)


@dataclass
class Coverage:
    """What a pair's kept views cover: corner counts per grid cell, tilt and size bins."""

    cells: NDArray[np.int64] = field(default_factory=lambda: np.zeros(GRID[0] * GRID[1],
                                                                       np.int64))
    tilts: set[int] = field(default_factory=set)
    sizes: set[int] = field(default_factory=set)

    def gain(self, f: ViewFeatures) -> int:
        """How much a view adds: cells seen fewer than twice, plus new tilt and size bins."""
        fresh = sum(1 for c in f.cells if self.cells[c] < 2)
        return fresh + 2 * (f.tilt_bin not in self.tilts) + (f.size_bin not in self.sizes)

    def add(self, f: ViewFeatures) -> None:
        for c in f.cells:
            self.cells[c] += 1
        self.tilts.add(f.tilt_bin)
        self.sizes.add(f.size_bin)

    @property
    def fraction(self) -> float:
        """Share of the image's grid cells that hold a corner of some kept view."""
        return float(np.mean(self.cells > 0))

    def map_lines(self) -> list[str]:
        """The grid as text rows: '.' no view, 1-9 views (capped), as the image lies."""
        grid = self.cells.reshape(GRID[1], GRID[0])
        return ["".join("." if v == 0 else str(min(9, int(v))) for v in row) for row in grid]


class ViewSelector:
    """Keeps one pair's stereo views that add coverage, up to ``target`` views.

    ``size``: (width, height) of the images; ``K_guess``: a rough left camera matrix;
    ``min_corners``: corners both cameras must see for a view to count."""

    def __init__(self, size: tuple[int, int], target: int, K_guess: F64,
                 min_corners: int = 8) -> None:
        self.size = size
        self.target = target
        self.K_guess = K_guess
        self.min_corners = min_corners
        self.coverage = Coverage()
        self.kept: list[PairView] = []
        self.seen = 0       # frames where both cameras found the board
        self.one_camera = 0  # frames where only one camera did
        self.poor = 0       # both found it, but too few common corners

    @property
    def done(self) -> bool:
        return len(self.kept) >= self.target

    def offer(self, view: PairView) -> bool:
        """Take the view if it adds coverage (and the pair still needs views)."""
        if view.left is None or view.right is None:
            if view.left is not None or view.right is not None:
                self.one_camera += 1
            return False
        if view.common_corners() < self.min_corners:
            self.poor += 1
            return False
        self.seen += 1
        if self.done:
            return False
        f = view_features(view.left, self.size, self.K_guess)
        if self.kept and self.coverage.gain(f) < 1:
            return False
        self.coverage.add(f)
        self.kept.append(view)
        return True


class StillTracker:
    """Finds the first run of ``frames`` consecutive views in which the board does not
    move (corners within ``still_px`` RMS of the run's first view): the origin placement."""

    def __init__(self, frames: int, still_px: float = 0.5) -> None:
        self.frames = frames
        self.still_px = still_px
        self.run: list[PairView] = []
        self.found: list[PairView] | None = None

    def offer(self, view: PairView) -> None:
        """The next view of the tracked pair (its left camera decides)."""
        if self.found is not None:
            return
        if view.left is None or not self._still(view):
            self.run = [view] if view.left is not None else []
            return
        self.run.append(view)
        if len(self.run) >= self.frames:
            self.found = list(self.run)

    def _still(self, view: PairView) -> bool:
        if not self.run:
            return True
        first = self.run[0]
        last = self.run[-1]
        if view.index != last.index + 1:
            return False
        assert first.left is not None and view.left is not None
        common, a, b = np.intersect1d(first.left.ids, view.left.ids, return_indices=True)
        if len(common) < 0.8 * len(first.left.ids):
            return False
        d = first.left.image_px[a] - view.left.image_px[b]
        return float(np.sqrt(np.mean(np.sum(d * d, axis=1)))) <= self.still_px


def mean_view(views: list[BoardView]) -> BoardView | None:
    """One view from several of a board held still: each corner found in at least half of
    them, its pixel position averaged over those (less noise than any one frame); None
    when no corner is."""
    if not views:
        return None
    seen: dict[int, list[NDArray[np.float64]]] = {}
    obj: dict[int, NDArray[np.float32]] = {}
    for v in views:
        for i, o, p in zip(v.ids.tolist(), v.object_m, v.image_px, strict=True):
            seen.setdefault(i, []).append(p.astype(np.float64))
            obj[i] = o
    ids = sorted(i for i, ps in seen.items() if 2 * len(ps) >= len(views))
    if not ids:
        return None
    return BoardView(ids=np.array(ids, np.int32), object_m=np.stack([obj[i] for i in ids]),
                     image_px=np.stack([np.mean(seen[i], axis=0) for i in ids])
                     .astype(np.float32))
