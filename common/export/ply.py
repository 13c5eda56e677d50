"""``relief export --format ply``: one colored point cloud per frame set, in world metres.

Every pair's points (``common.points``: the silhouette pixels with a known relief height,
lifted to the world) fused into one binary little-endian PLY per frame set, written with
``plyfile``: vertex x, y, z float32 (metres, world y up) and red, green, blue uint8, with the
trigger index, capture instant and pairs in the header comments. MeshLab, CloudCompare,
Open3D and Blender read it as it is.
"""

from __future__ import annotations

import io

import numpy as np
from plyfile import PlyData, PlyElement

from common.export.base import Exporter, write_atomic
from common.export.take import FrameSet

VERTEX_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"),
                         ("green", "u1"), ("blue", "u1")])


def ply_bytes(points_m: np.ndarray, colors_rgb: np.ndarray, comments: list[str]) -> bytes:
    """A binary PLY of (N, 3) float32 points with (N, 3) uint8 RGB colors."""
    v = np.empty(len(points_m), VERTEX_DTYPE)
    v["x"], v["y"], v["z"] = points_m[:, 0], points_m[:, 1], points_m[:, 2]
    v["red"], v["green"], v["blue"] = colors_rgb[:, 0], colors_rgb[:, 1], colors_rgb[:, 2]
    buf = io.BytesIO()
    PlyData([PlyElement.describe(v, "vertex")], text=False, byte_order="<",
            comments=comments).write(buf)
    return buf.getvalue()


class PlyExporter(Exporter):
    name = "ply"

    def write(self, fs: FrameSet) -> None:
        pts, rgb = fs.fused_points()
        comments = [f"relief scene {self.take.scene.name}", f"trigger_index {fs.trigger_index}",
                    f"capture_ns {fs.capture_ns}", f"pairs {' '.join(fs.frames)}",
                    "units metres, world y up"]
        path = self.out / f"frame_{fs.index:06d}.ply"
        write_atomic(path, ply_bytes(pts, rgb, comments))
        self._record(fs, path, points=int(len(pts)))

    def finish(self) -> None:
        self._write_index()
