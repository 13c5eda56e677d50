"""A DV-PAL camcorder model for the synthetic studio: what the exact render goes through.

The thesis' cameras were DV camcorders; what they deliver is not the exact image. This
module turns the walker's exact radiance into such a frame, in the order a camcorder does:

1. **Interlaced fields.** DV-PAL is bottom field first: rows 1, 3, 5 ... (0-based) are
   exposed at ``t`` and rows 0, 2, 4 ... 20 ms later, so a moving figure combs.
   ``field_camera`` gives the half-height camera of one field (exact rays of those rows),
   so two fields cost one frame of rendering.
2. **Slight defocus**: a Gaussian of ``defocus_sigma_px`` applied to each field.
3. **Sensor and gain**: per-channel gain (white balance x exposure, different for the two
   cameras of a pair: ``pair_responses``), then shot and read noise, then 8 bits.
4. **4:2:0 chroma**: Y at full resolution, Cr/Cb averaged over 2 x 2 pixels of the same
   field (interlaced chroma), upsampled bilinearly again on decode.
5. **DCT compression at DV's rate**: each plane through a baseline JPEG codec (8 x 8 DCT,
   quantisation, entropy coding) at the highest quality whose size fits DV's budget of
   25 Mbit/s at 25 fps (125 kB per 720 x 576 frame, about 5:1 on 4:2:0), scaled by area.

``CAMERAS`` names the models a caller may ask for: ``ideal`` (the walker's own mild
Gaussian noise, no camera), ``dv`` (all of the above) and ``dv_progressive`` (the same
with both fields at ``t``, to measure what interlacing costs). Everything is seeded: the
same seed, camera and time give the same bytes. ``write_dv_file`` puts 720 x 576 frames
into a real DV-PAL stream (FFmpeg's DV encoder, bottom field first), so the
``dv1394:///file.dv`` source and its ``deinterlace`` option can be measured on them.
"""

from __future__ import annotations

import shutil
import subprocess
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from common.camera import PinholeCamera
from common.errors import ConfigError, DeviceError

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]

#: camera models by name (``ideal`` is no model: the walker's own noise)
CAMERAS: tuple[str, ...] = ("ideal", "dv", "dv_progressive")
#: DV-PAL is bottom field first: the rows of this parity are exposed first
FIRST_FIELD_PARITY = 1
#: DV's video payload at 25 fps over a 720 x 576 frame (bytes): 25 Mbit/s
DV_PAL_FRAME_BYTES = 125_000


@dataclass(frozen=True)
class DvCameraModel:
    """Parameters of the camcorder (grey levels are 0-255 digital numbers, DN).

    ``read_noise_dn``: noise sigma at black; ``shot_noise_dn``: added variance per DN of
    signal (sigma = sqrt(read^2 + shot * signal)); ``field_dt_s``: second field after the
    first (0 = progressive); ``gain_spread``: the right camera's exposure differs from the
    left one's by 0.5-1 times this (either way); ``white_balance_spread``: each camera's
    blue and red gains vary by up to this.
    """

    read_noise_dn: float = 1.2
    shot_noise_dn: float = 0.02
    defocus_sigma_px: float = 0.6
    bitrate_mbit_s: float = 25.0
    frame_rate_hz: float = 25.0
    field_dt_s: float = 0.02
    gain_spread: float = 0.05
    white_balance_spread: float = 0.04

    @property
    def interlaced(self) -> bool:
        return self.field_dt_s > 0

    def frame_budget_bytes(self, width: int, height: int) -> int:
        """Compressed bytes a frame of this size may take (DV's rate, scaled by area)."""
        per_frame = self.bitrate_mbit_s * 1e6 / 8.0 / self.frame_rate_hz
        return max(512, int(per_frame * (width * height) / (720 * 576)))


DV_PAL = DvCameraModel()
DV_PAL_PROGRESSIVE = replace(DV_PAL, field_dt_s=0.0)


