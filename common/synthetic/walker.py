"""The synthetic ground-truth scene: a textured figure walking in a blue-screen studio.

``WalkerScene`` ray-casts the articulated figure of ``figure.py`` (analytic capsule and
ellipsoid hits, vectorised over the pixels of each part's projected bounding rectangle)
through any ``PinholeCamera`` - physical, rectified or virtual, any K - and returns exact
color, camera depth, silhouette, part ids and world surface points. Shading is
Lambertian (optionally wrapped, for soft light) under fixed world lights, so stereo ground
truth is exact; specular highlights (a hard case, or a look's mild sheen on skin) are the
only view-dependent light. ``SceneOptions`` also dresses the figure: per-material garment
styles (plain cloth with folds, stripes, pinstripes, checks, denim, skin, hair; see
``texture.garment_albedo`` and the named looks of ``looks.py``), sleeves and trouser
length, the blue bounce light of the screen on the figure, and an uneven, wrinkled screen
(``backdrop.BlueScreen``). With the default options it renders the original camouflage
look: a studio of blue backdrop and blue floor with mild shading and the figure's shadow.
Mild sensor noise is added after the exact render and can be switched off (the DV camera
model of ``dvcamera.py`` replaces it for realistic looks). Everything is deterministic from
the seed, the time and the camera.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, fields, replace

import numpy as np
from numpy.typing import NDArray

from common.camera import PinholeCamera
from common.errors import ConfigError
from common.synthetic.backdrop import BlueScreen, lookup
from common.synthetic.figure import PART_NAMES, BodyPart, Material, WalkPath, capsule, ellipsoid
from common.synthetic.hardcases import RENDER_CASES, check_case
from common.synthetic.raycast import (
    capsule_normal,
    ellipsoid_normal,
    ray_capsule,
    ray_ellipsoid,
)
from common.synthetic.texture import (
    GARMENT_STYLES,
    SolidNoise,
    TextureStyle,
    albedo,
    garment_albedo,
)

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

# cloth colors (BGR, 0..1) the seed picks from; none is blue, so the key never eats them
_SHIRTS = ((0.16, 0.22, 0.78), (0.10, 0.50, 0.88), (0.22, 0.58, 0.25), (0.16, 0.72, 0.82),
           (0.25, 0.18, 0.52), (0.70, 0.74, 0.78))
_TROUSERS = ((0.12, 0.26, 0.38), (0.30, 0.42, 0.40), (0.20, 0.20, 0.22), (0.35, 0.55, 0.65))
_SKINS = ((0.55, 0.66, 0.86), (0.38, 0.50, 0.72), (0.25, 0.34, 0.50))
_SHOES = ((0.10, 0.12, 0.16), (0.30, 0.30, 0.32))
# grey_black_white_clothes: exact greys (R = G = B), so hue is undefined everywhere
_GREYS: dict[Material, float] = {"shirt": 0.93, "trousers": 0.06, "skin": 0.5, "shoes": 0.22}
# garment colors (BGR, 0..1) by style: (first color choices, second color choices).
# Nothing here lies in the default key's band (hue 200-240 deg with saturation >= 60/255):
# the denims are washed, grey or black, as a studio would ask of its talent.
_GARMENT_COLORS: dict[str, tuple[tuple[tuple[float, float, float], ...],
                                  tuple[tuple[float, float, float], ...]]] = {
    "plain": (_SHIRTS + ((0.55, 0.70, 0.78), (0.35, 0.50, 0.55), (0.10, 0.10, 0.11),
                         (0.40, 0.40, 0.42), (0.18, 0.28, 0.40), (0.85, 0.87, 0.88)), ()),
    "stripes": (((0.90, 0.92, 0.93), (0.80, 0.88, 0.92)),
                ((0.15, 0.15, 0.70), (0.10, 0.10, 0.12), (0.15, 0.35, 0.15))),
    "pinstripe": (((0.20, 0.20, 0.21), (0.20, 0.24, 0.28), (0.14, 0.14, 0.14)),
                  ((0.72, 0.72, 0.72), (0.62, 0.66, 0.70))),
    "check": (((0.12, 0.12, 0.62), (0.20, 0.45, 0.20), (0.20, 0.62, 0.75)),
              ((0.08, 0.08, 0.10), (0.80, 0.85, 0.88), (0.10, 0.20, 0.32))),
    "denim": (((0.58, 0.56, 0.54), (0.40, 0.38, 0.37), (0.13, 0.13, 0.14), (0.48, 0.45, 0.43)),
              ()),
    "skin": (_SKINS + ((0.45, 0.58, 0.80), (0.18, 0.25, 0.38)), ()),
    "hair": (((0.05, 0.05, 0.06), (0.07, 0.11, 0.17), (0.12, 0.22, 0.35), (0.35, 0.58, 0.75),
              (0.08, 0.20, 0.50), (0.55, 0.56, 0.58)), ()),
}
#: hard cases that dress every material in one texture, whatever the look
_TEXTURE_CASES = ("textureless", "repetitive", "grey_black_white_clothes")
SLEEVES: tuple[str, ...] = ("short", "long", "none")
LEGS: tuple[str, ...] = ("long", "shorts")
HAIR: tuple[str, ...] = ("none", "short", "long")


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
    spill: float = 0.0                         # key-colored rim light (view-dependent)
    texture_cell_m: float = 0.035              # fine-noise lattice (m): ~4-8 px at 720x576
    texture_octaves: int = 1                   # fine-noise octaves (cell, cell/2, ...)
    texture_contrast: float = 2.6              # fine-noise amplitude (albedo factor per unit)
    texture: TextureStyle = "natural"
    figure_height_m: float | None = None       # None: sized to the box
    limb_scale: float = 1.0                    # radius factor of arms, legs and neck
    # -- wardrobe (None: every material wears ``texture``, the original camouflage look)
    shirt_style: str | None = None             # a garment style of texture.GARMENT_STYLES
    trousers_style: str | None = None
    skin_style: str | None = None
    shoes_style: str | None = None
    sleeves: str = "short"                     # short | long (forearms clothed) | none
    legs: str = "long"                         # long | shorts (shins bare)
    hair: str = "none"                         # none | short | long (the head's back)
    folds: float = 0.0                         # cloth fold relief (0 = none, 1 = strong)
    # -- light
    light_wrap: float = 0.0                    # wrapped diffuse (soft light); 0 = Lambert
    shadow_softness_deg: float = 0.0           # key light's angular radius (soft shadow)
    skin_specular: float = 0.0                 # sheen on skin and hair (view-dependent)
    skin_shininess: float = 18.0
    screen_spill: float = 0.0                  # blue bounce light from the screen (diffuse)
    # -- the blue screen (both 0: the original smooth studio)
    screen_unevenness: float = 0.0             # large-scale brightness spread of the screen
    screen_wrinkles: float = 0.0               # fold strength of the hung cloth
    screen_radius_m: float = 7.0               # cyclorama radius round the box centre

    def __post_init__(self) -> None:
        nonneg = ("noise_sigma", "ambient", "key_light", "fill_light", "specular", "spill",
                  "folds", "light_wrap", "shadow_softness_deg", "skin_specular",
                  "screen_spill", "screen_unevenness", "screen_wrinkles")
        for name in nonneg:
            if not float(getattr(self, name)) >= 0.0:
                raise ConfigError(f"must be >= 0, got {getattr(self, name)!r}", key=name)
        if not 1 <= int(self.texture_octaves) <= 8:
            raise ConfigError(f"must be 1-8, got {self.texture_octaves!r}", key="texture_octaves")
        for name in ("shirt_style", "trousers_style", "skin_style", "shoes_style"):
            v = getattr(self, name)
            if v is not None and v not in GARMENT_STYLES:
                raise ConfigError(f"unknown garment style '{v}'", key=name,
                                  hint="one of " + ", ".join(GARMENT_STYLES))
        for name, allowed in (("sleeves", SLEEVES), ("legs", LEGS), ("hair", HAIR)):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"unknown value '{getattr(self, name)}'", key=name,
                                  hint="one of " + ", ".join(allowed))
        if not float(self.screen_radius_m) > 1.0:
            raise ConfigError(f"must be > 1 m, got {self.screen_radius_m!r}",
                              key="screen_radius_m")
        for name in ("shininess", "skin_shininess", "texture_cell_m", "limb_scale",
                     "texture_contrast"):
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

    color: (H, W, 3) uint8 BGR; depth_m: (H, W) float32 camera z (m), +inf off the
    object; silhouette: (H, W) bool object pixels; part_id: (H, W) int16 index into
    ``PART_NAMES``, -1 off the object; points_m: (H, W, 3) float32 world surface point,
    NaN off the object.
    """

    color: NDArray[np.uint8]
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


