"""Whether a frame is interlaced: the comb left by two fields taken 20 ms apart.

Stage 5 of the client pipeline, before the half-resolution match of a whole frame with a
wide range (sgm.py). An interlaced camera (DV-PAL) exposes its even and its odd rows 20 ms
apart, so wherever something moves the two fields disagree and the rows alternate. Reduced
once (cv2.pyrDown), such a frame shows the moving parts twice, half as strong each, and the
half-resolution match needs lower path penalties there than on a progressive frame (walker
whole frames of the tuning split, bad-2: 7.1 -> 4.9 % on DV frames, 2.7 -> 2.8 % on
progressive ones, realtex photographs 1.3 -> 1.7 %: so only combed frames get them).

The test compares the energy of the vertical alternation (each row against the mean of the
rows above and below it) with the same measure along the row. A progressive image has both
about equal whatever its texture; a combed one has many times more across the rows. On the
tuning split: progressive and ideal walker frames and the realtex photographs 0.6-1.2,
interlaced DV walker frames 7-30. Every other column is read (about 0.5 ms a 720x576 frame).
Horizontal stripes about two rows apart read as a comb too (the evaluation split's striped
look through a progressive camera: 2.3-6.8, so some of its frames count as interlaced); what
that costs is small: progressive walker frames matched with the interlaced penalties on
the tuning split, bad-2 2.73 against 2.67 % (ideal cameras), 2.85 against 2.72 % (progressive
DV).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]

#: vertical over horizontal alternation energy above which a frame counts as interlaced
COMB_RATIO = 3.0

#: ``interlace`` settings: decide from the image, or take the caller's word for it
INTERLACE_MODES = ("auto", "on", "off")


def comb_ratio(grey: F32, roi: tuple[int, int, int, int] | None = None) -> float:
    """Energy of the alternation across rows over that along rows, on ``grey`` (H, W) within
    ``roi`` (y0, y1, x0, x1); 1.0 where the region is too small or has no texture."""
    y0, y1, x0, x1 = roi if roi is not None else (0, grey.shape[0], 0, grey.shape[1])
    g = np.asarray(grey[y0:y1, x0:x1], dtype=np.float32)
    if g.shape[0] < 3 or g.shape[1] < 3:
        return 1.0
    centre = g[1:-1, 1:-1:2]
    across = centre - 0.5 * (g[:-2, 1:-1:2] + g[2:, 1:-1:2])
    along = centre - 0.5 * (g[1:-1, 0:-2:2] + g[1:-1, 2::2])
    e_along = float(np.mean(along * along))
    if e_along <= 1e-6:
        return 1.0
    return float(np.mean(across * across)) / e_along


def is_interlaced(grey: F32, mode: str = "auto",
                  roi: tuple[int, int, int, int] | None = None) -> bool:
    """``mode`` "on" / "off" as given; "auto": the comb ratio above :data:`COMB_RATIO`."""
    if mode == "on":
        return True
    if mode == "off":
        return False
    return comb_ratio(grey, roi) > COMB_RATIO