def camera_model(name: str, key: str = "camera") -> DvCameraModel | None:
    """The model of camera ``name`` (None for ``ideal``); ConfigError if unknown."""
    if name == "ideal":
        return None
    if name == "dv":
        return DV_PAL
    if name == "dv_progressive":
        return DV_PAL_PROGRESSIVE
    raise ConfigError(f"unknown camera model '{name}'", key=key,
                      hint="one of " + ", ".join(CAMERAS))


@dataclass(frozen=True)
class CameraResponse:
    """One camera's per-channel gain (B, G, R): exposure x white balance."""

    gain_bgr: tuple[float, float, float]


def pair_responses(seed: int, pair: str,
                   model: DvCameraModel) -> tuple[CameraResponse, CameraResponse]:
    """(left, right) responses of pair ``pair``: a shared exposure, a left/right mismatch
    of 0.5-1 x ``gain_spread`` and independent white balance, drawn from the seed."""
    rng = np.random.default_rng([seed, zlib.crc32(pair.encode()), 0xD5CA])
    common = rng.uniform(0.97, 1.03)
    mismatch = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0) * model.gain_spread)
    out = []
    for side in (-0.5, 0.5):
        wb = 1.0 + rng.uniform(-1.0, 1.0, size=3) * model.white_balance_spread
        wb[1] = 1.0
        g = common * (1.0 + side * mismatch) * wb
        out.append(CameraResponse((float(g[0]), float(g[1]), float(g[2]))))
    return out[0], out[1]


def frame_rng(seed: int, camera: PinholeCamera, time_s: float,
              salt: str = "") -> np.random.Generator:
    """A generator for one camera's frame, fixed by seed, camera, size, time and salt."""
    cam_key = zlib.crc32(np.concatenate([camera.K.ravel(), camera.R.ravel(),
                                         camera.t.ravel()]).astype(np.float64).tobytes())
    return np.random.default_rng([seed, int(round(time_s * 1e6)) & 0xFFFFFFFF, cam_key,
                                  zlib.crc32(salt.encode()), camera.width, camera.height,
                                  0xD7])


# -------------------------------------------------------------------------- fields

def field_camera(camera: PinholeCamera, parity: int) -> PinholeCamera:
    """The half-height camera whose row k is row ``2 k + parity`` of ``camera``.

    Row v = fy Y/Z + cy becomes k = (v - parity) / 2, so the second intrinsic row is
    halved and shifted; the rays of the field's rows are exactly the frame's.
    """
    if parity not in (0, 1):
        raise ValueError(f"field parity must be 0 or 1, got {parity}")
    K = camera.K.copy()
    K[1] = (camera.K[1] - parity * camera.K[2]) / 2.0
    rows = (camera.height - parity + 1) // 2
    return replace(camera, K=K, height=rows)


def interleave_fields(first: F32, second: F32, height: int) -> F32:
    """The frame (height, W, ...) whose first-field rows (``FIRST_FIELD_PARITY``) come from
    ``first`` and the other rows from ``second``."""
    shape = (height,) + first.shape[1:]
    out = np.empty(shape, dtype=np.float32)
    p = FIRST_FIELD_PARITY
    out[p::2] = first
    out[1 - p::2] = second
    return out


# -------------------------------------------------------------------------- optics, sensor

def defocus(frame: F32, sigma_px: float, interlaced: bool) -> F32:
    """Gaussian blur of ``sigma_px``, per field when interlaced (rows of a field are 2 px
    apart, so its vertical sigma is half)."""
    if sigma_px <= 0:
        return frame
    if not interlaced:
        return cv2.GaussianBlur(frame, (0, 0), sigma_px, sigmaY=sigma_px,
                                borderType=cv2.BORDER_REFLECT)
    out = np.empty_like(frame)
    for p in (0, 1):
        out[p::2] = cv2.GaussianBlur(np.ascontiguousarray(frame[p::2]), (0, 0), sigma_px,
                                     sigmaY=0.5 * sigma_px, borderType=cv2.BORDER_REFLECT)
    return out


