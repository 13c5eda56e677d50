"""A synthetic take as a user brings one: both cameras' raw frames as files, and a scene.

For the offline path's tests and benches: the walker rendered through one pair's *physical*
(unrectified, verged) cameras, written as two numbered PNG sequences (``left_%04d.png``,
``right_%04d.png``) or two videos, with a scene TOML whose pair reads them as frame-locked
files (``trigger=index``) and has the same rig, so every frame has exact ground truth at the
same instant (frame ``i`` is at ``start_s + i / fps``).
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np

from common.errors import ConfigError
from common.scene import SceneConfig, load_scene
from common.synthetic.groundtruth import camera_frames


def write_file_take(scene: SceneConfig, face: str, folder: Path, frames: int, *,
                    size: tuple[int, int] | None = None, look: str | None = None,
                    camera: str | None = None, start_s: float = 0.0,
                    video: str | None = None, misalign_rows: int = 0) -> Path:
    """Render ``frames`` pairs of ``face`` into ``folder`` and write ``folder/scene.toml``
    (returned), a one-pair scene reading them.

    ``video``: None writes PNG sequences; ``"mp4"`` (H.264) or ``"dv"`` (DV-PAL, interlaced,
    ``ffmpeg -target pal-dv``; 720x576 only) encodes each camera's frames as one video with
    ffmpeg, the files a user is most likely to have. ``misalign_rows``: the right camera
    mounted that many rows low (its frames' content moved down: a badly mounted rig)."""
    pair = scene.pair(face)
    if pair.rig is None:
        raise ConfigError("a synthetic file take needs the pair's simple rig", key=f"pairs.{face}")
    w, h = size or (scene.frames.width, scene.frames.height)
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(frames):
        left, right = camera_frames(scene, face, start_s + i / scene.frames.fps, size=(w, h),
                                    look=look, camera=camera)
        if misalign_rows:
            right = np.roll(right, misalign_rows, axis=0)
            right[:misalign_rows] = right[misalign_rows]
        cv2.imwrite(str(folder / f"left_{i:04d}.png"), left)
        cv2.imwrite(str(folder / f"right_{i:04d}.png"), right)
    names = {side: f"{side}_%04d.png" for side in ("left", "right")}
    if video is not None:
        names = {side: _encode(folder, side, video, scene.frames.fps) for side in names}
    r = pair.rig
    b = scene.box
    m = scene.background.matte
    key = '"auto"' if m.key == "auto" else str(list(m.key))
    text = "\n".join([
        f'name = "{scene.name}-take"', f"seed = {scene.seed}", "",
        "[box]", f"centre_m = {list(b.centre_m)}", f"size_m = {list(b.size_m)}", "",
        "[background]", f"key = {key}", f"hue_band_deg = {m.hue_band_deg}",
        f"min_saturation = {m.min_saturation}", f"min_value = {m.min_value}", "",
        "[frames]", f"width = {w}", f"height = {h}", f"fps = {scene.frames.fps}", "",
        "[trigger]", 'mode = "hardware"', f"slop_ms = {scene.trigger.slop_ms}", "",
        "[server]", 'address = "tcp://127.0.0.1:5555"',
        'trigger_address = "tcp://127.0.0.1:5556"', "",
        f"[pairs.{face}]",
        f'left = "file://{folder.resolve()}/{names["left"]}?trigger=index&pace=0"',
        f'right = "file://{folder.resolve()}/{names["right"]}?trigger=index&pace=0"',
        f"rig = {{ distance_m = {r.distance_m}, azimuth_deg = {r.azimuth_deg}, "
        f"elevation_deg = {r.elevation_deg}, verge_deg = {r.verge_deg}, fov_deg = {r.fov_deg} }}",
        f'stereo_preset = "{pair.stereo_preset}"', ""])
    path = folder / "scene.toml"
    path.write_text(text)
    load_scene(path)   # what it wrote must load
    return path


def _encode(folder: Path, side: str, kind: str, fps: float) -> str:
    """Encode ``side``'s PNG sequence in ``folder`` as one video; its file name."""
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        raise ConfigError("ffmpeg is not installed; it encodes the take's videos",
                          hint="sudo apt install ffmpeg")
    if kind == "mp4":
        name, codec = f"{side}.mp4", ["-c:v", "libx264", "-preset", "veryfast", "-crf", "12",
                                      "-pix_fmt", "yuv420p", "-bf", "0"]
    elif kind == "dv":
        name, codec = f"{side}.dv", ["-target", "pal-dv", "-flags", "+ilme+ildct"]
    else:
        raise ValueError(f"video must be 'mp4' or 'dv', got {kind!r}")
    subprocess.run([ffmpeg, "-hide_banner", "-loglevel", "error", "-y", "-framerate", f"{fps:g}",
                    "-i", str(folder / f"{side}_%04d.png"), *codec, str(folder / name)],
                   check=True, timeout=300)
    for png in folder.glob(f"{side}_*.png"):
        png.unlink()
    return name