def _arc(part: BodyPart, local0: F64) -> tuple[F64, float]:
    """Arc length round the part's own y axis (m, 0 at its front) and the mean radius."""
    if part.kind == "capsule":
        radius = part.radius_m / part.texture_scale
        theta = np.arctan2(local0[:, 0], local0[:, 2])
    else:
        rx, rz = part.radii_m[0] / part.texture_scale, part.radii_m[2] / part.texture_scale
        radius = 0.5 * (rx + rz)
        theta = np.arctan2(local0[:, 0] / rx, local0[:, 2] / rz)
    return theta * radius, float(radius)


def _light_samples(key_dir: F64, softness_deg: float) -> list[F64]:
    """The key light as one direction, or as 5 directions over a disc of angular radius
    ``softness_deg`` (an area light: soft shadow edges)."""
    if softness_deg <= 0:
        return [key_dir]
    a = np.radians(softness_deg)
    side = np.cross(key_dir, [0.0, 1.0, 0.0])
    if np.linalg.norm(side) < 1e-6:
        side = np.cross(key_dir, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    up = np.cross(side, key_dir)
    out = [key_dir]
    for ang in (0.0, 0.5 * np.pi, np.pi, 1.5 * np.pi):
        d = key_dir + np.tan(a) * (np.cos(ang) * side + np.sin(ang) * up)
        out.append(d / np.linalg.norm(d))
    return out


@dataclass(frozen=True)
class _CaseShading:
    """The options as a hard case changes them (a texture case dresses every material)."""

    style: TextureStyle
    style_forced: bool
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
            # second cloth color: darker for light cloth, lighter for dark cloth (contrast)
            lum = float(a @ [0.114, 0.587, 0.299])
            b = a * 0.8 if material == "skin" else (
                a * 0.45 + 0.08 if lum > 0.35 else a + (1.0 - a) * 0.3)
            self._palette[material] = (a, b)
        self._part_offsets = rng.uniform(-40.0, 40.0, size=(len(PART_NAMES), 3))
        # garments and folds draw from their own generators: the original look's colors
        # above stay what they were
        self._garments: dict[tuple[Material | str, str], tuple[F64, F64]] = {}
        for material in ("shirt", "trousers", "skin", "shoes", "hair"):
            for style in GARMENT_STYLES:
                g = np.random.default_rng([self.seed, 0x6A2, zlib.crc32(
                    f"{material}/{style}".encode())])
                firsts, seconds = _GARMENT_COLORS[style]
                a = np.asarray(firsts[int(g.integers(len(firsts)))], dtype=np.float64)
                b = np.asarray(seconds[int(g.integers(len(seconds)))], dtype=np.float64) \
                    if seconds else a * 0.5
                self._garments[(material, style)] = (a, b)
        g = np.random.default_rng([self.seed, 0xF01D])
        self._fold_angles = g.uniform(-0.5, 0.5, size=len(PART_NAMES))
        self._screen: BlueScreen | None = None
        self._shadow_cache: tuple[tuple[float, ...], tuple[float, float, float, F32]] | None \
            = None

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
        dist = float(np.linalg.norm(torso.centre_m - cam.centre_m))
        kinv = np.linalg.inv(cam.K)
        corners = np.array([[0, 0, 1], [cam.width - 1, 0, 1], [0, cam.height - 1, 1],
                            [cam.width - 1, cam.height - 1, 1]], dtype=np.float64) @ kinv.T
        axis_cam = np.array([0.0, 0.0, 1.0])
        cosines = corners @ axis_cam / np.linalg.norm(corners, axis=1)
        half_angle = float(np.arccos(np.clip(cosines.min(), -1, 1))) + np.radians(10.0)
        radius = dist * np.sin(min(half_angle, np.radians(80.0)))
        centre = cam.centre_m + dist * cam.R[2]
        ball = ellipsoid("torso", "shirt", centre, torso.axes, (radius, radius, radius))
        return ball

    def _one_pixel_rod(self, time_s: float, cam: PinholeCamera) -> BodyPart:
        """A vertical rod on the walk path about 1.2 px wide in the anchor camera."""
        pos, _ = self.path.placement(time_s)
        top = pos + np.array([0.0, 0.9 * self.path.height_m, 0.0])
        z = float(cam.to_camera(0.5 * (pos + top))[2])
        radius = 0.6 * max(z, 1e-3) / cam.focal_px
        return capsule("torso", "shirt", pos + [0.0, radius, 0.0], top, radius)

    def _case_shading(self, hard_case: str | None) -> _CaseShading:
        o = self.options
        style: TextureStyle = {"textureless": "flat", "repetitive": "repetitive",
                               "grey_black_white_clothes": "grey"}.get(hard_case or "",
                                                                       o.texture)  # type: ignore[assignment]
        key_dir = _unit(o.key_light_dir)
        shadow = o.shadow_strength
        if hard_case == "shadows":
            key_dir = _unit((0.8, 0.45, 0.4))   # low sun: long shadows
            shadow = max(shadow, 0.65)
        return _CaseShading(style=style, style_forced=hard_case in _TEXTURE_CASES,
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
        radiance, view = self.render_radiance(camera, time_s, hard_case=hard_case,
                                              anchor_camera=anchor_camera, color=False)
        if noise and self.options.noise_sigma > 0:
            rng = self._noise_rng(camera, time_s, hard_case)
            radiance += np.float32(self.options.noise_sigma) * rng.standard_normal(
                radiance.shape, dtype=np.float32)
        out = np.clip(np.rint(radiance), 0, 255).astype(np.uint8)
        return replace(view, color=out)

    def render_radiance(self, camera: PinholeCamera, time_s: float, *,
                        hard_case: str | None = None,
                        anchor_camera: PinholeCamera | None = None,
                        color: bool = True) -> tuple[F32, SynthView]:
        """The exact, noise-free render: (radiance (H, W, 3) float32 BGR 0..255 before any
        rounding, the SynthView with its noise-free uint8 color). A camera model
        (``dvcamera``) takes the radiance; ``color=False`` leaves the view's color empty
        (0 x 0 x 3) for callers that only want the radiance and the geometry."""
        check_case(hard_case, RENDER_CASES, "WalkerScene.render()")
        anchor = anchor_camera if anchor_camera is not None else camera
        parts = self.parts(time_s, hard_case, anchor)
        look = self._case_shading(hard_case)
        h, w = camera.height, camera.width
        kinv = np.linalg.inv(camera.K)
        M = camera.R.T @ kinv                # world ray direction = M @ (u, v, 1)
        eye = camera.centre_m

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
        z_hit = t_hit * (pix @ kinv[2])
        depth = np.full((h, w), np.inf, dtype=np.float32)
        depth[ys, xs] = z_hit
        points = np.full((h, w, 3), np.nan, dtype=np.float32)
        points[ys, xs] = pts
        part_id = np.full((h, w), -1, dtype=np.int16)

        radiance = self._background(camera, M, eye, parts, look)
        if len(ys):
            view = -d / np.linalg.norm(d, axis=1, keepdims=True)
            # surface size of one pixel: what texture detail the pixel can still resolve;
            # the horizontal focal only, so a half-height field camera sees the same texture
            footprint = (z_hit / float(camera.K[0, 0])).astype(np.float32)
            rgb = np.empty((len(ys), 3), dtype=np.float32)
            which = idx[ys, xs]
            for k, part in enumerate(parts):
                sel = np.nonzero(which == k)[0]
                if not len(sel):
                    continue
                part_id[ys[sel], xs[sel]] = part.part_id
                rgb[sel] = self._shade(part, pts[sel], view[sel], footprint[sel], look)
            radiance[ys, xs] = rgb * 255.0
        shown = np.clip(np.rint(radiance), 0, 255).astype(np.uint8) if color else \
            np.zeros((0, 0, 3), np.uint8)
        return radiance, SynthView(color=shown, depth_m=depth, silhouette=silhouette,
                                   part_id=part_id, points_m=points, time_s=float(time_s),
                                   hard_case=hard_case)

    def _material(self, part: BodyPart) -> Material:
        """The part's material once the look's sleeves and trouser length are applied."""
        o = self.options
        name = part.name
        if name.startswith("forearm") and o.sleeves == "long":
            return "shirt"
        if name.startswith("upper_arm") and o.sleeves == "none":
            return "skin"
        if name.startswith("shin") and o.legs == "shorts":
            return "skin"
        return part.material

    def _garment_style(self, material: Material) -> str | None:
        o = self.options
        return {"shirt": o.shirt_style, "trousers": o.trousers_style, "skin": o.skin_style,
                "shoes": o.shoes_style}[material]

    def _shade(self, part: BodyPart, p: F64, view: F64, footprint: F32,
               look: _CaseShading) -> F32:
        o = self.options
        n = _normals(part, p)
        local0 = (p - part.origin_m) @ part.frame / part.texture_scale
        local = local0 + self._part_offsets[part.part_id]
        material = self._material(part)
        style = None if look.style_forced else self._garment_style(material)
        sheen = np.zeros(len(p), dtype=np.float32)      # where the skin/hair sheen applies
        if style is None:
            if look.style == "grey":
                g = _GREYS[material]
                ca = cb = np.array([g, g, g])
            else:
                ca, cb = self._palette[material]
            alb = albedo(self._noise, local, ca, cb, look.style, o.texture_cell_m,
                         o.texture_octaves, o.texture_contrast)
        else:
            arc, radius = _arc(part, local0)
            offset = self._part_offsets[part.part_id]
            # a slanted surface packs more of a pattern into a pixel along the slant only:
            # widen the footprint along each pattern direction by its foreshortening
            theta = arc / max(radius, 1e-6)
            e_arc = np.stack([np.cos(theta), np.zeros_like(theta), -np.sin(theta)],
                             axis=1) @ part.frame.T
            fp_dirs = []
            for e in (np.broadcast_to(part.frame[:, 1], e_arc.shape), e_arc):
                along = np.einsum("ij,ij->i", e, view)
                seen = np.sqrt(np.clip(1.0 - along * along, 0.0, 1.0)).astype(np.float32)
                fp_dirs.append(footprint / np.clip(seen, 0.25, 1.0))
            ca, cb = self._garments[(material, style)]
            alb = garment_albedo(self._noise, style, local0, arc, radius, offset, ca, cb,
                                 footprint, fp_dirs[0], fp_dirs[1])
            if material == "skin":
                sheen[:] = 1.0
            if part.name == "head" and o.hair != "none":
                hair = self._hair_mask(part, local0)
                if np.any(hair):
                    ha, hb = self._garments[("hair", "hair")]
                    alb[hair] = garment_albedo(self._noise, "hair", local0[hair], arc[hair],
                                               radius, offset, ha, hb, footprint[hair],
                                               fp_dirs[0][hair], fp_dirs[1][hair])
            if material in ("shirt", "trousers") and o.folds > 0:
                n = self._folded_normals(part, n, local0, arc, radius, o.folds)
        wrap = o.light_wrap

        def diffuse(direction: F64) -> F64:
            return np.clip((n @ direction + wrap) / (1.0 + wrap), 0.0, None)

        light = (o.ambient + o.key_light * diffuse(look.key_dir)
                 + o.fill_light * diffuse(_unit(o.fill_light_dir)))
        rgb = alb * light.astype(np.float32)[:, None]
        if o.screen_spill > 0:
            # the screen all round and the floor below bounce key color onto the figure:
            # diffuse (view-independent), strongest on down- and side-facing surfaces
            ny = n[:, 1].astype(np.float32)
            w_spill = 0.5 * (1.0 - ny * ny) + 0.5 * np.clip(-ny, 0.0, None)
            key = np.asarray(o.backdrop_bgr, dtype=np.float32) / 255.0
            tint = 0.6 * alb + 0.4 * alb.mean(axis=1, keepdims=True)
            rgb += np.float32(o.screen_spill) * w_spill[:, None] * tint * key
        if look.specular > 0 or (o.skin_specular > 0 and np.any(sheen > 0)):
            half = look.key_dir + view
            half /= np.linalg.norm(half, axis=1, keepdims=True)
            nh = np.clip(np.einsum("ij,ij->i", n, half), 0, None)
            spec = np.zeros(len(p), dtype=np.float64)
            if look.specular > 0:
                spec += look.specular * nh ** o.shininess
            if o.skin_specular > 0:
                spec += o.skin_specular * sheen * nh ** o.skin_shininess
            rgb += spec.astype(np.float32)[:, None]
        if look.spill > 0:
            rim = (1.0 - np.abs(np.einsum("ij,ij->i", n, view))) ** 2
            key = np.asarray(o.backdrop_bgr, dtype=np.float32) / 255.0
            rgb = rgb * (1 - look.spill * rim.astype(np.float32))[:, None] \
                + (look.spill * rim).astype(np.float32)[:, None] * key
        return np.clip(rgb, 0.0, 1.0)

    def _hair_mask(self, head: BodyPart, local0: F64) -> NDArray[np.bool_]:
        """Head points under the hair: the crown and the back of the head, a ragged line."""
        q = local0 / head.radii_m
        ragged = 0.12 * (self._noise.fbm(local0 / 0.02 + 77.0, 2) - 0.5)
        back = -0.95 if self.options.hair == "long" else -0.7
        # hairline: high on the forehead (front, q_z = 1), low at the nape (q_z = -1)
        line = 0.5 * (0.4 + back) + 0.5 * (0.4 - back) * q[:, 2]
        return q[:, 1] > line + ragged

    def _folded_normals(self, part: BodyPart, n: F64, local0: F64, arc: F64, radius: float,
                        strength: float) -> F64:
        """Normals tilted by a relief of cloth folds (creases round the limb, drifting
        diagonally; their strength varies over the garment). Lambertian shading of the
        tilted normal is still view-independent, so stereo ground truth stays exact."""
        offset = self._part_offsets[part.part_id]
        alpha = float(self._fold_angles[part.part_id])
        ca, sa = np.cos(alpha), np.sin(alpha)
        y = local0[:, 1]
        p = local0 + offset
        warp = 2.5 * (self._noise.fbm(p / 0.15 + 19.0, 2) - 0.5)
        patch = np.clip((self._noise.fbm(p / 0.2 + 50.0, 1) - 0.3) * 2.5, 0.0, 1.0)
        slope = np.zeros(len(p))
        for period, amp in ((0.09, 1.0), (0.05, 0.5)):
            phase = 2.0 * np.pi * (ca * y + sa * arc) / period + warp * (0.09 / period)
            slope += amp * (2.0 * np.pi / period) * np.cos(phase)
        slope *= 0.004 * strength * patch                    # folds ~4 mm deep at 1
        theta = arc / max(radius, 1e-6)
        e_theta = np.stack([np.cos(theta), np.zeros_like(theta), -np.sin(theta)], axis=1)
        e_y = np.array([0.0, 1.0, 0.0])
        g_local = slope[:, None] * (ca * e_y + sa * e_theta)
        tilted = n - g_local @ part.frame.T
        return tilted / np.maximum(np.linalg.norm(tilted, axis=1, keepdims=True), 1e-12)

    def _blue_screen(self) -> BlueScreen:
        if self._screen is None:
            o = self.options
            self._screen = BlueScreen(self.seed, (float(self.box_centre_m[0]),
                                                  float(self.box_centre_m[2])),
                                      self.floor_y_m, o.screen_radius_m,
                                      o.screen_unevenness, o.screen_wrinkles)
        return self._screen

    def _background(self, camera: PinholeCamera, M: F64, eye: F64,
                    parts: tuple[BodyPart, ...], look: _CaseShading) -> F32:
        """Studio color (H, W, 3) float32 0..255: backdrop above the horizon, floor below
        (or, with an uneven screen, the cyclorama wall and the floor inside it)."""
        o = self.options
        h, w = camera.height, camera.width
        # ray components as (H, 1) + (1, W) sums: no (H, W, 3) temporaries
        u = np.arange(w, dtype=np.float32)[None, :]
        v = np.arange(h, dtype=np.float32)[:, None]
        m = M.astype(np.float32)
        dx, dy, dz = (m[i, 0] * u + m[i, 1] * v + m[i, 2] for i in range(3))
        norm = np.sqrt(dx * dx + dy * dy + dz * dz)
        backdrop = np.asarray(o.backdrop_bgr, dtype=np.float32)
        screen = self._blue_screen() if (o.screen_unevenness > 0 or o.screen_wrinkles > 0) \
            else None
        wall_shade = 0.94 + 0.1 * dy / norm
        t_wall = None
        if screen is not None:
            t_wall, arc, height = screen.wall_hit(eye, dx, dy, dz)
            wall_shade = wall_shade * screen.wall_brightness(arc, height)
        color = backdrop * wall_shade[..., None]
        with np.errstate(divide="ignore", invalid="ignore"):
            t_f = np.float32(self.floor_y_m - eye[1]) / dy
        on_floor = np.isfinite(t_f) & (t_f > 0)
        if t_wall is not None:
            on_floor &= t_f < t_wall
        fy, fx = np.nonzero(on_floor)
        if not len(fy):
            return color
        t_sel = t_f[fy, fx]
        px = eye[0] + t_sel * dx[fy, fx] - self.box_centre_m[0]
        pz = eye[2] + t_sel * dz[fy, fx] - self.box_centre_m[2]
        span = float(np.linalg.norm(self.box_size_m[[0, 2]]))
        r = np.sqrt(px * px + pz * pz)
        shade = (0.97 - 0.12 * np.clip(r / (3.0 * span), 0.0, 1.0)).astype(np.float32)
        if screen is not None:
            shade *= screen.floor_brightness((px + self.box_centre_m[0]).astype(np.float32),
                                             (pz + self.box_centre_m[2]).astype(np.float32))
        if parts and look.shadow_strength > 0:
            f_xz = np.stack([px + self.box_centre_m[0], pz + self.box_centre_m[2]],
                            axis=1).astype(np.float64)
            dirs = _light_samples(look.key_dir, o.shadow_softness_deg)
            if len(dirs) == 1:
                shadowed = self._shadowed(f_xz, parts, dirs[0])
                shade[shadowed] *= np.float32(1.0 - look.shadow_strength)
            else:
                covered = self._soft_shadow(f_xz, parts, dirs)
                shade *= 1.0 - np.float32(look.shadow_strength) * covered
        color[fy, fx] = np.asarray(o.floor_bgr, dtype=np.float32) * shade[:, None]
        return color

    def _soft_shadow(self, f_xz: F64, parts: tuple[BodyPart, ...], dirs: list[F64]) -> F32:
        """Fraction (N,) of the area key light that the figure hides from floor points.

        The fraction is computed on a 2 cm floor grid round the shadow and looked up
        bilinearly: a few times fewer shadow rays than floor pixels, and the same grid
        (cached for the posed parts) serves both cameras of a pair and both fields.
        """
        key = tuple(np.concatenate([np.r_[p.a_m, p.b_m, p.centre_m, p.axes.ravel()]
                                    for p in parts]).round(9).tolist()) + tuple(
            np.concatenate(dirs).round(9).tolist())
        cached = self._shadow_cache
        if cached is None or cached[0] != key:
            floor_y = self.floor_y_m
            lo = np.full(2, np.inf)
            hi = np.full(2, -np.inf)
            for d in dirs:
                if d[1] <= 1e-3:
                    continue
                for part in parts:
                    c, r = part.bounding_sphere()
                    c_floor = (c - (c[1] - floor_y) / d[1] * d)[[0, 2]]
                    lo = np.minimum(lo, c_floor - r / d[1])
                    hi = np.maximum(hi, c_floor + r / d[1])
            if not np.all(np.isfinite(lo)):
                return np.zeros(len(f_xz), dtype=np.float32)
            cell = 0.02
            xs = np.arange(lo[0], hi[0] + cell, cell)
            zs = np.arange(lo[1], hi[1] + cell, cell)
            gx, gz = np.meshgrid(xs, zs)
            grid_xz = np.stack([gx.ravel(), gz.ravel()], axis=1)
            frac = np.zeros(len(grid_xz), dtype=np.float32)
            for d in dirs:
                frac[self._shadowed(grid_xz, parts, d)] += np.float32(1.0 / len(dirs))
            grid = frac.reshape(gx.shape)
            cached = (key, (float(lo[0]), float(lo[1]), cell, grid))
            self._shadow_cache = cached
        x0, z0, cell, grid = cached[1]
        col = ((f_xz[:, 0] - x0) / cell).astype(np.float32)
        row = ((f_xz[:, 1] - z0) / cell).astype(np.float32)
        inside = (col >= 0) & (row >= 0) & (col <= grid.shape[1] - 1) & (row <= grid.shape[0] - 1)
        out = np.zeros(len(f_xz), dtype=np.float32)
        if np.any(inside):
            out[inside] = lookup(grid, col[inside], row[inside])
        return out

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