def expose(frame: F32, response: CameraResponse, model: DvCameraModel,
           rng: np.random.Generator | None) -> U8:
    """Gain, white balance, shot + read noise (none when ``rng`` is None), 8 bits."""
    signal = frame * np.asarray(response.gain_bgr, dtype=np.float32)
    if rng is not None:
        sigma = np.sqrt(np.float32(model.read_noise_dn ** 2)
                        + np.float32(model.shot_noise_dn) * np.clip(signal, 0.0, None))
        signal = signal + sigma * rng.standard_normal(signal.shape, dtype=np.float32)
    return np.clip(np.rint(signal), 0, 255).astype(np.uint8)


# -------------------------------------------------------------------------- 4:2:0 + DCT

def _pad_to(img: NDArray[np.generic], rows: int, cols: int) -> NDArray[np.generic]:
    h, w = img.shape[:2]
    if h == rows and w == cols:
        return img
    return cv2.copyMakeBorder(img, 0, rows - h, 0, cols - w, cv2.BORDER_REPLICATE)


def chroma_subsample(ycrcb: U8, interlaced: bool) -> tuple[U8, U8, U8]:
    """(Y (H, W), Cr (H2, W2), Cb (H2, W2)) from a YCrCb frame: chroma averaged over 2 x 2
    pixels, of the same field when interlaced (rows 4k and 4k+2 -> chroma row 2k, rows
    4k+1 and 4k+3 -> 2k+1). H2 = ceil(H/2) rounded up to even when interlaced, W2 =
    ceil(W/2); edges are replicated to fill odd sizes."""
    h, w = ycrcb.shape[:2]
    rows = -(-h // 4) * 4 if interlaced else -(-h // 2) * 2
    cols = -(-w // 2) * 2
    padded = _pad_to(ycrcb, rows, cols)
    planes = []
    for c in (1, 2):
        ch = np.ascontiguousarray(padded[..., c])
        if interlaced:
            half = np.empty((rows // 2, cols // 2), np.uint8)
            for p in (0, 1):
                half[p::2] = cv2.resize(np.ascontiguousarray(ch[p::2]), (cols // 2, rows // 4),
                                        interpolation=cv2.INTER_AREA)
        else:
            half = cv2.resize(ch, (cols // 2, rows // 2), interpolation=cv2.INTER_AREA)
        planes.append(half)
    return np.ascontiguousarray(ycrcb[..., 0]), planes[0], planes[1]


def chroma_upsample(y: U8, cr: U8, cb: U8, interlaced: bool) -> U8:
    """The YCrCb frame (H, W, 3) of ``chroma_subsample``'s planes, chroma interpolated
    bilinearly back to full size (within each field when interlaced)."""
    h, w = y.shape
    rows = -(-h // 4) * 4 if interlaced else -(-h // 2) * 2
    cols = -(-w // 2) * 2
    out = np.empty((rows, cols, 3), np.uint8)
    out[:h, :w, 0] = y
    for c, plane in ((1, cr), (2, cb)):
        if interlaced:
            for p in (0, 1):
                out[p::2, :, c] = cv2.resize(np.ascontiguousarray(plane[p::2]),
                                             (cols, rows // 2), interpolation=cv2.INTER_LINEAR)
        else:
            out[..., c] = cv2.resize(plane, (cols, rows), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(out[:h, :w])


@dataclass(frozen=True)
class DvFrameStats:
    """What the codec did to one frame: the quality chosen and the bytes it took."""

    quality: int
    bytes: int
    budget_bytes: int


def _jpeg(plane: U8, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", plane, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("OpenCV could not JPEG-encode a plane")
    return buf.tobytes()


def dct_compress(planes: tuple[U8, ...], budget_bytes: int) -> tuple[tuple[U8, ...], int, int]:
    """The planes through baseline JPEG at the highest quality (5-98) whose total size
    fits ``budget_bytes`` (bisection): (decoded planes, quality, bytes)."""
    sizes: dict[int, list[bytes]] = {}

    def encode(q: int) -> int:
        if q not in sizes:
            sizes[q] = [_jpeg(p, q) for p in planes]
        return sum(len(b) for b in sizes[q])

    lo, hi = 5, 98
    if encode(hi) <= budget_bytes:
        best = hi
    else:
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if encode(mid) <= budget_bytes:
                lo = mid
            else:
                hi = mid
        best = lo
        encode(best)
    decoded = tuple(cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_GRAYSCALE)
                    for b in sizes[best])
    return decoded, best, sum(len(b) for b in sizes[best])


def dv_codec(bgr: U8, model: DvCameraModel) -> tuple[U8, DvFrameStats]:
    """A frame (H, W, 3) uint8 BGR through 4:2:0 chroma and DV-rate DCT compression."""
    h, w = bgr.shape[:2]
    y, cr, cb = chroma_subsample(cv2.cvtColor(bgr, cv2.COLOR_BGR2YCrCb), model.interlaced)
    budget = model.frame_budget_bytes(w, h)
    (y2, cr2, cb2), quality, nbytes = dct_compress((y, cr, cb), budget)
    out = cv2.cvtColor(chroma_upsample(y2, cr2, cb2, model.interlaced), cv2.COLOR_YCrCb2BGR)
    return out, DvFrameStats(quality=quality, bytes=nbytes, budget_bytes=budget)


# -------------------------------------------------------------------------- the whole camera

#: renders the exact radiance (H, W, 3) float32 of a camera at a time
RadianceFn = Callable[[PinholeCamera, float], F32]


def capture(render: RadianceFn, camera: PinholeCamera, time_s: float, model: DvCameraModel,
            response: CameraResponse, rng: np.random.Generator | None, *,
            first: F32 | None = None) -> tuple[U8, DvFrameStats]:
    """One DV frame of ``camera`` at ``time_s``: fields rendered at t and t + field_dt_s,
    defocus, sensor (noise from ``rng``; None: no noise), 4:2:0 and DCT.

    ``first``: the full-frame radiance at ``time_s`` when the caller has it already (a
    ground-truth render); its first-field rows are used and only the second field is
    rendered.
    """
    h = camera.height
    if model.interlaced:
        p = FIRST_FIELD_PARITY
        f1 = first[p::2] if first is not None else render(field_camera(camera, p), time_s)
        f2 = render(field_camera(camera, 1 - p), time_s + model.field_dt_s)
        frame = interleave_fields(f1, f2, h)
    else:
        frame = first if first is not None else render(camera, time_s)
    frame = defocus(np.asarray(frame, dtype=np.float32), model.defocus_sigma_px,
                    model.interlaced)
    return dv_codec(expose(frame, response, model, rng), model)


def write_dv_file(frames: Sequence[U8], path: str | Path, *, ffmpeg: str | None = None) -> Path:
    """Encode BGR frames (each 576 x 720 x 3 uint8) as a DV-PAL file (25 fps, 4:2:0,
    interlaced DCT, bottom field first) with FFmpeg's DV encoder; returns the path."""
    exe = ffmpeg or shutil.which("ffmpeg")
    if exe is None:
        raise DeviceError("ffmpeg is needed to write a DV file and was not found on PATH; "
                          "install it (Debian: apt install ffmpeg)")
    for i, f in enumerate(frames):
        if f.shape != (576, 720, 3) or f.dtype != np.uint8:
            raise ConfigError(f"frame {i} is {f.shape} {f.dtype}; DV-PAL needs 576 x 720 x 3 "
                              "uint8", key="frames", hint="render at --size 720x576")
    out = Path(path)
    cmd = [exe, "-hide_banner", "-loglevel", "error", "-nostdin", "-y", "-f", "rawvideo",
           "-pix_fmt", "bgr24", "-s", "720x576", "-r", "25", "-i", "pipe:0",
           "-vf", "setfield=bff", "-c:v", "dvvideo", "-pix_fmt", "yuv420p",
           "-flags", "+ilme+ildct", "-top", "0", "-f", "dv", str(out)]
    data = b"".join(np.ascontiguousarray(f).tobytes() for f in frames)
    res = subprocess.run(cmd, input=data, capture_output=True, check=False)
    if res.returncode != 0:
        raise DeviceError(f"ffmpeg could not write the DV file {out}: "
                          f"{res.stderr.decode(errors='replace').strip()[:300]}")
    return out
