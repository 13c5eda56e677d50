"""Layered stereo pairs textured with real photographs, with exact disparity ground truth.

The stereo bench's "general rectified pair" (``realtex_<photo>`` datasets): a scene of
planar layers — a slanted background plane and 2-4 foreground shapes (ellipses, rotated
rectangles, convex polygons) at other disparities, one of them a plain shaded cloth with
almost no texture — seen by two rectified cameras, no silhouette, full disparity range.
Textures are photographs shipped inside scikit-image's wheel (``skimage.data``, no
download; its stereo pair is left out, and so is anything that is not a photograph).

Why it is exact: every layer is a plane d(u, v) = a + b*u + c*v in left-image coordinates
(x_right = x_left - d) carrying a texture function T(u, v) defined in those same
coordinates: the cubic-convolution interpolant (Keys, a = -0.5) along rows of a texel grid.
The left view samples T at integer u; the right view at the exact preimage
u = (x_r + a + c*y) / (1 - b) of each right pixel. Both views point-sample the same scene
at pixel centres, nearer layer (larger disparity) first, so the disparity of every left
pixel and whether its partner is visible in the right image are known analytically.
Camera effects come after the exact render and are switchable (``ideal=True`` drops them):
sensor noise, gain and white-balance mismatch of the right camera, JPEG compression.

Tuning and evaluation use disjoint photographs and seeds (``TUNE_PHOTOS`` / ``EVAL_PHOTOS``,
``TUNE_SEEDS`` / ``EVAL_SEEDS``): presets are chosen on ``realtex_pairs("tune")`` and the
bench reports ``realtex_pairs("eval")``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from common.errors import ConfigError

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: photographs of each split (skimage.data function names); the first four of each are the
#: backgrounds that name the pairs, all of them texture the foreground layers of their split.
#: Left out: stereo_motorcycle (a public stereo benchmark pair), ``cat`` (the same file as
#: ``chelsea``), drawings / synthetic images (logo, horse, chessboard, colorwheel, phantom),
#: and anything fetched over the network.
TUNE_PHOTOS: tuple[str, ...] = ("astronaut", "camera", "grass", "brick", "coins", "moon",
                                "page")
EVAL_PHOTOS: tuple[str, ...] = ("chelsea", "coffee", "rocket", "gravel",
                                "immunohistochemistry", "text", "clock", "hubble_deep_field")
TUNE_SEEDS: tuple[int, ...] = (101, 102, 103, 104)
EVAL_SEEDS: tuple[int, ...] = (901, 902, 903, 904)
SPLITS = ("tune", "eval")
#: reference size: disparities scale with width / REFERENCE_WIDTH_PX
REFERENCE_WIDTH_PX = 720


@dataclass(frozen=True)
class RealtexPair:
    """One rectified pair with exact ground truth, in left-image coordinates.

    ``left`` / ``right``: (H, W, 3) BGR uint8. ``disparity_gt``: (H, W) float32 px,
    x_right = x_left - d, finite everywhere (the background fills the view). ``occluded``:
    (H, W) bool, left pixels whose partner is not visible in the right image (hidden by a
    nearer layer, or outside it). ``min_disparity`` / ``max_disparity``: the scene's full
    range (floor / ceil of the truth), inclusive. ``layer_left`` / ``layer_right``: (H, W)
    int8, which layer each view sees (0 = background); ``planes[k]`` = (a, b, c) of layer k,
    d = a + b*u + c*v with (u, v) left coordinates; ``photos[k]`` its texture (a photograph
    name, or ``"cloth"`` for the plain shaded fabric).
    """

    name: str
    photo: str
    seed: int
    left: NDArray[np.uint8]
    right: NDArray[np.uint8]
    disparity_gt: F32
    occluded: BoolArray
    min_disparity: int
    max_disparity: int
    layer_left: NDArray[np.int8]
    layer_right: NDArray[np.int8]
    planes: tuple[tuple[float, float, float], ...]
    photos: tuple[str, ...]

    @property
    def valid(self) -> BoolArray:
        """Pixels with a partner in the right view: finite truth and not occluded."""
        return np.isfinite(self.disparity_gt) & ~self.occluded


# ---------------------------------------------------------------------------- photographs
def _photo_names(split: str) -> tuple[str, ...]:
    if split not in SPLITS:
        raise ConfigError(f"unknown realtex split {split!r}", key="split",
                          hint="use 'tune' (for choosing presets) or 'eval' (for the bench)")
    return TUNE_PHOTOS if split == "tune" else EVAL_PHOTOS


@lru_cache(maxsize=16)
def load_photo(name: str) -> F32:
    """A bundled scikit-image photograph as float32 BGR (H, W, 3), 0-255 (grey ones tripled).

    Only names of TUNE_PHOTOS / EVAL_PHOTOS are accepted: they are the files inside the
    wheel, so loading never goes to the network.
    """
    if name not in TUNE_PHOTOS + EVAL_PHOTOS:
        raise ConfigError(f"{name!r} is not a realtex photograph", key="photo",
                          hint=f"choose one of {', '.join(TUNE_PHOTOS + EVAL_PHOTOS)}")
    import skimage.data

    img = np.asarray(getattr(skimage.data, name)())
    if img.ndim == 2:
        img = np.stack([img] * 3, axis=-1)
    img = img[..., :3][..., ::-1]            # RGB -> BGR
    out = np.ascontiguousarray(img, dtype=np.float32)
    out.setflags(write=False)
    return out


# ---------------------------------------------------------------------------- geometry
@dataclass(frozen=True)
class _Shape:
    """A closed planar region in left-image coordinates: 'all', 'ellipse', 'rect', 'poly'."""

    kind: str
    cx: float = 0.0
    cy: float = 0.0
    rx: float = 0.0
    ry: float = 0.0
    angle: float = 0.0
    verts: tuple[tuple[float, float], ...] = ()

    def contains(self, u: F64, v: F64) -> BoolArray:
        if self.kind == "all":
            return np.ones(np.broadcast(u, v).shape, bool)
        if self.kind == "poly":
            inside = np.ones(np.broadcast(u, v).shape, bool)
            n = len(self.verts)
            for i in range(n):          # counter-clockwise convex polygon: left of every edge
                (x0, y0), (x1, y1) = self.verts[i], self.verts[(i + 1) % n]
                inside &= (x1 - x0) * (v - y0) - (y1 - y0) * (u - x0) >= 0.0
            return inside
        ca, sa = math.cos(self.angle), math.sin(self.angle)
        du, dv = u - self.cx, v - self.cy
        p = (ca * du + sa * dv) / self.rx
        q = (-sa * du + ca * dv) / self.ry
        if self.kind == "ellipse":
            return p * p + q * q <= 1.0
        return (np.abs(p) <= 1.0) & (np.abs(q) <= 1.0)


@dataclass(frozen=True)
class _Layer:
    shape: _Shape
    a: float
    b: float
    c: float
    texture: F32          # (H, W + 2 * margin, 3) texel grid; column j is u = j - margin
    margin: int
    photo: str

    def disparity(self, u: F64, v: F64) -> F64:
        return self.a + self.b * u + self.c * v

    def left_u(self, x_r: F64, v: F64) -> F64:
        """The left coordinate u this plane shows at right pixel x_r of row v."""
        return (x_r + self.a + self.c * v) / (1.0 - self.b)


def _sample_rows(tex: F32, col: F64, rows: NDArray[np.intp]) -> F64:
    """Keys cubic convolution (a = -0.5) along rows: tex[rows, col] at fractional col,
    (N,) -> (N, C). At integer col it returns the texel itself, exactly."""
    i = np.floor(col)
    t = (col - i)[:, None]
    i = i.astype(np.intp)
    w_m1 = ((-0.5 * t + 1.0) * t - 0.5) * t
    w_0 = (1.5 * t - 2.5) * t * t + 1.0
    w_1 = ((-1.5 * t + 2.0) * t + 0.5) * t
    w_2 = (0.5 * t - 0.5) * t * t
    last = tex.shape[1] - 1
    out = np.zeros((col.size, tex.shape[2]), np.float64)
    for k, w in ((-1, w_m1), (0, w_0), (1, w_1), (2, w_2)):
        out += w * tex[rows, np.clip(i + k, 0, last)]
    return out


def _render(layers: list[_Layer], w: int, h: int, view: str
            ) -> tuple[F64, NDArray[np.int8], F64]:
    """Color (H, W, 3) float64, layer id and disparity of what ``view`` sees at each pixel
    centre (z-buffer on disparity: a nearer plane has the larger disparity)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    best = np.full((h, w), -np.inf)
    lid = np.full((h, w), -1, np.int8)
    us = []
    for k, layer in enumerate(layers):
        u = xx if view == "left" else layer.left_u(xx, yy)
        d = layer.disparity(u, yy)
        win = layer.shape.contains(u, yy) & (d > best)
        best[win] = d[win]
        lid[win] = k
        us.append(u)
    color = np.zeros((h, w, 3), np.float64)
    for k, layer in enumerate(layers):
        sel = lid == k
        if sel.any():
            ys = np.nonzero(sel)[0].astype(np.intp)
            color[sel] = _sample_rows(layer.texture, us[k][sel] + layer.margin, ys)
    return color, lid, best


