"""Viewers: headless output files, HUD, screenshots, and window == headless under Xvfb."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.scene import BoxConfig
from render_server.render import FaceTexture, ReliefRenderer, orbit_camera
from render_server.viewer import HudState, ViewerConfig, draw_hud_rgba, open_viewer
from render_server.viewer.headless import HeadlessViewer

pytestmark = pytest.mark.gl

W, H = 96, 80
BOX = BoxConfig(centre_m=(0.0, 0.0, 0.0), size_m=(1.0, 1.0, 1.0))


def _face() -> FaceTexture:
    from common.camera import PinholeCamera
    cam = PinholeCamera.looking_at(np.array([0.0, 0.0, 3.0]), np.zeros(3), 64, 64, 30.0)
    u, v = np.meshgrid(np.arange(64.0), np.arange(64.0))
    col = np.stack([u * 4, v * 4, np.full_like(u, 128)], -1).astype(np.uint8)
    sil = (np.abs(u - 31.5) < 18) & (np.abs(v - 31.5) < 18)
    h = np.where(u < 32, 0.3 + 0.4 * v / 64, 0.8).astype(np.float32)
    return FaceTexture(cam, col, sil, h, "front", BOX)


def _render_with(viewer) -> np.ndarray:  # type: ignore[no-untyped-def]
    r = ReliefRenderer(viewer.ctx, W, H, BOX, background=(30, 60, 90))
    r.set_faces([_face()])
    view = orbit_camera(BOX, 20.0, 10.0, 3.0, W, H, 35.0)
    viewer.show(lambda: r.render(view))
    img = viewer.read_rgb()
    r.release()
    return img


def test_headless_writes_png_frames_video_and_screenshot(tmp_path: Path) -> None:
    cfg = ViewerConfig(width=W, height=H, out_dir=tmp_path, max_frames=3)
    with open_viewer(cfg, headless=True) as v:
        assert isinstance(v, HeadlessViewer)
        frames = 0
        while not v.should_close:
            img = np.zeros((H, W, 3), np.uint8)
            img[:, :, 0] = 50 * frames
            v.show(img, HudState(fps=25.0, latency_ms={"front": 12.5}, drops={"front": 2},
                                 stale=frozenset({"front"}), sync="deadline"))
            frames += 1
        shot = v.screenshot()
        stats = v.stats()
    assert frames == 3
    pngs = sorted((tmp_path / "frames").glob("*.png"))
    assert [p.name for p in pngs] == ["frame_000000.png", "frame_000001.png",
                                      "frame_000002.png"]
    last = cv2.imread(str(pngs[-1]))
    # bottom-right is the frame (R = 100), top-left carries the HUD panel
    assert tuple(last[H - 1, W - 1]) == (0, 0, 100)
    assert last[:20, :20].astype(int).sum() != last[H - 20:, W - 20:].astype(int).sum()
    assert shot.exists() and cv2.imread(str(shot)).shape == (H, W, 3)
    # OpenCV always has a video writer (its own MJPG AVI at worst), so the video is there:
    # every shown frame in order, each with the color it was shown with (lossy codec)
    assert stats["video"] is not None, "no video written"
    video = Path(str(stats["video"]))
    assert video.parent == tmp_path and video.suffix in (".mp4", ".avi")
    cap = cv2.VideoCapture(str(video))
    reds = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        assert frame.shape == (H, W, 3)
        reds.append(float(frame[H - 20:, W - 20:, 2].mean()))
    cap.release()
    assert len(reds) == 3
    np.testing.assert_allclose(reds, [0, 50, 100], atol=10)


def test_hud_lines_and_overlay() -> None:
    st = HudState(fps=24.3, latency_ms={"front": 40.0, "right": 55.5}, drops={"right": 3},
                  stale=frozenset({"right"}), sync="locked", trigger_index=17)
    lines = st.lines()
    assert lines[0].startswith(" 24.3 fps  sync locked  #17")
    assert lines[2] == "right   55.5 ms  drops 3  STALE"
    img = draw_hud_rgba(lines)
    assert img.shape[2] == 4 and img.shape[0] > 3 * 10
    assert (img[..., 0] > 200).sum() > 50  # text pixels


def test_headless_renders_relief_callback(tmp_path: Path) -> None:
    with HeadlessViewer(ViewerConfig(width=W, height=H, hud=False)) as v:
        img = _render_with(v)
    assert tuple(img[0, 0]) == (90, 60, 30)
    assert (np.abs(img.astype(int) - [90, 60, 30]).sum(axis=2) > 0).sum() > 500


@pytest.fixture()
def xvfb_display():  # type: ignore[no-untyped-def]
    exe = shutil.which("Xvfb")
    if exe is None:
        pytest.skip("Xvfb is not installed (apt-get install xvfb) - cannot open a window here")
    for num in range(120, 160):
        if not Path(f"/tmp/.X11-unix/X{num}").exists() and not Path(f"/tmp/.X{num}-lock"
                                                                    ).exists():
            break
    proc = subprocess.Popen([exe, f":{num}", "-screen", "0", "320x240x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sock = Path(f"/tmp/.X11-unix/X{num}")
    for _ in range(100):
        if sock.exists():
            break
        time.sleep(0.05)
    old = os.environ.get("DISPLAY")
    os.environ["DISPLAY"] = f":{num}"
    try:
        yield f":{num}"
    finally:
        if old is None:
            os.environ.pop("DISPLAY", None)
        else:
            os.environ["DISPLAY"] = old
        proc.terminate()
        proc.wait(timeout=10)


def window_render(out_path: str) -> None:
    """Child-process side of the window test: open the glfw window, render, save .npy."""
    from render_server.viewer.window import WindowViewer
    wv = open_viewer(ViewerConfig(width=W, height=H, hud=False, title="relief test"),
                     headless=False)
    try:
        assert isinstance(wv, WindowViewer)
        wv.capture_screen = True
        fbo_img = _render_with(wv)
        events = wv.poll_events()
        assert all(e.kind in ("key", "close") for e in events)
        assert not wv.should_close
        assert wv.last_screen_rgb is not None
        np.save(out_path, np.stack([fbo_img, wv.last_screen_rgb]))
    finally:
        wv.close()


def test_window_under_xvfb_renders_the_same_image_as_headless(xvfb_display: str,
                                                              tmp_path: Path) -> None:
    # The window runs in its own process: a GLX window context cannot be made current in
    # a process that already has this session's EGL context current (X BadAccess).
    out = tmp_path / "window.npy"
    code = ("import runpy, sys; m = runpy.run_path(sys.argv[1]); m['window_render'](sys.argv[2])")
    res = subprocess.run([sys.executable, "-c", code, __file__, str(out)], capture_output=True,
                         text=True, timeout=120, env={**os.environ, "DISPLAY": xvfb_display})
    assert res.returncode == 0, res.stderr[-2000:]
    windowed, screen = np.load(out)
    with HeadlessViewer(ViewerConfig(width=W, height=H, hud=False)) as hv:
        headless = _render_with(hv)
    assert screen.shape == (H, W, 3)
    assert (np.abs(headless.astype(int) - [90, 60, 30]).sum(axis=2) > 0).sum() > 500
    assert np.array_equal(windowed, headless)
    assert np.array_equal(screen, headless)
