"""The synthetic ground-truth scene: a textured figure walking in a blue-screen studio.

``WalkerScene`` ray-casts the articulated figure of ``figure.py`` (analytic capsule and
ellipsoid hits, vectorised over the pixels of each part's projected bounding rectangle)
through any ``PinholeCamera`` - physical, rectified or virtual, any K - and returns exact
colour, camera depth, silhouette, part ids and world surface points. Shading is
Lambertian under fixed world lights (view-independent, so stereo ground truth is exact);
specular highlights and blue spill are optional view-dependent hard cases. Behind the
figure is a studio of blue backdrop and blue floor with mild shading and the figure's
shadow; mild sensor noise is added after the exact render and can be switched off.
Everything is deterministic from the seed, the time and the camera.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, fields, replace

import numpy as np
from numpy.typing import NDArray

from common.camera import PinholeCamera
from common.errors import ConfigError
from common.synthetic.figure import PART_NAMES, BodyPart, Material, WalkPath, capsule, ellipsoid
from common.synthetic.hardcases import RENDER_CASES, check_case
from common.synthetic.raycast import (
    capsule_normal,
    ellipsoid_normal,
    ray_capsule,
    ray_ellipsoid,
)
from common.synthetic.texture import SolidNoise, TextureStyle, albedo

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

# cloth colours (BGR, 0..1) the seed picks from; none is blue, so the key never eats them
_SHIRTS = ((0.16, 0.22, 0.78), (0.10, 0.50, 0.88), (0.22, 0.58, 0.25), (0.16, 0.72, 0.82),
           (0.25, 0.18, 0.52), (0.70, 0.74, 0.78))
_TROUSERS = ((0.12, 0.26, 0.38), (0.30, 0.42, 0.40), (0.20, 0.20, 0.22), (0.35, 0.55, 0.65))
_SKINS = ((0.55, 0.66, 0.86), (0.38, 0.50, 0.72), (0.25, 0.34, 0.50))
_SHOES = ((0.10, 0.12, 0.16), (0.30, 0.30, 0.32))
# grey_black_white_clothes: exact greys (R = G = B), so hue is undefined everywhere
_GREYS: dict[Material, float] = {"shirt": 0.93, "trousers": 0.06, "skin": 0.5, "shoes": 0.22}


@dataclass(frozen=True)
class SceneOptions:
    """Look of the synthetic studio and figure (defaults: the normal, benign case)."""

    backdrop_bgr: tuple[int, int, int] = (185, 80, 25)
    floor_bgr: tuple[int, int, int] = (172, 76, 26)
    noise_sigma: float = 1.5                   # grey levels, added after the exact render
    ambient: float = 0.32
    key_light_dir: tuple[float, float, float] = (0.45, 0.85, 0.35)   # towards the light
    key_light: float = 0.6
    fill_light_dir: tuple[float, float, float] = (-0.5, 0.35, -0.6)
    fill_light: float = 0.25
    shadow_strength: float = 0.35              # fraction of floor light the shadow removes
    specular: float = 0.0                      # Blinn-Phong strength (view-dependent)
    shininess: float = 40.0
    spill: float = 0.0                         # key-coloured rim light (view-dependent)
    texture_cell_m: float = 0.035              # fine-noise lattice (m): ~4-8 px at 720x576
    texture_octaves: int = 1                   # fine-noise octaves (cell, cell/2, ...)
    texture_contrast: float = 2.6              # fine-noise amplitude (albedo factor per unit)
    texture: TextureStyle = "natural"
    figure_height_m: float | None = None       # None: sized to the box
    limb_scale: float = 1.0                    # radius factor of arms, legs and neck

    def __post_init__(self) -> None:
        nonneg = ("noise_sigma", "ambient", "key_light", "fill_light", "specular", "spill")
        for name in nonneg:
            if not float(getattr(self, name)) >= 0.0:
                raise ConfigError(f"must be >= 0, got {getattr(self, name)!r}", key=name)
        if not 1 <= int(self.texture_octaves) <= 8:
            raise ConfigError(f"must be 1-8, got {self.texture_octaves!r}", key="texture_octaves")
        for name in ("shininess", "texture_cell_m", "limb_scale", "texture_contrast"):
            if not float(getattr(self, name)) > 0.0:
                raise ConfigError(f"must be > 0, got {getattr(self, name)!r}", key=name)
        if not 0.0 <= self.shadow_strength <= 1.0:
            raise ConfigError(f"must be in [0, 1], got {self.shadow_strength!r}",
                              key="shadow_strength")
        if self.figure_height_m is not None and not self.figure_height_m > 0:
            raise ConfigError(f"must be > 0 or None, got {self.figure_height_m!r}",
                              key="figure_height_m")
        if self.texture not in ("natural", "flat", "repetitive", "grey"):
            raise ConfigError(f"unknown texture '{self.texture}'", key="texture",
                              hint="natural, flat, repetitive or grey")
        for name in ("backdrop_bgr", "floor_bgr"):
            v = getattr(self, name)
            if len(v) != 3 or not all(0 <= int(c) <= 255 for c in v):
                raise ConfigError(f"must be three values 0..255 (B, G, R), got {v!r}", key=name)
        for name in ("key_light_dir", "fill_light_dir"):
            if len(getattr(self, name)) != 3 or not np.linalg.norm(getattr(self, name)) > 0:
                raise ConfigError("must be a non-zero 3-vector", key=name)


@dataclass(frozen=True)
class SynthView:
    """One exact render of the scene through one camera.

    colour: (H, W, 3) uint8 BGR; depth_m: (H, W) float32 camera z (m), +inf off the
    object; silhouette: (H, W) bool object pixels; part_id: (H, W) int16 index into
    ``PART_NAMES``, -1 off the object; points_m: (H, W, 3) float32 world surface point,
    NaN off the object.
    """

    colour: NDArray[np.uint8]
    depth_m: F32
    silhouette: NDArray[np.bool_]
    part_id: NDArray[np.int16]
    points_m: F32
    time_s: float
    hard_case: str | None


def _unit(v: tuple[float, float, float] | F64) -> F64:
    a = np.asarray(v, dtype=np.float64)
    return a / np.linalg.norm(a)


_CUBE = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)


def _image_rect(camera: PinholeCamera, pts_m: F64) -> tuple[int, int, int, int] | None:
    """(x0, x1, y0, y1) pixel range containing the projection of the convex hull of
    ``pts_m``; the whole image if a point is behind the camera, None if nothing is visible."""
    uv, z = camera.project(pts_m)
    if np.all(z <= 1e-6):
        return None
    if np.any(z <= 1e-6):
        return 0, camera.width, 0, camera.height
    x0 = max(0, int(np.floor(uv[:, 0].min())))
    x1 = min(camera.width, int(np.floor(uv[:, 0].max())) + 2)
    y0 = max(0, int(np.floor(uv[:, 1].min())))
    y1 = min(camera.height, int(np.floor(uv[:, 1].max())) + 2)
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, x1, y0, y1


def _rect_rays(M: F64, x0: int, x1: int, y0: int, y1: int) -> F64:
    """World ray directions (n, 3) for the pixel centres of a rectangle, row-major."""
    u, v = np.meshgrid(np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64))
    return u.reshape(-1, 1) * M[:, 0] + v.reshape(-1, 1) * M[:, 1] + M[:, 2]


def _intersect(part: BodyPart, o: F64, d: F64) -> F64:
    if part.kind == "capsule":
        return ray_capsule(o, d, part.a_m, part.b_m, part.radius_m)
    return ray_ellipsoid(o, d, part.centre_m, part.axes, part.radii_m)


def _normals(part: BodyPart, p: F64) -> F64:
    if part.kind == "capsule":
        return capsule_normal(p, part.a_m, part.b_m)
    return ellipsoid_normal(p, part.centre_m, part.axes, part.radii_m)


@dataclass(frozen=True)
class _Look:
    style: TextureStyle
    specular: float
    spill: float
    shadow_strength: float
    key_dir: F64


class WalkerScene:
    """A seeded figure walking and turning inside a bounding box, rendered on demand.

    ``box_centre_m`` / ``box_size_m`` (3,) in world metres, y up; the figure's feet stand
    on the box floor (y = centre - size / 2) and, in the normal case, every point of it
    stays inside the box.
    """

    def __init__(self, box_centre_m: NDArray[np.floating], box_size_m: NDArray[np.floating],
                 seed: int = 0, options: SceneOptions | None = None) -> None:
        centre = np.asarray(box_centre_m, dtype=np.float64).reshape(-1)
        size = np.asarray(box_size_m, dtype=np.float64).reshape(-1)
        if centre.shape != (3,) or not np.all(np.isfinite(centre)):
            raise ConfigError(f"must be 3 finite numbers (x, y, z), got {box_centre_m!r}",
                              key="box.centre_m")
        if size.shape != (3,) or not np.all(size > 0) or not np.all(np.isfinite(size)):
            raise ConfigError(f"must be 3 positive numbers (m), got {box_size_m!r}",
                              key="box.size_m")
        self.box_centre_m = centre
        self.box_size_m = size
        self.seed = int(seed)
        self.options = options if options is not None else SceneOptions()
        self.path = WalkPath.inside_box(centre, size, self.options.figure_height_m)
        self._noise = SolidNoise(self.seed)
        rng = np.random.default_rng([self.seed, 0xF1])
        self._palette: dict[Material, tuple[F64, F64]] = {}
        for material, choices in (("shirt", _SHIRTS), ("trousers", _TROUSERS),
                                  ("skin", _SKINS), ("shoes", _SHOES)):
            a = np.asarray(choices[int(rng.integers(len(choices)))], dtype=np.float64)
            # second cloth colour: darker for light cloth, lighter for dark cloth (contrast)
            lum = float(a @ [0.114, 0.587, 0.299])
            b = a * 0.8 if material == "skin" else (
                a * 0.45 + 0.08 if lum > 0.35 else a + (1.0 - a) * 0.3)
            self._palette[material] = (a, b)
        self._part_offsets = rng.uniform(-40.0, 40.0, size=(len(PART_NAMES), 3))

    @property
    def floor_y_m(self) -> float:
        return float(self.box_centre_m[1] - 0.5 * self.box_size_m[1])

    @property
    def figure_height_m(self) -> float:
        return self.path.height_m

    # -- geometry ---------------------------------------------------------------------

    def parts(self, time_s: float, hard_case: str | None = None,
              anchor_camera: PinholeCamera | None = None) -> tuple[BodyPart, ...]:
        """The posed primitives at ``time_s`` (world coordinates) for a render-level case.

        touching_border, all_foreground and one_pixel_silhouette are placed relative to
        ``anchor_camera`` (required for them): pass the same anchor (e.g. a pair's left
        camera) when rendering both cameras of a pair, or the ground truth of the pair
        would not be one consistent scene.
        """
        check_case(hard_case, RENDER_CASES, "WalkerScene.parts()")
        if hard_case == "empty":
            return ()
        limb = self.options.limb_scale * (0.25 if hard_case == "thin_limbs" else 1.0)
        parts = self.path.posed(time_s, limb)
        if hard_case not in ("touching_border", "all_foreground", "one_pixel_silhouette"):
            return tuple(parts)
        if anchor_camera is None:
            raise ConfigError(f"hard case '{hard_case}' is placed relative to a camera",
                              key="anchor_camera", hint="pass anchor_camera=<the pair's left "
                              "camera> for both cameras of a pair")
        if hard_case == "touching_border":
            return tuple(self._across_left_border(parts, anchor_camera))
        if hard_case == "all_foreground":
            return (self._frame_filling_ball(parts, anchor_camera),)
        return (self._one_pixel_rod(time_s, anchor_camera),)

    def _across_left_border(self, parts: list[BodyPart],
                            cam: PinholeCamera) -> list[BodyPart]:
        """The figure moved sideways (on the floor) so the left image border halves it."""
        pts = np.concatenate([c + r * _CUBE for c, r in (p.bounding_sphere() for p in parts)])
        uv, z = cam.project(pts)
        root = np.mean(pts, axis=0)
        z_root = float(cam.to_camera(root)[2])
        if z_root <= 0:
            return parts
        u_c = 0.5 * (uv[:, 0].min() + uv[:, 0].max())
        right = cam.R[0].copy()
        right[1] = 0.0
        if np.linalg.norm(right) < 1e-6:
            right = cam.R[0].copy()
        right /= np.linalg.norm(right)
        gain = cam.K[0, 0] * float(cam.R[0] @ right) / z_root   # px per metre along `right`
        shift = -(u_c - 0.0) / gain * right
        return [p.transformed(np.eye(3), 1.0, shift) for p in parts]

    def _frame_filling_ball(self, parts: list[BodyPart], cam: PinholeCamera) -> BodyPart:
        """A textured ball on the camera's optical axis whose outline misses every corner.

        The whole figure scaled up would put limbs through the camera, so the torso's
        material is kept on a sphere; 10 degrees of margin cover the other camera of a pair.
        """
        torso = next(p for p in parts if p.name == "torso")
        dist = float(np.linalg.norm(torso.centre_m - cam.center_m))
        kinv = np.linalg.inv(cam.K)
        corners = np.array([[0, 0, 1], [cam.width - 1, 0, 1], [0, cam.height - 1, 1],
                            [cam.width - 1, cam.height - 1, 1]], dtype=np.float64) @ kinv.T
        axis_cam = np.array([0.0, 0.0, 1.0])
        cosines = corners @ axis_cam / np.linalg.norm(corners, axis=1)
        half_angle = float(np.arccos(np.clip(cosines.min(), -1, 1))) + np.radians(10.0)
        radius = dist * np.sin(min(half_angle, np.radians(80.0)))
        centre = cam.center_m + dist * cam.R[2]
        ball = ellipsoid("torso", "shirt", centre, torso.axes, (radius, radius, radius))
        return ball

    def _one_pixel_rod(self, time_s: float, cam: PinholeCamera) -> BodyPart:
        """A vertical rod on the walk path about 1.2 px wide in the anchor camera."""
        pos, _ = self.path.placement(time_s)
        top = pos + np.array([0.0, 0.9 * self.path.height_m, 0.0])
        z = float(cam.to_camera(0.5 * (pos + top))[2])
        radius = 0.6 * max(z, 1e-3) / cam.focal_px
        return capsule("torso", "shirt", pos + [0.0, radius, 0.0], top, radius)

    def _look(self, hard_case: str | None) -> _Look:
        o = self.options
        style: TextureStyle = {"textureless": "flat", "repetitive": "repetitive",
                               "grey_black_white_clothes": "grey"}.get(hard_case or "",
                                                                       o.texture)  # type: ignore[assignment]
        key_dir = _unit(o.key_light_dir)
        shadow = o.shadow_strength
        if hard_case == "shadows":
            key_dir = _unit((0.8, 0.45, 0.4))   # low sun: long shadows
            shadow = max(shadow, 0.65)
        return _Look(style=style,
                     specular=max(o.specular, 0.7) if hard_case == "specular" else o.specular,
                     spill=max(o.spill, 0.5) if hard_case == "blue_spill" else o.spill,
                     shadow_strength=shadow, key_dir=key_dir)

    # -- rendering --------------------------------------------------------------------

    def render(self, camera: PinholeCamera, time_s: float, *, hard_case: str | None = None,
               noise: bool = True, anchor_camera: PinholeCamera | None = None) -> SynthView:
        """Render the scene at ``time_s`` through ``camera`` (its distortion is ignored).

        ``hard_case``: None or a name of ``RENDER_CASES``; the camera-relative cases use
        ``anchor_camera`` (default: ``camera`` itself). ``noise``: add the options' sensor
        noise (seeded by scene seed, time and camera) after the exact render.
        """
        check_case(hard_case, RENDER_CASES, "WalkerScene.render()")
        anchor = anchor_camera if anchor_camera is not None else camera
        parts = self.parts(time_s, hard_case, anchor)
        look = self._look(hard_case)
        h, w = camera.height, camera.width
        kinv = np.linalg.inv(camera.K)
        M = camera.R.T @ kinv                # world ray direction = M @ (u, v, 1)
        eye = camera.center_m

        t_best = np.full((h, w), np.inf)
        idx = np.full((h, w), -1, dtype=np.int16)
        for k, part in enumerate(parts):
            c, r = part.bounding_sphere()
            rect = _image_rect(camera, c + r * _CUBE)
            if rect is None:
                continue
            x0, x1, y0, y1 = rect
            t = _intersect(part, eye, _rect_rays(M, x0, x1, y0, y1)).reshape(y1 - y0, x1 - x0)
            sub_t = t_best[y0:y1, x0:x1]
            closer = t < sub_t
            sub_t[closer] = t[closer]
            idx[y0:y1, x0:x1][closer] = k

        silhouette = idx >= 0
        ys, xs = np.nonzero(silhouette)
        pix = np.stack([xs, ys, np.ones_like(xs)], axis=1).astype(np.float64)
        d = pix @ M.T
        t_hit = t_best[ys, xs]
        pts = eye + t_hit[:, None] * d
        depth = np.full((h, w), np.inf, dtype=np.float32)
        depth[ys, xs] = t_hit * (pix @ kinv[2])
        points = np.full((h, w, 3), np.nan, dtype=np.float32)
        points[ys, xs] = pts
        part_id = np.full((h, w), -1, dtype=np.int16)

        colour = self._background(camera, M, eye, parts, look)
        if len(ys):
            view = -d / np.linalg.norm(d, axis=1, keepdims=True)
            rgb = np.empty((len(ys), 3), dtype=np.float32)
            which = idx[ys, xs]
            for k, part in enumerate(parts):
                sel = np.nonzero(which == k)[0]
                if not len(sel):
                    continue
                part_id[ys[sel], xs[sel]] = part.part_id
                rgb[sel] = self._shade(part, pts[sel], view[sel], look)
            colour[ys, xs] = rgb * 255.0
        if noise and self.options.noise_sigma > 0:
            rng = self._noise_rng(camera, time_s, hard_case)
            colour += np.float32(self.options.noise_sigma) * rng.standard_normal(
                colour.shape, dtype=np.float32)
        out = np.clip(np.rint(colour), 0, 255).astype(np.uint8)
        return SynthView(colour=out, depth_m=depth, silhouette=silhouette, part_id=part_id,
                         points_m=points, time_s=float(time_s), hard_case=hard_case)

    def _shade(self, part: BodyPart, p: F64, view: F64, look: _Look) -> F32:
        o = self.options
        n = _normals(part, p)
        local = (p - part.origin_m) @ part.frame / part.texture_scale
        local = local + self._part_offsets[part.part_id]
        if look.style == "grey":
            g = _GREYS[part.material]
            ca = cb = np.array([g, g, g])
        else:
            ca, cb = self._palette[part.material]
        alb = albedo(self._noise, local, ca, cb, look.style, o.texture_cell_m,
                     o.texture_octaves, o.texture_contrast)
        light = (o.ambient + o.key_light * np.clip(n @ look.key_dir, 0.0, None)
                 + o.fill_light * np.clip(n @ _unit(o.fill_light_dir), 0.0, None))
        rgb = alb * light.astype(np.float32)[:, None]
        if look.specular > 0:
            half = look.key_dir + view
            half /= np.linalg.norm(half, axis=1, keepdims=True)
            spec = look.specular * np.clip(np.einsum("ij,ij->i", n, half), 0, None) ** o.shininess
            rgb += spec.astype(np.float32)[:, None]
        if look.spill > 0:
            rim = (1.0 - np.abs(np.einsum("ij,ij->i", n, view))) ** 2
            key = np.asarray(o.backdrop_bgr, dtype=np.float32) / 255.0
            rgb = rgb * (1 - look.spill * rim.astype(np.float32))[:, None] \
                + (look.spill * rim).astype(np.float32)[:, None] * key
        return np.clip(rgb, 0.0, 1.0)

    def _background(self, camera: PinholeCamera, M: F64, eye: F64,
                    parts: tuple[BodyPart, ...], look: _Look) -> F32:
        """Studio colour (H, W, 3) float32 0..255: backdrop above the horizon, floor below."""
        o = self.options
        h, w = camera.height, camera.width
        # ray components as (H, 1) + (1, W) sums: no (H, W, 3) temporaries
        u = np.arange(w, dtype=np.float32)[None, :]
        v = np.arange(h, dtype=np.float32)[:, None]
        m = M.astype(np.float32)
        dx, dy, dz = (m[i, 0] * u + m[i, 1] * v + m[i, 2] for i in range(3))
        norm = np.sqrt(dx * dx + dy * dy + dz * dz)
        backdrop = np.asarray(o.backdrop_bgr, dtype=np.float32)
        colour = backdrop * (0.94 + 0.1 * dy / norm)[..., None]
        with np.errstate(divide="ignore", invalid="ignore"):
            t_f = np.float32(self.floor_y_m - eye[1]) / dy
        on_floor = np.isfinite(t_f) & (t_f > 0)
        fy, fx = np.nonzero(on_floor)
        if not len(fy):
            return colour
        t_sel = t_f[fy, fx]
        px = eye[0] + t_sel * dx[fy, fx] - self.box_centre_m[0]
        pz = eye[2] + t_sel * dz[fy, fx] - self.box_centre_m[2]
        span = float(np.linalg.norm(self.box_size_m[[0, 2]]))
        r = np.sqrt(px * px + pz * pz)
        shade = (0.97 - 0.12 * np.clip(r / (3.0 * span), 0.0, 1.0)).astype(np.float32)
        if parts and look.shadow_strength > 0:
            f_xz = np.stack([px + self.box_centre_m[0], pz + self.box_centre_m[2]], axis=1)
            shadowed = self._shadowed(f_xz.astype(np.float64), parts, look.key_dir)
            shade[shadowed] *= np.float32(1.0 - look.shadow_strength)
        colour[fy, fx] = np.asarray(o.floor_bgr, dtype=np.float32) * shade[:, None]
        return colour

    def _shadowed(self, f_xz: F64, parts: tuple[BodyPart, ...], light: F64) -> NDArray[np.intp]:
        """Indices of the floor points (x, z) whose ray to the key light hits a part."""
        if light[1] <= 1e-3:
            return np.zeros(0, dtype=np.intp)
        floor_y = self.floor_y_m
        # each part's shadow lies in a disc around its bounding sphere's shadowed centre
        discs = []
        for part in parts:
            c, r = part.bounding_sphere()
            c_floor = c - (c[1] - floor_y) / light[1] * light
            discs.append((c_floor[[0, 2]], r / light[1]))
        lo = np.min([c - r for c, r in discs], axis=0)
        hi = np.max([c + r for c, r in discs], axis=0)
        cand = np.nonzero((f_xz[:, 0] >= lo[0]) & (f_xz[:, 0] <= hi[0])
                          & (f_xz[:, 1] >= lo[1]) & (f_xz[:, 1] <= hi[1]))[0]
        if not len(cand):
            return cand
        sub = f_xz[cand]
        hit = np.zeros(len(cand), dtype=bool)
        for part, (c_xz, reach) in zip(parts, discs, strict=True):
            near = np.nonzero(~hit & (((sub - c_xz) ** 2).sum(axis=1) <= reach * reach))[0]
            if not len(near):
                continue
            origins = np.column_stack([sub[near, 0], np.full(len(near), floor_y),
                                       sub[near, 1]])
            hit[near[np.isfinite(_intersect(part, origins, light))]] = True
        return cand[hit]

    def _noise_rng(self, camera: PinholeCamera, time_s: float,
                   hard_case: str | None) -> np.random.Generator:
        cam_key = zlib.crc32(np.concatenate([camera.K.ravel(), camera.R.ravel(),
                                             camera.t.ravel()]).astype(np.float64).tobytes())
        case_key = zlib.crc32((hard_case or "").encode())
        return np.random.default_rng([self.seed, int(round(time_s * 1e6)) & 0xFFFFFFFF,
                                      cam_key, case_key, camera.width, camera.height])


def options_replace(options: SceneOptions, **changes: object) -> SceneOptions:
    """``dataclasses.replace`` that names an unknown option instead of a TypeError."""
    known = {f.name for f in fields(SceneOptions)}
    for key in changes:
        if key not in known:
            raise ConfigError(f"unknown scene option '{key}'", key=key,
                              hint="one of " + ", ".join(sorted(known)))
    return replace(options, **changes)  # type: ignore[arg-type]
