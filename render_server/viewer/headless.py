"""Headless viewer: EGL offscreen rendering, frames written as PNG and a video file.

Used by ``relief server --headless --out DIR`` and ``relief demo --headless``, by the
benchmarks and in CI. Frames go to ``DIR/frames/frame_NNNNNN.png`` (every ``png_every``-th)
and to ``DIR/video.mp4`` (mp4v) or ``DIR/video.avi`` (MJPG) when OpenCV has such a writer.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import moderngl

from common.errors import DeviceError
from render_server.viewer.base import Viewer, ViewerConfig

log = logging.getLogger(__name__)


class HeadlessViewer(Viewer):
    def __init__(self, config: ViewerConfig, ctx: moderngl.Context | None = None) -> None:
        super().__init__(config)
        self._own_ctx = ctx is None
        if ctx is None:
            try:
                ctx = moderngl.create_standalone_context(backend="egl")
            except Exception as exc:  # noqa: BLE001 - moderngl raises plain Exception
                raise DeviceError(f"cannot create a headless EGL OpenGL context ({exc})"
                                  ) from exc
        self.ctx = ctx
        self._init_gl()
        self._video: cv2.VideoWriter | None = None
        self.video_path: Path | None = None
        self.frames_written = 0
        out = config.out_dir
        if out is not None:
            Path(out).mkdir(parents=True, exist_ok=True)
            if config.png_every > 0:
                (Path(out) / "frames").mkdir(exist_ok=True)
            if config.video:
                self._open_video(Path(out))

    def _open_video(self, out: Path) -> None:
        size = (self.width, self.height)
        for name, fourcc in (("video.mp4", "mp4v"), ("video.avi", "MJPG")):
            w = cv2.VideoWriter(str(out / name), cv2.VideoWriter_fourcc(*fourcc),
                                self.config.video_fps, size)
            if w.isOpened():
                self._video, self.video_path = w, out / name
                return
            w.release()
        log.warning("no video codec available in this OpenCV build; writing PNG frames only")

    @property
    def should_close(self) -> bool:
        m = self.config.max_frames
        return self._closed or (m is not None and self.frames_shown >= m)

    def _present(self) -> None:
        out = self.config.out_dir
        if out is None:
            return
        bgr = None
        every = self.config.png_every
        if every > 0 and (self.frames_shown - 1) % every == 0:
            bgr = self.read_rgb()[..., ::-1]
            cv2.imwrite(str(Path(out) / "frames" / f"frame_{self.frames_shown - 1:06d}.png"),
                        bgr)
            self.frames_written += 1
        if self._video is not None:
            if bgr is None:
                bgr = self.read_rgb()[..., ::-1]
            self._video.write(bgr.copy())

    def _finish(self) -> None:
        if self._video is not None:
            self._video.release()
            self._video = None

    def _release_context(self) -> None:
        if self._own_ctx:
            self.ctx.release()

    def stats(self) -> dict[str, object]:
        return {**super().stats(), "frames_written": self.frames_written,
                "video": str(self.video_path) if self.video_path else None}
