"""The GPU store of the relief faces the renderer shows: textures, uploads, atomic swaps.

Up to ``MAX_FACES`` faces live in two texture arrays (BGRA color, float heights) with two
layers per face slot. A new frame of a face goes to the layer the shader is not reading,
through a pixel-buffer object orphaned to exactly the bytes of that upload, and only the
region that can differ from the layer's old content (old and new silhouette boxes) is
written; ``swap_pending`` then shows it (texture layer + camera + bounds together) at the
start of the next frame, so a frame never sees a half-updated face. The draw pass reads
``slots`` (face, bounds, layer) and binds the textures with ``use``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import moderngl
import numpy as np
from numpy.typing import NDArray

from common.errors import ConfigError
from render_server.render.face import HEIGHT_EMPTY, FaceTexture, union_rect
from render_server.render.proxy import FaceBounds, face_bounds

MAX_FACES = 6

Rect = tuple[int, int, int, int]


@dataclass
class FaceSlot:
    """One face's place in the store: its two texture layers and their upload state."""

    index: int
    face: FaceTexture
    front: int                      # which of the slot's two layers the shader reads
    pending: FaceTexture | None = None
    bounds: FaceBounds | None = None
    pending_bounds: FaceBounds | None = None
    pbo_color: moderngl.Buffer | None = None
    pbo_height: moderngl.Buffer | None = None
    uploads: int = 0
    #: per layer: the region that may hold content (None = the whole layer may)
    dirty: list[Rect | None] = field(default_factory=lambda: [None, None])

    @property
    def layer(self) -> int:
        """The texture-array layer the shader reads for this face."""
        return 2 * self.index + self.front


def region_texels(face: FaceTexture, region: Rect
                  ) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """Texels of ``region`` from the face's precomputed crop texels (empty elsewhere)."""
    cx, cy, cw, ch = face.crop if face.crop is not None else \
        (0, 0, face.camera.width, face.camera.height)
    color_c, height_c = face.crop_texels
    if region == (cx, cy, cw, ch):
        return np.ascontiguousarray(color_c), np.ascontiguousarray(height_c)
    rx, ry, rw, rh = region
    color = np.zeros((rh, rw, 4), np.uint8)
    height = np.full((rh, rw), HEIGHT_EMPTY, np.float32)
    if cw > 0 and ch > 0:
        color[cy - ry:cy - ry + ch, cx - rx:cx - rx + cw] = color_c
        height[cy - ry:cy - ry + ch, cx - rx:cx - rx + cw] = height_c
    return color, height