def _occluded(layers: list[_Layer], lid: NDArray[np.int8], disp: F64, w: int) -> BoolArray:
    """Left pixels whose partner x - d is outside the right image or behind a nearer layer."""
    h = lid.shape[0]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    x_r = xx - disp
    occ = (x_r < 0.0) | (x_r > w - 1.0)
    for k, layer in enumerate(layers):
        u = layer.left_u(x_r, yy)
        nearer = layer.shape.contains(u, yy) & (layer.disparity(u, yy) > disp + 1e-6)
        occ |= nearer & (lid != k)
    return occ


# ---------------------------------------------------------------------------- textures
def _photo_texture(photo: F32, h: int, wc: int, rng: np.random.Generator, *,
                   scale: float, centre: tuple[float, float]) -> F32:
    """``photo`` resized by ``scale``, its centre placed at canvas point ``centre`` (x, y)
    and mirror-tiled to cover (h, wc); maybe mirrored, tinted if grey."""
    ph, pw = photo.shape[:2]
    nw, nh = max(8, int(round(pw * scale))), max(8, int(round(ph * scale)))
    interp = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_CUBIC
    img = cv2.resize(photo, (nw, nh), interpolation=interp)
    if rng.random() < 0.5:
        img = img[:, ::-1]
    # mirror tiling is continuous: pad by whole photo copies, then cut the canvas window
    reps_x, reps_y = wc // nw + 2, h // nh + 2
    big = cv2.copyMakeBorder(np.ascontiguousarray(img), reps_y * nh, reps_y * nh,
                             reps_x * nw, reps_x * nw, cv2.BORDER_REFLECT)
    x0 = int(round(reps_x * nw + nw / 2 - centre[0]))
    y0 = int(round(reps_y * nh + nh / 2 - centre[1]))
    tex = big[y0:y0 + h, x0:x0 + wc]
    if np.allclose(photo[..., 0], photo[..., 1]):
        tex = tex * rng.uniform(0.8, 1.1, size=3).astype(np.float32)
    return np.ascontiguousarray(np.clip(tex, 0, 255), dtype=np.float32)


