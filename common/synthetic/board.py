"""A calibration board in the synthetic studio: where a crew holds it, and what each camera sees.

Studio calibration (``relief calibrate studio``) needs board views from every pair's own
cameras; this module makes them for the synthetic studio, so the whole path runs without
hardware. Three parts, all deterministic from a seed:

- ``studio_truth``: the cameras as they *really* stand. A real rig is never exactly where
  the scene file's nominal rig says, so each pair is moved from it by a few cm and degrees
  (and its right camera, focal lengths and principal points by a little), so a calibration
  that returned the scene file would fail its check against this truth.
- ``studio_script``: the crew's walk, one board pose per trigger index, shared by every
  camera of every pair (the same trigger index is the same instant everywhere): first the
  board held still at each of the studio's origin placements (``common.studio_frame``),
  then a sweep in front of each pair (near and far, across the image, tilted) for its
  intrinsics, then the board at the box between each two neighbouring pairs, facing both,
  which ties them together.
- ``render_board_view``: one camera's image of the printed board at a pose, over an
  uneven blue screen: a supersampled perspective warp of the print (anti-aliased like a
  sensor's pixel area), defocus and sensor noise. Only the printed side shows.

Board poses and coordinates are those of ``common.studio_frame``; world y is up.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from common.camera import F64, PinholeCamera, look_at
from common.geometry import rotation_about
from common.scene import BoxConfig
from common.studio_frame import (
    BoardPose,
    board_axes,
    origin_board_pose,
    placement_order,
)

U8 = NDArray[np.uint8]

#: the blue screen behind the board (BGR, 0-255)
SCREEN_BGR = (150.0, 80.0, 35.0)
#: grey levels of the print's ink and paper under the studio lights
INK_DN, PAPER_DN = 30.0, 210.0


def _random_turn(rng: np.random.Generator, max_deg: float) -> F64:
    axis = rng.normal(size=3)
    return rotation_about(axis / np.linalg.norm(axis), math.radians(rng.uniform(0, max_deg)))


# ----------------------------------------------------------------------------- the truth

def perturbed_pair(left: PinholeCamera, right: PinholeCamera, rng: np.random.Generator, *,
                   shift_m: float = 0.03, turn_deg: float = 2.0, right_turn_deg: float = 0.3,
                   right_shift_m: float = 0.005, focal_rel: float = 0.01,
                   centre_px: float = 4.0) -> tuple[PinholeCamera, PinholeCamera]:
    """The pair moved rigidly (up to ``shift_m`` and ``turn_deg`` about its midpoint), its
    right camera moved against the left (up to ``right_turn_deg`` / ``right_shift_m``) and
    each camera's focal length and principal point changed (up to ``focal_rel`` and
    ``centre_px`` at 720 px wide, scaled with the width)."""
    mid = (left.centre_m + right.centre_m) / 2
    dR = _random_turn(rng, turn_deg)
    d = rng.normal(size=3)
    dt = d / np.linalg.norm(d) * rng.uniform(0.5, 1.0) * shift_m
    out = []
    for i, cam in enumerate((left, right)):
        C = mid + dR @ (cam.centre_m - mid) + dt
        R = cam.R @ dR.T
        if i == 1:
            R = _random_turn(rng, right_turn_deg) @ R
            e = rng.normal(size=3)
            C = C + e / np.linalg.norm(e) * rng.uniform(0, right_shift_m)
        K = cam.K.copy()
        scale = cam.width / 720.0
        f = K[0, 0] * (1 + rng.uniform(-focal_rel, focal_rel))
        K[0, 0] = K[1, 1] = f
        K[0, 2] += rng.uniform(-centre_px, centre_px) * scale
        K[1, 2] += rng.uniform(-centre_px, centre_px) * scale
        out.append(PinholeCamera(K=K, R=R, t=-R @ C, width=cam.width, height=cam.height))
    return out[0], out[1]


def studio_truth(nominal: Mapping[str, tuple[PinholeCamera, PinholeCamera]], seed: int,
                 *, perturb: bool = True) -> dict[str, tuple[PinholeCamera, PinholeCamera]]:
    """Every pair's true cameras: its ``nominal`` ones moved by ``perturbed_pair`` with a
    generator seeded by ``seed`` and the pair's name (the same pair gets the same truth in
    every process), or the nominal ones when ``perturb`` is False."""
    if not perturb:
        return dict(nominal)
    return {face: perturbed_pair(*cams, np.random.default_rng([seed, zlib.crc32(face.encode())]))
            for face, cams in nominal.items()}


# ----------------------------------------------------------------------------- the walk

@dataclass(frozen=True)
class ScriptPlan:
    """How long each part of the crew's walk is: frames held still at each origin
    placement, poses in front of each pair, poses between each two neighbouring pairs."""

    origin_frames: int = 8
    per_pair: int = 24
    per_link: int = 12


def _mid_camera(left: PinholeCamera, right: PinholeCamera, target: F64) -> PinholeCamera:
    eye = (left.centre_m + right.centre_m) / 2
    up = -left.R[1]
    R, t = look_at(eye, target, up)
    return PinholeCamera(K=left.K, R=R, t=t, width=left.width, height=left.height)


def _sweep(cam: PinholeCamera, size_m: tuple[float, float], n: int,
           rng: np.random.Generator) -> list[BoardPose]:
    """Poses in front of one pair: three distances, a 3 x 3 grid across the image, tilted
    up to ~35 deg about the image axes and rolled a little, the print facing the camera."""
    w, h = cam.width, cam.height
    f = cam.focal_px
    poses = []
    tilts = [(30, 0), (-30, 0), (0, 30), (0, -30), (22, 22), (-22, 22), (22, -22), (-22, -22),
             (0, 0)]
    for k in range(n):
        d = (2.0, 2.6, 3.1)[k % 3]
        gx, gy = ((k // 3) % 3) - 1, ((k // 9 + k) % 3) - 1
        half_w, half_h = d * (w / 2) / f, d * (h / 2) / f
        ox = gx * max(0.0, half_w - 0.5 * size_m[0]) * 0.85
        oy = gy * max(0.0, half_h - 0.5 * size_m[1]) * 0.85
        ax, ay = tilts[k % len(tilts)]
        ax += rng.uniform(-6, 6)
        ay += rng.uniform(-6, 6)
        roll = rng.uniform(-20, 20)
        Rt = (rotation_about(np.array([1.0, 0, 0]), math.radians(ax))
              @ rotation_about(np.array([0, 1.0, 0]), math.radians(ay))
              @ rotation_about(np.array([0, 0, 1.0]), math.radians(roll)))
        R_cb = Rt  # board axes in camera coordinates: x right, y down, z away
        R_wb = cam.R.T @ R_cb
        centre = cam.centre_m + cam.R.T @ np.array([ox, oy, d])
        poses.append(BoardPose.centred(centre, R_wb, size_m))
    return poses


def _links(box: BoxConfig, eyes: Mapping[str, F64], faces: Sequence[str]) -> list[tuple[str, str]]:
    """Neighbouring pairs: those whose views of the box centre are at most ~100 deg apart."""
    c = np.asarray(box.centre_m, float)
    out = []
    for i, a in enumerate(faces):
        for b in faces[i + 1:]:
            da, db = eyes[a] - c, eyes[b] - c
            cos = da @ db / (np.linalg.norm(da) * np.linalg.norm(db))
            if cos > math.cos(math.radians(100)):
                out.append((a, b))
    return out


def studio_script(box: BoxConfig, cameras: Mapping[str, tuple[PinholeCamera, PinholeCamera]],
                  size_m: tuple[float, float], seed: int, *,
                  plan: ScriptPlan | None = None) -> list[BoardPose]:
    """The board pose at every trigger index of the calibration walk (module docstring).

    ``cameras``: the pairs' nominal cameras (where the crew thinks they stand), in scene
    order; ``size_m``: the printed pattern's (width, height)."""
    p = plan or ScriptPlan()
    rng = np.random.default_rng([seed, 7341])
    c = np.asarray(box.centre_m, float)
    poses = []
    for diagonal in placement_order(list(cameras)):
        poses += [origin_board_pose(diagonal, box, size_m)] * p.origin_frames
    faces = list(cameras)
    mids = {face: _mid_camera(*cameras[face], c) for face in faces}
    for face in faces:
        poses += _sweep(mids[face], size_m, p.per_pair, rng)
    half = np.asarray(box.half_m, float)
    for a, b in _links(box, {f: m.centre_m for f, m in mids.items()}, faces):
        for _ in range(p.per_link):
            centre = c + rng.uniform(-0.35, 0.35, 3) * half
            ea = mids[a].centre_m - centre
            eb = mids[b].centre_m - centre
            facing = ea / np.linalg.norm(ea) + eb / np.linalg.norm(eb)
            up = np.array([0.0, 1.0, 0.0])
            if abs(facing[1]) > 0.5 * np.linalg.norm(facing):  # a link with the top pair
                side = ea if abs(ea[1]) < abs(eb[1]) else eb
                up = np.array([0.0, 1.0, 0.0]) - side / np.linalg.norm(side)
            R = _random_turn(rng, 10.0) @ board_axes(facing, up)
            poses.append(BoardPose.centred(centre, R, size_m))
    return poses


