"""Viewers (pipeline step 10's output side): window or headless, one base class, plus the HUD."""

from render_server.viewer.base import Frame, Viewer, ViewerConfig, ViewerEvent, open_viewer
from render_server.viewer.hud import HudOverlay, HudState, draw_hud_rgba

__all__ = ["Frame", "HudOverlay", "HudState", "Viewer", "ViewerConfig", "ViewerEvent",
           "draw_hud_rgba", "open_viewer"]
