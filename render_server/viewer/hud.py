"""The heads-up display: fps, per-pair latency, drops and sync state over the rendered view.

The text is drawn with cv2.putText into a small RGBA overlay that is uploaded to a texture
and alpha-blended in GL (hud.frag) only when the text changes, so the HUD costs one small
upload at most a few times a second and one textured quad per frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources

import cv2
import moderngl
import numpy as np
from numpy.typing import NDArray

#: the last HUD line: how to steer the view (render_server.input: keyboard, mouse, wheel),
#: shown on views at least HINT_MIN_WIDTH_PX wide (it is ~320 px: the HUD keeps to a corner)
STEER_HINT = "arrows/wheel orbit  PgUp/PgDn zoom  R reset  H hide"
HINT_MIN_WIDTH_PX = 640


@dataclass(frozen=True)
class HudState:
    """What the HUD shows; the server fills it from ingest and dual-buffer statistics."""

    fps: float = 0.0
    latency_ms: dict[str, float] = field(default_factory=dict)
    drops: dict[str, int] = field(default_factory=dict)
    stale: frozenset[str] = frozenset()
    sync: str = "waiting"            # e.g. 'locked', 'deadline', 'waiting'
    trigger_index: int | None = None
    extra: tuple[str, ...] = ()
    #: pairs that have not delivered a first frame yet (the server's start gate)
    waiting_for: tuple[str, ...] = ()
    #: the last line (empty: none)
    hint: str = STEER_HINT

    def lines(self, *, with_hint: bool = True) -> list[str]:
        tail = [self.hint] if self.hint and with_hint else []
        if self.waiting_for:
            return [f"waiting for {', '.join(self.waiting_for)} ...", *self.extra, *tail]
        head = f"{self.fps:5.1f} fps  sync {self.sync}"
        if self.trigger_index is not None:
            head += f"  #{self.trigger_index}"
        out = [head]
        for pair in sorted(set(self.latency_ms) | set(self.drops)):
            lat = self.latency_ms.get(pair)
            lat_s = f"{lat:5.1f} ms" if lat is not None else "   -- ms"
            flag = "  STALE" if pair in self.stale else ""
            out.append(f"{pair:<6} {lat_s}  drops {self.drops.get(pair, 0)}{flag}")
        out.extend(self.extra)
        return out + tail


def draw_hud_rgba(lines: list[str], scale: float = 0.45) -> NDArray[np.uint8]:
    """RGBA (H, W, 4) overlay with ``lines`` in white on a translucent dark panel."""
    font = cv2.FONT_HERSHEY_SIMPLEX
    sizes = [cv2.getTextSize(s, font, scale, 1)[0] for s in lines] or [(1, 1)]
    line_h = max(h for _, h in sizes) + 8
    w = max(w for w, _ in sizes) + 12
    h = line_h * len(lines) + 6
    img = np.zeros((h, w, 4), np.uint8)
    img[..., 3] = 150
    for i, s in enumerate(lines):
        cv2.putText(img, s, (6, (i + 1) * line_h), font, scale, (255, 255, 255, 255), 1,
                    cv2.LINE_AA)
    return img


class HudOverlay:
    """GL side of the HUD: caches the overlay texture and blends it at the top-left."""

    def __init__(self, ctx: moderngl.Context) -> None:
        self.ctx = ctx
        here = resources.files("render_server.viewer")
        self._prog = ctx.program(vertex_shader=here.joinpath("hud.vert").read_text(),
                                 fragment_shader=here.joinpath("hud.frag").read_text())
        self._vao = ctx.vertex_array(self._prog, [])
        self._tex: moderngl.Texture | None = None
        self._text: list[str] | None = None
        self.uploads = 0

    def draw(self, state: HudState, width: int, height: int) -> None:
        lines = state.lines(with_hint=width >= HINT_MIN_WIDTH_PX)
        if lines != self._text:
            img = draw_hud_rgba(lines)
            if self._tex is not None:
                self._tex.release()
            self._tex = self.ctx.texture((img.shape[1], img.shape[0]), 4, img.tobytes())
            self._text = lines
            self.uploads += 1
        assert self._tex is not None
        tw, th = self._tex.size
        self.ctx.disable(moderngl.DEPTH_TEST)
        self.ctx.enable(moderngl.BLEND)
        self.ctx.blend_func = moderngl.SRC_ALPHA, moderngl.ONE_MINUS_SRC_ALPHA
        self._tex.use(0)
        self._prog["u_tex"].value = 0
        # top-left corner, 8 px margin, in NDC (x0, y0, x1, y1)
        x0, y1 = -1 + 16 / width, 1 - 16 / height
        x1, y0 = x0 + 2 * tw / width, y1 - 2 * th / height
        self._prog["u_rect"].value = (x0, y0, x1, y1)
        self._vao.render(moderngl.TRIANGLE_STRIP, vertices=4)
        self.ctx.disable(moderngl.BLEND)

    def release(self) -> None:
        for o in (self._tex, self._vao, self._prog):
            if o is not None:
                o.release()