class FaceStore:
    """Texture arrays and pixel-buffer objects of up to ``MAX_FACES`` relief faces."""

    def __init__(self, ctx: moderngl.Context) -> None:
        self.ctx = ctx
        self.slots: list[FaceSlot] = []
        #: (width, height) of every texture layer: the largest face camera so far
        self.tex_size = (0, 0)
        self._color_tex: moderngl.TextureArray | None = None
        self._height_tex: moderngl.TextureArray | None = None

    @property
    def faces(self) -> list[FaceTexture]:
        """The faces the next frame shows (pending updates included)."""
        return [s.pending or s.face for s in self.slots]

    @property
    def uploads(self) -> int:
        return sum(s.uploads for s in self.slots)

    def set_faces(self, faces: list[FaceTexture]) -> None:
        """Replace the whole face set (1-6 faces, at most one per box face)."""
        if not 1 <= len(faces) <= MAX_FACES:
            raise ConfigError(f"the renderer takes 1-{MAX_FACES} faces, got {len(faces)}")
        names = [f.face for f in faces]
        if len(set(names)) != len(names):
            raise ConfigError(f"two relief textures for the same box face: {names}")
        w = max(f.camera.width for f in faces)
        h = max(f.camera.height for f in faces)
        self._ensure_textures(w, h)
        self.clear()
        self.slots = [FaceSlot(index=i, face=f, front=1) for i, f in enumerate(faces)]
        for slot, f in zip(self.slots, faces, strict=True):
            self._upload(slot, f)

    def update_face(self, face: FaceTexture) -> None:
        """Upload a new frame for the slot of ``face.face``; shown from the next swap.

        The upload goes to the slot's back layer through an orphaned PBO, so the texture the
        current frame reads is never written (no stall, never a half-updated face)."""
        for s in self.slots:
            if s.face.face == face.face:
                if face.camera.width > self.tex_size[0] or \
                        face.camera.height > self.tex_size[1]:
                    self.set_faces([face if f.face == face.face else f for f in self.faces])
                    return
                self._upload(s, face)
                return
        if len(self.slots) >= MAX_FACES:
            raise ConfigError(f"no slot for face '{face.face}': {MAX_FACES} faces already set")
        self.set_faces([*self.faces, face])

    def swap_pending(self) -> bool:
        """Show every pending upload (its layer, camera and bounds at once); True when
        some face changed."""
        changed = False
        for s in self.slots:
            if s.pending is not None:
                s.face = s.pending
                s.bounds = s.pending_bounds
                s.pending = None
                s.pending_bounds = None
                s.front ^= 1
                changed = True
        return changed

    def use(self, height_unit: int, color_unit: int) -> None:
        """Bind the height and color texture arrays to these texture units."""
        assert self._color_tex is not None and self._height_tex is not None
        self._height_tex.use(height_unit)
        self._color_tex.use(color_unit)

    def clear(self) -> None:
        """Forget every face and release its pixel-buffer objects (the textures stay)."""
        for s in self.slots:
            for pbo in (s.pbo_color, s.pbo_height):
                if pbo is not None:
                    pbo.release()
        self.slots = []

    def release(self) -> None:
        self.clear()
        self._release_textures()

    def _release_textures(self) -> None:
        for t in (self._color_tex, self._height_tex):
            if t is not None:
                t.release()
        self._color_tex = self._height_tex = None

    def _ensure_textures(self, w: int, h: int) -> None:
        if self._color_tex is not None and self.tex_size[0] >= w and self.tex_size[1] >= h:
            return
        self._release_textures()
        layers = 2 * MAX_FACES
        self._color_tex = self.ctx.texture_array((w, h, layers), 4, dtype="f1")
        self._color_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self._color_tex.repeat_x = self._color_tex.repeat_y = False
        self._height_tex = self.ctx.texture_array((w, h, layers), 1, dtype="f4")
        self._height_tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self.tex_size = (w, h)

    def _upload(self, slot: FaceSlot, face: FaceTexture) -> None:
        assert self._color_tex is not None and self._height_tex is not None
        back = 1 - slot.front  # the layer the shader does not read until the next swap
        layer = 2 * slot.index + back
        w, h = face.camera.width, face.camera.height
        # only what can differ from the layer's old content: old and new object regions
        region: Rect | None = (0, 0, w, h)
        old = slot.dirty[back]
        if face.crop is not None and old is not None:
            region = union_rect(old, face.crop)
        slot.dirty[back] = face.crop if face.crop is not None else (0, 0, w, h)
        if region is None:   # empty before and after: nothing to write
            slot.pending = face
            slot.pending_bounds = FaceBounds(crop=None, height_max=0.0)
            slot.uploads += 1
            return
        color, height = region_texels(face, region)
        rx, ry, rw, rh = region
        # the layer holds exactly `height` inside region and empty texels outside it
        slot.pending_bounds = face_bounds(height, (rx, ry))
        if slot.pbo_color is None:
            slot.pbo_color = self.ctx.buffer(reserve=color.nbytes, dynamic=True)
        if slot.pbo_height is None:
            slot.pbo_height = self.ctx.buffer(reserve=height.nbytes, dynamic=True)
        # orphan to exactly what this upload needs: a whole-frame buffer would be
        # reallocated (and held under the GIL) on every upload for a crop-sized write
        slot.pbo_color.orphan(color.nbytes)
        slot.pbo_color.write(color)
        slot.pbo_height.orphan(height.nbytes)
        slot.pbo_height.write(height)
        self._color_tex.write(slot.pbo_color, viewport=(rx, ry, layer, rw, rh, 1))
        self._height_tex.write(slot.pbo_height, viewport=(rx, ry, layer, rw, rh, 1))
        slot.pending = face
        slot.uploads += 1
