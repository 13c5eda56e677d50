"""``relief export --format glb``: each face's relief as a textured mesh, one glTF per set.

Per frame set one binary glTF 2.0 file (written through ``trimesh``) with one mesh node per
pair, named after it: the relief's points (``common.points``) on a grid of every ``step``-th
pixel become vertices in world metres, neighbouring grid cells become triangles facing the
camera, textured with the pair's color crop (JPEG) at the pixels the vertices came from.
Cells with an invalid height or off the silhouette are left out, and so is a triangle that
spans more than ``max_jump_m`` of camera depth (an occlusion edge, not a surface).

The texture already holds the studio's light, so each material is ``KHR_materials_unlit``
(three.js loads it as a ``MeshBasicMaterial``, Blender's importer as an emission-style
shader: the captured colors as captured) with the fallback the extension prescribes for
viewers without it: base color factor 1, metallic 0, roughness 1 (a matte surface that
shows the texture under the viewer's light, never glTF's default of metallic 1).
"""

from __future__ import annotations

import io
import json
import struct

import cv2
import numpy as np
import trimesh
from numpy.typing import NDArray
from PIL import Image

from common.errors import CodecError
from common.export.base import Exporter, write_atomic
from common.export.take import FrameSet, PairFrame


def relief_mesh(frame: PairFrame, *, step: int = 2, max_jump_m: float = 0.05
                ) -> tuple[NDArray[np.float32], NDArray[np.int64], NDArray[np.float64],
                           tuple[int, int, int, int]]:
    """(vertices (V, 3) m, triangles (T, 3), uv (V, 2) in the crop texture, crop) of one
    pair-frame's relief; empty arrays when it has no cell."""
    pts = frame.points
    h, w = frame.camera.height, frame.camera.width
    index = np.full((h, w), -1, np.int64)
    index[pts.pixels[:, 1], pts.pixels[:, 0]] = np.arange(len(pts))
    grid = index[::step, ::step]
    a, b = grid[:-1, :-1], grid[:-1, 1:]
    c, d = grid[1:, :-1], grid[1:, 1:]
    tris = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3),
                           np.stack([b, c, d], -1).reshape(-1, 3)])
    tris = tris[np.all(tris >= 0, axis=1)]
    z = pts.depth_m[tris]
    tris = tris[(z.max(axis=1) - z.min(axis=1)) <= max_jump_m]
    used = np.unique(tris)
    remap = np.full(len(pts), -1, np.int64)
    remap[used] = np.arange(len(used))
    x0, y0, cw, ch = frame.image.crop
    px = pts.pixels[used].astype(np.float64)
    uv = np.stack([(px[:, 0] - x0 + 0.5) / max(cw, 1), 1.0 - (px[:, 1] - y0 + 0.5) / max(ch, 1)],
                  axis=-1)
    return pts.points_m[used], remap[tris], uv, (x0, y0, cw, ch)


def _texture(frame: PairFrame, crop: tuple[int, int, int, int], quality: int) -> Image.Image:
    x0, y0, cw, ch = crop
    ok, jpg = cv2.imencode(".jpg", frame.image.bgr[y0:y0 + ch, x0:x0 + cw],
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise CodecError(f"pair '{frame.pair}': JPEG encoding of the texture failed")
    return Image.open(io.BytesIO(jpg.tobytes()))   # a JPEG image: trimesh keeps it JPEG


class GlbExporter(Exporter):
    name = "glb"

    def __init__(self, *args: object, step: int = 2, max_jump_m: float = 0.05,
                 jpeg_quality: int = 90, **kw: object) -> None:
        super().__init__(*args, **kw)  # type: ignore[arg-type]
        self.step = step
        self.max_jump_m = max_jump_m
        self.jpeg_quality = jpeg_quality

    def write(self, fs: FrameSet) -> None:
        scene = trimesh.Scene()
        counts: dict[str, int] = {}
        for pair, frame in fs.frames.items():
            verts, tris, uv, crop = relief_mesh(frame, step=self.step,
                                                max_jump_m=self.max_jump_m)
            counts[pair] = int(len(tris))
            if len(tris) == 0:
                continue
            material = trimesh.visual.material.PBRMaterial(
                name=pair, baseColorTexture=_texture(frame, crop, self.jpeg_quality),
                baseColorFactor=[255, 255, 255, 255], metallicFactor=0.0,
                roughnessFactor=1.0)
            visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
            mesh = trimesh.Trimesh(vertices=verts, faces=tris, visual=visual, process=False)
            scene.add_geometry(mesh, geom_name=pair, node_name=pair)
        path = self.out / f"frame_{fs.index:06d}.glb"
        data = unlit_glb(scene.export(file_type="glb", include_normals=False)) \
            if any(counts.values()) else _empty_glb()
        write_atomic(path, data)
        self._record(fs, path, triangles=counts)

    def finish(self) -> None:
        self._write_index()


UNLIT = "KHR_materials_unlit"
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963   # bufferView.target values


def _glb(doc: dict[str, object], binary: bytes | None) -> bytes:
    """A glTF binary of a JSON document and an optional BIN chunk (both 4-byte padded)."""
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<I4s", len(text), b"JSON") + text
    if binary is not None:
        binary += b"\0" * (-len(binary) % 4)
        chunks += struct.pack("<I4s", len(binary), b"BIN\0") + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


def unlit_glb(data: bytes) -> bytes:
    """``data`` (a glTF binary) with every material marked ``KHR_materials_unlit``."""
    magic, _version, _length = struct.unpack_from("<4sII", data)
    json_len, json_type = struct.unpack_from("<I4s", data, 12)
    if magic != b"glTF" or json_type != b"JSON":
        raise CodecError("the GLB writer produced no glTF binary with a JSON chunk")
    doc = json.loads(data[20:20 + json_len])
    rest = 20 + json_len
    binary = None
    if rest + 8 <= len(data):
        bin_len, _bin_type = struct.unpack_from("<I4s", data, rest)
        binary = data[rest + 8:rest + 8 + bin_len]
    for material in doc.get("materials", []):
        material.setdefault("extensions", {})[UNLIT] = {}
    if doc.get("materials"):
        doc["extensionsUsed"] = sorted({*doc.get("extensionsUsed", []), UNLIT})
    # vertex and index views say what they hold (the validator hints where they do not)
    accessors, views = doc.get("accessors", []), doc.get("bufferViews", [])
    for mesh in doc.get("meshes", []):
        for prim in mesh.get("primitives", []):
            roles = [(a, ARRAY_BUFFER) for a in prim.get("attributes", {}).values()]
            if "indices" in prim:
                roles.append((prim["indices"], ELEMENT_ARRAY_BUFFER))
            for acc, target in roles:
                view = accessors[acc].get("bufferView")
                if view is not None:
                    views[view]["target"] = target
    return _glb(doc, binary)


def _empty_glb() -> bytes:
    """A valid glTF binary with one empty scene (a frame set where no pair saw anyone)."""
    return _glb({"asset": {"version": "2.0", "generator": "relief export"},
                 "scenes": [{"nodes": []}], "scene": 0}, None)
