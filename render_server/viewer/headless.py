"""Headless viewer: EGL offscreen rendering, frames written as PNG and a video file.

Used by ``relief server --headless --out DIR`` and ``relief demo --headless``, by the
benchmarks and in CI. Frames go to ``DIR/frames/frame_NNNNNN.png`` (every ``png_every``-th)
and to ``DIR/video.mp4`` (mp4v) or ``DIR/video.avi`` (MJPG) when OpenCV has such a writer;
frames shown with ``keep=False`` go nowhere, and the numbering counts kept frames only.
"""

from __future__ import annotations

import logging
import queue
import threading
from pathlib import Path

import cv2
import moderngl

from render_server.gl import GilFreeFinish, headless_context
from render_server.viewer.base import Viewer, ViewerConfig

log = logging.getLogger(__name__)


class HeadlessViewer(Viewer):
    def __init__(self, config: ViewerConfig, ctx: moderngl.Context | None = None) -> None:
        super().__init__(config)
        self._own_ctx = ctx is None
        self.ctx = headless_context() if ctx is None else ctx
        self._init_gl()
        self._gl_finish = GilFreeFinish(self.ctx)
        # encoding PNG / video happens on a writer thread (cv2 releases the GIL), so the
        # render loop never waits for it; the bounded queue pushes back, nothing is dropped
        self._writes: queue.Queue[tuple[str, object] | None] = queue.Queue(maxsize=8)
        self._writer: threading.Thread | None = None
        self._video: cv2.VideoWriter | None = None
        self.video_path: Path | None = None
        self.frames_written = 0
        self.video_frames = 0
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

    def _present(self, keep: bool) -> None:
        out = self.config.out_dir
        if out is None or not keep:
            return
        every = self.config.png_every
        png = every > 0 and (self.frames_kept - 1) % every == 0
        if not png and self._video is None:
            return
        self._gl_finish()   # wait for the frame with the GIL released, then read it back
        bgr = self.read_rgb()[..., ::-1].copy()
        if self._writer is None:
            self._writer = threading.Thread(target=self._write_loop, name="frame-writer",
                                            daemon=True)
            self._writer.start()
        if png:
            path = Path(out) / "frames" / f"frame_{self.frames_kept - 1:06d}.png"
            self._writes.put(("png", (path, bgr)))
            self.frames_written += 1
        if self._video is not None:
            self._writes.put(("video", bgr))
            self.video_frames += 1

    def _write_loop(self) -> None:
        while True:
            item = self._writes.get()
            if item is None:
                return
            kind, data = item
            try:
                if kind == "png":
                    path, img = data  # type: ignore[misc]
                    if not cv2.imwrite(str(path), img):
                        log.error("could not write frame %s", path)
                elif self._video is not None:
                    self._video.write(data)
            except cv2.error as exc:
                log.error("frame writer: %s", exc)

    def _finish(self) -> None:
        if self._writer is not None:
            self._writes.put(None)
            self._writer.join()
            self._writer = None
        if self._video is not None:
            self._video.release()
            self._video = None

    def _release_context(self) -> None:
        if self._own_ctx:
            self.ctx.release()

    def stats(self) -> dict[str, object]:
        return {**super().stats(), "frames_written": self.frames_written,
                "video": str(self.video_path) if self.video_path else None,
                "video_frames": self.video_frames}
