"""The viewer seam: where rendered frames go (a window, or PNG frames and a video file).

``Viewer`` is the one base class the server talks to; ``WindowViewer`` (glfw) and
``HeadlessViewer`` (EGL, offscreen) are siblings, chosen once by
``render_server.viewer.open_viewer`` (the package imports them; this base imports neither),
so the server never branches on platform. Both draw every frame into their own offscreen
framebuffer (so screenshots and headless output read the same pixels), overlay the HUD,
then present it: the window blits it to the screen, the headless viewer writes files. A
frame shown with ``keep=False`` (the server's "waiting for ..." card before every pair has
delivered) is presented but never saved: the PNGs and the video hold only the run itself.
"""

from __future__ import annotations

import abc
import logging
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import cv2
import moderngl
import numpy as np
from numpy.typing import NDArray

from common.errors import ConfigError
from render_server.viewer.hud import HudOverlay, HudState

log = logging.getLogger(__name__)

#: a frame is either an RGB image (H, W, 3) uint8 or a callback that draws into the bound fbo
Frame = NDArray[np.uint8] | Callable[[], None]


@dataclass(frozen=True)
class ViewerConfig:
    width: int = 720
    height: int = 576
    title: str = "relief"
    hud: bool = True
    vsync: bool = False
    #: headless: folder for frames/, video and screenshots (None: keep nothing)
    out_dir: Path | None = None
    png_every: int = 1           # write every n-th frame as PNG (0: none)
    video: bool = True           # headless: also write a video where a codec exists
    video_fps: float = 25.0
    max_frames: int | None = None  # headless: should_close after this many frames


@dataclass(frozen=True)
class ViewerEvent:
    """'close', 'screenshot', 'toggle_hud', or 'key' (glfw key code, action, mods)."""

    kind: str
    key: int | None = None
    action: int | None = None
    mods: int | None = None


class Viewer(abc.ABC):
    """Shows frames; owns the GL context the renderer must be created in (``ctx``)."""

    ctx: moderngl.Context

    def __init__(self, config: ViewerConfig) -> None:
        if config.width <= 0 or config.height <= 0:
            raise ConfigError(f"viewer size must be positive, got {config.width}x"
                              f"{config.height}")
        self.config = config
        self.width, self.height = config.width, config.height
        self.hud_enabled = config.hud
        self.frames_shown = 0
        self.frames_kept = 0      # shown with keep=True: what files may hold
        self.screenshots: list[Path] = []
        self._events: list[ViewerEvent] = []
        self._closed = False

    # -- set up by subclasses once ctx exists
    def _init_gl(self) -> None:
        ctx = self.ctx
        self.fbo = ctx.framebuffer(
            color_attachments=[ctx.renderbuffer((self.width, self.height), 4)],
            depth_attachment=ctx.depth_renderbuffer((self.width, self.height)))
        self._hud = HudOverlay(ctx)
        here = resources.files("render_server.viewer")
        self._img_prog = ctx.program(vertex_shader=here.joinpath("image.vert").read_text(),
                                     fragment_shader=here.joinpath("image.frag").read_text())
        self._img_vao = ctx.vertex_array(self._img_prog, [])
        self._img_tex: moderngl.Texture | None = None

    # ------------------------------------------------------------------ API
    def show(self, frame: Frame, hud: HudState | None = None, *, keep: bool = True) -> None:
        """Draw ``frame`` (image or render callback), the HUD on top, and present it;
        ``keep=False``: show it only, never write it to the PNG frames or the video."""
        if self._closed:
            raise ConfigError("viewer is closed")
        self.fbo.use()
        self.ctx.viewport = (0, 0, self.width, self.height)
        if callable(frame):
            frame()
        else:
            self._draw_image(frame)
        self.fbo.use()
        if hud is not None and self.hud_enabled:
            self._hud.draw(hud, self.width, self.height)
        self.frames_shown += 1
        self.frames_kept += int(keep)
        self._present(keep)

    def read_rgb(self) -> NDArray[np.uint8]:
        """The last shown frame (HUD included), (H, W, 3) uint8 RGB, top row first."""
        data = self.fbo.read(viewport=(0, 0, self.width, self.height), components=3)
        return np.ascontiguousarray(
            np.frombuffer(data, np.uint8).reshape(self.height, self.width, 3)[::-1])

    def screenshot(self, path: str | Path | None = None) -> Path:
        """Write the last frame as PNG (default: out_dir or cwd, numbered)."""
        if path is None:
            folder = self.config.out_dir or Path.cwd()
            path = Path(folder) / f"screenshot_{len(self.screenshots):04d}.png"
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(p), self.read_rgb()[..., ::-1]):
            raise ConfigError(f"cannot write screenshot '{p}'", hint="check the folder exists "
                              "and is writable, and the name ends in .png")
        self.screenshots.append(p)
        return p

    def poll_events(self) -> list[ViewerEvent]:
        """Events since the last call; 'screenshot' and 'toggle_hud' are handled here too."""
        self._pump()
        events, self._events = self._events, []
        for e in events:
            if e.kind == "screenshot":
                log.info("screenshot %s", self.screenshot())
            elif e.kind == "toggle_hud":
                self.hud_enabled = not self.hud_enabled
        return events

    @property
    @abc.abstractmethod
    def should_close(self) -> bool: ...

    def close(self) -> None:
        """Release GL objects and the window / files; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._finish()
        for o in (self._img_tex, self._img_vao, self._img_prog, self.fbo):
            if o is not None:
                o.release()
        self._hud.release()
        self._release_context()

    def stats(self) -> dict[str, object]:
        return {"frames_shown": self.frames_shown, "frames_kept": self.frames_kept,
                "screenshots": [str(p) for p in self.screenshots]}

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ hooks
    @abc.abstractmethod
    def _present(self, keep: bool) -> None:
        """Put the frame in ``self.fbo`` where it goes; ``keep``: files may hold it."""

    def _pump(self) -> None:
        """Collect platform events into ``self._events`` (none without a window)."""
        return None

    def _finish(self) -> None:
        """Flush files before the context goes (nothing by default)."""
        return None

    @abc.abstractmethod
    def _release_context(self) -> None: ...

    def _draw_image(self, rgb: NDArray[np.uint8]) -> None:
        img = np.ascontiguousarray(rgb, dtype=np.uint8)
        if img.ndim != 3 or img.shape[2] != 3:
            raise ConfigError(f"frame must be (H, W, 3) RGB uint8, got shape {img.shape}")
        size = (img.shape[1], img.shape[0])
        if self._img_tex is None or self._img_tex.size != size:
            if self._img_tex is not None:
                self._img_tex.release()
            self._img_tex = self.ctx.texture(size, 3)
            self._img_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self._img_tex.write(img.tobytes())
        self.ctx.disable(moderngl.DEPTH_TEST)
        self._img_tex.use(0)
        self._img_prog["u_tex"].value = 0
        self._img_vao.render(moderngl.TRIANGLES, vertices=3)

