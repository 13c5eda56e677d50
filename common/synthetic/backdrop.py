"""An uneven blue screen for the synthetic studio: a wrinkled cyclorama and a scuffed floor.

A real blue screen is a hung cloth: brighter where the lights aim, darker towards the top
and into the cove where it meets the floor, with vertical folds from where it hangs and
bunched diagonal folds at the bottom. ``BlueScreen`` models it as a cylinder of radius
``radius_m`` round the box centre (big enough to surround every camera of the rig) and a
floor disc inside it, each with a brightness texture in its own surface coordinates (arc
length and height on the wall, x/z on the floor), built once per seed and looked up with
bilinear interpolation, so every camera sees the same screen. Only brightness changes, not
the key's hue: the matte sees the unevenness a real key sees.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

#: texture cell on the wall and the floor (m)
CELL_M = 0.02
#: height of the hung cloth above the floor (m)
SCREEN_HEIGHT_M = 6.0


def _smooth_grid(rng: np.random.Generator, rows: int, cols: int, spacing_cells: float,
                 wrap_cols: bool) -> F32:
    """Zero-mean, unit-spread smooth random field (rows, cols): a coarse random grid
    interpolated bicubically (periodic across columns when ``wrap_cols``)."""
    gr = max(2, int(np.ceil(rows / spacing_cells)) + 2)
    gc = max(2, int(np.ceil(cols / spacing_cells)) + (0 if wrap_cols else 2))
    grid = rng.standard_normal((gr, gc)).astype(np.float32)
    if wrap_cols:
        grid = np.concatenate([grid[:, -2:], grid, grid[:, :3]], axis=1)
        full = cv2.resize(grid, ((gc + 5) * int(spacing_cells), gr * int(spacing_cells)),
                          interpolation=cv2.INTER_CUBIC)
        start = 2 * int(spacing_cells)
        field = full[:rows, start:start + gc * int(spacing_cells)]
        field = cv2.resize(field, (cols, rows), interpolation=cv2.INTER_LINEAR)
    else:
        full = cv2.resize(grid, (gc * int(spacing_cells), gr * int(spacing_cells)),
                          interpolation=cv2.INTER_CUBIC)
        field = full[:rows, :cols]
    return (field / max(float(field.std()), 1e-6)).astype(np.float32)


class BlueScreen:
    """Brightness of an uneven, wrinkled blue screen and floor, in surface coordinates.

    ``centre_xz_m``: the cylinder's axis (the box centre's x, z); ``floor_y_m``: the floor
    height; ``unevenness``: spread of the large-scale brightness (0.1 = about +-10 %);
    ``wrinkles``: strength of the folds (0.3 = folds change the brightness by about 15 %).
    """

    def __init__(self, seed: int, centre_xz_m: tuple[float, float], floor_y_m: float,
                 radius_m: float, unevenness: float, wrinkles: float) -> None:
        self.centre_xz_m = (float(centre_xz_m[0]), float(centre_xz_m[1]))
        self.floor_y_m = float(floor_y_m)
        self.radius_m = float(radius_m)
        rng = np.random.default_rng([seed, 0xB1E5C])
        self.wall = self._wall(rng, unevenness, wrinkles)
        self.floor = self._floor(rng, unevenness)

    @property
    def circumference_m(self) -> float:
        return 2.0 * np.pi * self.radius_m

    def _wall(self, rng: np.random.Generator, unevenness: float, wrinkles: float) -> F32:
        cols = int(np.ceil(self.circumference_m / CELL_M))
        rows = int(np.ceil(SCREEN_HEIGHT_M / CELL_M))
        low = 1.0 + unevenness * np.clip(_smooth_grid(rng, rows, cols, 40.0, True), -2.5, 2.5)
        folds = np.zeros((rows, cols), dtype=np.float32)
        y = (np.arange(rows, dtype=np.float32) + 0.5) * CELL_M          # height above floor
        n_hang = int(self.circumference_m / 0.3)
        n_bunch = int(self.circumference_m / 0.5)
        for k in range(n_hang + n_bunch):
            hanging = k < n_hang
            w = float(rng.uniform(0.03, 0.12))                       # fold half-width (m)
            amp = float(rng.uniform(0.3, 1.0)) * wrinkles
            c0 = float(rng.uniform(0.0, self.circumference_m))
            if hanging:      # from the top rail down, swaying a little, fading out
                length = float(rng.uniform(0.8, 4.5))
                env = np.clip((y - (SCREEN_HEIGHT_M - length)) / 0.6, 0.0, 1.0)
                centre = c0 + 0.04 * np.sin(y / 0.7 + rng.uniform(0, 6.3))
            else:            # bunched cloth at the floor: short diagonal folds
                length = float(rng.uniform(0.2, 1.0))
                env = np.clip(1.0 - y / length, 0.0, 1.0) ** 0.7
                centre = c0 + float(rng.uniform(-0.6, 0.6)) * y
            rows_on = np.nonzero(env > 0)[0]
            if not len(rows_on):
                continue
            reach = int(np.ceil((4.0 * w + 0.6 * length) / CELL_M))
            c_idx = int(c0 / CELL_M)
            cidx = np.arange(c_idx - reach, c_idx + reach + 1)
            x = cidx.astype(np.float32) * CELL_M
            u = (x[None, :] - centre[rows_on, None]) / w
            bump = np.exp(-u * u)
            # lit from the upper left: one flank brighter, the other and the valley darker
            shade = amp * (-0.8 * u * bump - 0.35 * bump) * env[rows_on, None]
            folds[np.ix_(rows_on, cidx % cols)] += shade.astype(np.float32)
        height = 1.0 - 0.07 * ((y - 1.4) / 2.0) ** 2                    # lights aim at 1.4 m
        cove = 1.0 - 0.12 * np.exp(-y / 0.25)
        wall = low * (1.0 + folds) * (height * cove)[:, None]
        wall = np.clip(wall, 0.45, 1.35).astype(np.float32)
        return np.concatenate([wall, wall[:, :2]], axis=1)          # wrap for interpolation

    def _floor(self, rng: np.random.Generator, unevenness: float) -> F32:
        n = int(np.ceil(2.0 * self.radius_m / CELL_M)) + 1
        low = 1.0 + 0.6 * unevenness * np.clip(_smooth_grid(rng, n, n, 50.0, False), -2.5, 2.5)
        scuffs = 0.5 * unevenness * np.clip(_smooth_grid(rng, n, n, 6.0, False), -2.5, 2.5)
        c = (np.arange(n, dtype=np.float32) * CELL_M) - self.radius_m
        r = np.sqrt(c[None, :] ** 2 + c[:, None] ** 2)
        cove = 1.0 - 0.15 * np.exp(-np.clip(self.radius_m - r, 0.0, None) / 0.3)
        return np.clip(low * (1.0 + scuffs) * cove, 0.45, 1.35).astype(np.float32)

    def wall_hit(self, eye_m: F64, dx: F32, dy: F32, dz: F32) -> tuple[F32, F32, F32]:
        """Where rays ``eye + t (dx, dy, dz)`` leave the cylinder: (t, arc m, height m)."""
        ox = np.float32(eye_m[0] - self.centre_xz_m[0])
        oz = np.float32(eye_m[2] - self.centre_xz_m[1])
        a = dx * dx + dz * dz
        b = ox * dx + oz * dz
        c = np.float32(ox * ox + oz * oz - self.radius_m ** 2)
        disc = np.maximum(b * b - a * c, 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (-b + np.sqrt(disc)) / a
        t = np.where(np.isfinite(t) & (t > 0), t, np.float32(1e6)).astype(np.float32)
        hx = ox + t * dx
        hz = oz + t * dz
        arc = (np.arctan2(hx, hz) % np.float32(2 * np.pi)) * np.float32(self.radius_m)
        height = np.float32(eye_m[1] - self.floor_y_m) + t * dy
        return t, arc.astype(np.float32), height.astype(np.float32)

    def wall_brightness(self, arc_m: F32, height_m: F32) -> F32:
        """Brightness factor of the wall at surface coordinates (any shape, float32)."""
        return lookup(self.wall, arc_m / np.float32(CELL_M) - 0.5,
                       height_m / np.float32(CELL_M) - 0.5)

    def floor_brightness(self, x_m: F32, z_m: F32) -> F32:
        """Brightness factor of the floor at world x, z (any shape, float32)."""
        off = np.float32(self.radius_m)
        return lookup(self.floor, (x_m - np.float32(self.centre_xz_m[0]) + off) / CELL_M,
                       (z_m - np.float32(self.centre_xz_m[1]) + off) / CELL_M)


def lookup(texture: F32, col: F32, row: F32) -> F32:
    """Bilinear samples of ``texture`` at fractional (col, row) of any shape.

    cv2.remap takes maps of under 32767 rows and columns, so long point lists are folded
    into rows of 1024 first.
    """
    shape = col.shape
    mx = np.asarray(col, dtype=np.float32).reshape(-1)
    my = np.asarray(row, dtype=np.float32).reshape(-1)
    n = mx.size
    if n == 0:
        return np.zeros(shape, dtype=np.float32)
    if len(shape) == 2 and max(shape) < 32767:
        mx2, my2 = mx.reshape(shape), my.reshape(shape)
    else:
        rows = -(-n // 1024)
        pad = rows * 1024 - n
        mx2 = np.pad(mx, (0, pad)).reshape(rows, 1024)
        my2 = np.pad(my, (0, pad)).reshape(rows, 1024)
    out = cv2.remap(texture, mx2, my2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1)[:n].reshape(shape)