def _cloth_texture(h: int, wc: int, margin: int, rng: np.random.Generator) -> F32:
    """Plain fabric: one color, smooth shading with a few soft folds, a faint weave."""
    base = np.array(rng.choice([(150, 60, 40), (60, 140, 170), (90, 90, 160), (170, 170, 170),
                                (50, 110, 70), (40, 40, 120)]), np.float32)
    base *= rng.uniform(0.85, 1.15)
    yy, xx = np.mgrid[0:h, 0:wc].astype(np.float32)
    xx -= margin
    shade = np.ones((h, wc), np.float32)
    for _ in range(int(rng.integers(2, 4))):
        ang = rng.uniform(0, math.pi)
        pos = xx * math.cos(ang) + yy * math.sin(ang)
        lam = rng.uniform(0.15, 0.4) * h
        shade += rng.uniform(0.04, 0.10) * np.sin(2 * math.pi * pos / lam + rng.uniform(0, 6.3))
    for _ in range(int(rng.integers(2, 5))):         # folds: soft dark ridges
        ang = rng.uniform(0, math.pi)
        pos = xx * math.cos(ang) + yy * math.sin(ang)
        p0 = rng.uniform(pos.min(), pos.max())
        shade -= rng.uniform(0.08, 0.2) * np.exp(-((pos - p0) / rng.uniform(4, 14)) ** 2)
    weave = cv2.GaussianBlur(rng.standard_normal((h, wc)).astype(np.float32), (0, 0), 0.8)
    weave *= 1.2 / max(float(weave.std()), 1e-6)
    tex = base[None, None, :] * shade[..., None] + weave[..., None]
    return np.ascontiguousarray(np.clip(tex, 0, 255), dtype=np.float32)