# ----------------------------------------------------------------------------- the image

@lru_cache(maxsize=32)
def _screen(width: int, height: int, seed: int, key: int) -> NDArray[np.float32]:
    """A smooth, uneven blue screen (H, W, 3) float32 BGR for one camera (``key``)."""
    rng = np.random.default_rng([seed, width, height, key])
    coarse = rng.normal(0, 1, (6, 8)).astype(np.float32)
    shade = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    gain = 1.0 + 0.08 * shade
    screen = np.array(SCREEN_BGR, np.float32)[None, None, :] * gain[..., None]
    screen.setflags(write=False)
    return screen


@lru_cache(maxsize=4)
def _noise_bank(n: int, seed: int) -> NDArray[np.float32]:
    """2 n unit normal samples; a frame's noise is an n-long window at a random offset
    (as random as a fresh draw for calibration, at a fraction of its cost)."""
    bank = np.random.default_rng([seed, n, 99]).standard_normal(2 * n, dtype=np.float32)
    bank.setflags(write=False)
    return bank


def _samples_per_pixel(H: F64, pw: int, ph: int) -> int:
    """Supersampling that keeps at least one sample per print pixel where the print is
    smallest in the image (its four corners), 2 to 8."""
    scale = np.inf
    for u, v in ((0, 0), (pw, 0), (0, ph), (pw, ph)):
        p = np.array([u, v, 1.0])
        q = H @ p
        # derivative of the projection along print x and y (camera px per print px)
        for d in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0])):
            dq = H @ d
            grad = (dq[:2] * q[2] - q[:2] * dq[2]) / (q[2] * q[2])
            scale = min(scale, float(np.hypot(*grad)))
    if not np.isfinite(scale) or scale <= 0:
        return 8
    return int(np.clip(math.ceil(1.0 / scale), 2, 8))


