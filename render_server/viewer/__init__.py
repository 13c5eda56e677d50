"""Viewers (pipeline step 10's output side): window or headless, one base class, plus the HUD.

:func:`open_viewer` is the one place the backend is chosen. The backends are imported there,
lazily (a headless server never loads glfw), and they import the base class, never this
package's choice back.
"""

from render_server.viewer.base import Frame, Viewer, ViewerConfig, ViewerEvent
from render_server.viewer.hud import HudOverlay, HudState, draw_hud_rgba


def open_viewer(config: ViewerConfig, *, headless: bool) -> Viewer:
    """The viewer for ``config``: :class:`HeadlessViewer` (EGL, offscreen) when
    ``headless``, else :class:`WindowViewer` (glfw)."""
    if headless:
        from render_server.viewer.headless import HeadlessViewer
        return HeadlessViewer(config)
    from render_server.viewer.window import WindowViewer
    return WindowViewer(config)


__all__ = ["Frame", "HudOverlay", "HudState", "Viewer", "ViewerConfig", "ViewerEvent",
           "draw_hud_rgba", "open_viewer"]