# ---------------------------------------------------------------------------- scenes
def _random_shape(rng: np.random.Generator, w: int, h: int, x_lo: float) -> _Shape:
    size = rng.uniform(0.12, 0.22) * w
    cx = rng.uniform(max(x_lo, 0.15 * w), 0.85 * w)
    cy = rng.uniform(0.2 * h, 0.8 * h)
    kind = str(rng.choice(["ellipse", "rect", "poly"]))
    if kind == "poly":
        n = int(rng.integers(5, 8))
        angs = (np.linspace(0, 2 * math.pi, n, endpoint=False)
                + rng.uniform(-0.2, 0.2, n) * (2 * math.pi / n) + rng.uniform(0, math.pi))
        rad = size * rng.uniform(0.85, 1.1, n)
        verts = tuple((float(cx + r * math.cos(t)), float(cy + r * math.sin(t)))
                      for r, t in zip(rad, angs, strict=True))
        return _Shape("poly", verts=verts)
    return _Shape(kind, cx=cx, cy=cy, rx=size * rng.uniform(0.7, 1.3),
                  ry=size * rng.uniform(0.6, 1.2), angle=rng.uniform(0, math.pi))


def _scene(photo: str, pool: tuple[str, ...], seed: int, w: int, h: int
           ) -> list[_Layer]:
    rng = np.random.default_rng(seed)
    k = w / REFERENCE_WIDTH_PX                  # disparities scale with the image width
    margin = int(math.ceil(72 * k)) + 8         # texels beyond both sides for the right view
    wc = w + 2 * margin
    # background: a slanted plane (2..14 px at 720 wide)
    d_bg = rng.uniform(5.0, 9.0) * k
    b_bg = rng.uniform(-4.0, 4.0) * k / w
    c_bg = rng.uniform(-2.5, 2.5) * k / h
    a_bg = d_bg - b_bg * w / 2 - c_bg * h / 2
    bg = load_photo(photo)
    cover = max(h / bg.shape[0], wc / bg.shape[1]) * rng.uniform(1.0, 1.3)
    layers = [_Layer(_Shape("all"), a_bg, b_bg, c_bg,
                     _photo_texture(bg, h, wc, rng, scale=cover,
                                    centre=(wc / 2 + rng.uniform(-0.1, 0.1) * w, h / 2)),
                     margin, photo)]
    others = [p for p in pool if p != photo]
    n_fg = int(rng.integers(2, 5))
    # foreground disparities 18..62 px at 720 wide, apart enough that the planes never cross
    levels = np.sort(rng.choice(np.arange(18.0, 63.0, 8.0), size=n_fg, replace=False))
    levels = levels + rng.uniform(-1.5, 1.5, size=levels.size)
    cloth_at = int(rng.integers(0, n_fg))          # one foreground shape is plain cloth
    for i, lv in enumerate(levels):
        d_c = float(lv) * k
        slanted = rng.random() < 0.6
        b = rng.uniform(-0.012, 0.012) if slanted else 0.0
        c = rng.uniform(-0.01, 0.01) * k if slanted else 0.0
        shape = _random_shape(rng, w, h, x_lo=d_c)
        cx, cy = _centre(shape)
        a = d_c - b * cx - c * cy
        if i == cloth_at:
            name = "cloth"
            tex = _cloth_texture(h, wc, margin, rng)
        else:
            name = str(rng.choice(others))
            fg = load_photo(name)
            tex = _photo_texture(fg, h, wc, rng, scale=rng.uniform(0.5, 1.0) * k,
                                 centre=(cx + margin, cy))
        layers.append(_Layer(shape, a, b, c, tex, margin, name))
    # z-buffer order does not matter for the result; back to front keeps it readable
    return [layers[0]] + sorted(layers[1:], key=lambda la: la.disparity(*_centre(la.shape)))