def board_homography(cam: PinholeCamera, pose: BoardPose) -> F64:
    """3 x 3 homography from board metres (x, y, 1) on the plane z = 0 to camera pixels."""
    Rc = cam.R @ pose.R
    tc = cam.R @ pose.t + cam.t
    return cam.K @ np.column_stack([Rc[:, 0], Rc[:, 1], tc])


def sees_print(cam: PinholeCamera, pose: BoardPose, size_m: tuple[float, float],
               max_angle_deg: float = 80.0) -> bool:
    """Whether the camera faces the printed side within ``max_angle_deg`` and the whole
    board is in front of it."""
    centre = pose.centre_m(size_m)
    to_cam = cam.centre_m - centre
    cos = float(pose.normal @ to_cam / np.linalg.norm(to_cam))
    if cos < math.cos(math.radians(max_angle_deg)):
        return False
    corners = np.array([[0, 0, 0], [size_m[0], 0, 0], [0, size_m[1], 0],
                        [size_m[0], size_m[1], 0]], float) @ pose.R.T + pose.t
    return bool(np.all(cam.to_camera(corners)[:, 2] > 0.05))


def render_board_view(cam: PinholeCamera, print_image: U8, pattern_m: tuple[float, float],
                      margin_px: int, pose: BoardPose | None, *, seed: int, frame_key: int,
                      supersample: int | None = None, defocus_px: float = 0.6,
                      noise_dn: float = 1.5) -> U8:
    """One BGR frame (H, W, 3) uint8 of camera ``cam``: the blue screen and, when ``pose``
    is given and the camera sees the printed side, the board.

    ``print_image``: the print (grey uint8) including a white margin of ``margin_px``
    pixels around the pattern, whose size is ``pattern_m`` (w, h) metres; print pixel
    centre (u, v) is board point ((u - margin + 0.5) s, (v - margin + 0.5) s, 0) with s the
    pattern's metres per print pixel. ``supersample``: samples per pixel side (None: as
    many as the print has pixels per camera pixel where the board is smallest, 2 to 8, so
    the print is never minified without being averaged: no aliasing). ``seed`` and
    ``frame_key`` seed the sensor noise."""
    w, h = cam.width, cam.height
    cam_key = zlib.crc32(np.round(np.concatenate([cam.t, cam.R.ravel()]), 6).tobytes())
    image = _screen(w, h, seed, cam_key).copy()
    if pose is not None and sees_print(cam, pose, pattern_m):
        ph, pw = print_image.shape[:2]
        s = pattern_m[0] / (pw - 2 * margin_px)
        S = np.array([[s, 0, (0.5 - margin_px) * s], [0, s, (0.5 - margin_px) * s], [0, 0, 1]])
        H = board_homography(cam, pose) @ S
        outline = np.array([[-0.5, -0.5], [pw - 0.5, -0.5], [-0.5, ph - 0.5],
                            [pw - 0.5, ph - 0.5]], float)
        proj = cv2.perspectiveTransform(outline.reshape(-1, 1, 2), H).reshape(-1, 2)
        pad = 2 + int(math.ceil(3 * defocus_px))
        x0 = max(0, int(math.floor(proj[:, 0].min())) - pad)
        y0 = max(0, int(math.floor(proj[:, 1].min())) - pad)
        x1 = min(w, int(math.ceil(proj[:, 0].max())) + pad + 1)
        y1 = min(h, int(math.ceil(proj[:, 1].max())) + pad + 1)
        if x1 > x0 and y1 > y0:
            k = supersample or _samples_per_pixel(H, pw, ph)
            # supersampled pixel X of the crop has its centre at camera pixel
            # x0 + (X + 0.5) / k - 0.5: the area average of k x k is the sensor pixel
            A = np.array([[k, 0, k * (0.5 - x0) - 0.5], [0, k, k * (0.5 - y0) - 0.5],
                          [0, 0, 1]])
            M = A @ H
            size = ((x1 - x0) * k, (y1 - y0) * k)
            grey = cv2.warpPerspective(print_image, M, size, flags=cv2.INTER_LINEAR,
                                       borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            cover = cv2.warpPerspective(np.full(print_image.shape[:2], 255, np.uint8), M, size,
                                        flags=cv2.INTER_LINEAR, borderValue=0)
            grey_f = cv2.resize(grey.astype(np.float32), (x1 - x0, y1 - y0),
                                interpolation=cv2.INTER_AREA)
            alpha = cv2.resize(cover.astype(np.float32) / 255.0, (x1 - x0, y1 - y0),
                               interpolation=cv2.INTER_AREA)
            # the warped print is premultiplied by its cover (black outside it); ink is
            # not black and paper not a perfect white
            lit = INK_DN * alpha + (PAPER_DN - INK_DN) / 255.0 * grey_f
            crop = image[y0:y1, x0:x1]
            crop = crop * (1 - alpha[..., None]) + lit[..., None]
            if defocus_px > 0:  # the screen is smooth: only the board's region needs it
                crop = cv2.GaussianBlur(crop, (0, 0), defocus_px)
            image[y0:y1, x0:x1] = crop
    if noise_dn > 0:
        n = image.size
        offset = int(np.random.default_rng([seed, frame_key, cam_key]).integers(0, n))
        image += noise_dn * _noise_bank(n, seed)[offset:offset + n].reshape(image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)