def _centre(shape: _Shape) -> tuple[float, float]:
    if shape.kind == "poly":
        arr = np.asarray(shape.verts)
        return float(arr[:, 0].mean()), float(arr[:, 1].mean())
    return shape.cx, shape.cy


def _camera(img: F64, rng: np.random.Generator, *, gain: F64, offset: float,
            noise_sigma: float, jpeg_quality: int) -> NDArray[np.uint8]:
    """Gain / white balance, sensor noise, 8-bit quantisation and JPEG compression."""
    out = img * gain[None, None, :] + offset
    out = out + rng.normal(0.0, noise_sigma, size=out.shape)
    u8 = np.clip(np.rint(out), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", u8, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:  # pragma: no cover - OpenCV always encodes a uint8 BGR image
        raise RuntimeError("JPEG encoding failed")
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def realtex_pair(photo: str, seed: int, size: tuple[int, int] = (720, 576), *,
                 split: str | None = None, ideal: bool = False) -> RealtexPair:
    """The layered pair whose background is ``photo``; foreground photographs come from the
    photo's own split. ``size`` = (W, H); ``ideal`` leaves out noise, gain mismatch and JPEG
    (then left(x) equals the right view at x - d on every non-occluded pixel)."""
    w, h = int(size[0]), int(size[1])
    if w < 32 or h < 32:
        raise ConfigError(f"realtex size {w}x{h} is too small", key="size",
                          hint="use at least 32x32 pixels")
    if split is None:
        split = "tune" if photo in TUNE_PHOTOS else "eval"
    pool = _photo_names(split)
    if photo not in pool:
        raise ConfigError(f"{photo!r} is not a photograph of the {split!r} split", key="photo",
                          hint=f"choose one of {', '.join(pool)}")
    layers = _scene(photo, pool, seed, w, h)
    left_f, lid_l, disp = _render(layers, w, h, "left")
    right_f, lid_r, _ = _render(layers, w, h, "right")
    occ = _occluded(layers, lid_l, disp, w)
    rng = np.random.default_rng([seed, 7])
    if ideal:
        left = np.clip(np.rint(left_f), 0, 255).astype(np.uint8)
        right = np.clip(np.rint(right_f), 0, 255).astype(np.uint8)
    else:
        quality = int(rng.integers(80, 93))
        sigma = float(rng.uniform(1.5, 3.0))
        left = _camera(left_f, rng, gain=np.ones(3), offset=0.0, noise_sigma=sigma,
                       jpeg_quality=quality)
        gain = rng.uniform(0.88, 1.12) * rng.uniform(0.96, 1.04, size=3)
        right = _camera(right_f, rng, gain=gain, offset=float(rng.uniform(-6, 6)),
                        noise_sigma=sigma, jpeg_quality=quality)
    gt = disp.astype(np.float32)
    return RealtexPair(name=f"realtex_{photo}", photo=photo, seed=seed, left=left, right=right,
                       disparity_gt=gt, occluded=occ,
                       min_disparity=int(math.floor(float(gt.min()))),
                       max_disparity=int(math.ceil(float(gt.max()))),
                       layer_left=lid_l, layer_right=lid_r,
                       planes=tuple((la.a, la.b, la.c) for la in layers),
                       photos=tuple(la.photo for la in layers))


def realtex_pairs(split: str = "eval", size: tuple[int, int] = (720, 576), *,
                  n: int | None = None, ideal: bool = False) -> list[RealtexPair]:
    """The pairs of a split: one per background photograph (``realtex_<photo>``), each with
    its split's seed; ``n`` keeps the first n."""
    photos = _photo_names(split)
    seeds = TUNE_SEEDS if split == "tune" else EVAL_SEEDS
    count = len(seeds) if n is None else max(0, min(int(n), len(seeds)))
    return [realtex_pair(photos[i], seeds[i], size, split=split, ideal=ideal)
            for i in range(count)]
