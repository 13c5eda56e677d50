"""The relief renderer: the server's pipeline step 9, drawing the object from any viewpoint.

``ReliefRenderer`` wires the parts together and owns the draw passes. Its faces live in a
``FaceStore`` (face_store.py: texture layers, PBO uploads, the atomic swap at the next
``render``), the proxy geometry in a ``TightProxy`` (proxy.py), the camera math in
projection.py. ``render(view_camera)`` draws into the bound framebuffer: the background
(color or plate image), an optional floor, then the back faces of the proxy (the box, or
the box cut to what the faces can see) whose fragment shader (relief.frag) ray-marches the
faces and writes true depth; with ``render_scale`` < 1 into a smaller frame that is then
upscaled. Shaders are the .glsl files next to this module, loaded with importlib.resources.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources

import moderngl
import numpy as np
from numpy.typing import NDArray

from common.camera import PinholeCamera
from common.errors import ConfigError
from common.scene import BoxConfig
from render_server.gl import GilFreeFinish, offscreen_target, release_target
from render_server.render.face import FaceTexture
from render_server.render.face_store import MAX_FACES, FaceStore
from render_server.render.projection import (
    depth_buffer_to_z,
    facing_faces,
    gl_projection,
    height_plane,
    scaled_camera,
)
from render_server.render.proxy import FaceBounds, TightProxy

#: proxy planes the shader clips rays with (box + 5 per face)
MAX_PLANES = 6 + 5 * MAX_FACES

#: box corners as sign vectors; triangles wound counter-clockwise seen from outside
_CUBE = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
_CUBE_TRIS = np.array([
    [0, 1, 3], [0, 3, 2],   # -x
    [4, 6, 7], [4, 7, 5],   # +x
    [0, 4, 5], [0, 5, 1],   # -y
    [2, 3, 7], [2, 7, 6],   # +y
    [0, 2, 6], [0, 6, 4],   # -z
    [1, 5, 7], [1, 7, 3],   # +z
], dtype=np.int32)


def load_shader(name: str) -> str:
    """Text of a .glsl file shipped next to this module."""
    return resources.files("render_server.render").joinpath(name).read_text(encoding="utf-8")


@dataclass(frozen=True)
class ReliefConfig:
    """Ray-march quality / speed knobs (defaults: the preset to use)."""

    #: linear-search step, as px the ray's segment covers in the input image it moves most
    #: in: 8 px stepped over thin limbs (the hit then lands on what lies behind them)
    px_per_step: float = 3.0
    #: 12: thin corners of a short (tight-proxy) segment are still sampled (GL test at 25 deg)
    min_steps: int = 12
    max_steps: int = 64
    refine_steps: int = 6
    #: a face sees the hit when the texel it projects to stores the hit's own height within
    #: this (height01 units, 2 e = the box depth: 0.012 = 14 mm in the 1.2 m box), its
    #: weight falling linearly with the gap; 0.03 let faces occluded by a surface 3.6 cm
    #: nearer paint it
    visible_eps: float = 0.012
    #: texels around a projection whose heights differ more than this from the nearest
    #: one's lie across a depth edge: left out of the color's bilinear filter
    edge_eps: float = 0.015
    blend_power: float = 4.0
    #: faces whose camera is more than ~87 deg from the view direction are not marched
    #: (only with ``march_all_faces`` off)
    min_facing: float = 0.05
    #: march every face, also those facing away from the viewer: their relief carves the
    #: volume the facing cameras cannot see through (the gap between the legs seen between
    #: two pairs); they never color a point they see from behind (the fade below)
    march_all_faces: bool = True
    #: a face facing away carves a point only when it lies this far (height01; 0.05 = 6 cm)
    #: in front of its surface, so mostly with its silhouette: its estimated depth, noisy
    #: where it sees the surface the viewer sees edge-on, must not eat that surface (bench
    #: render, estimated relief on a pair: 30.8 dB with 0, 32.3 with 0.05, 33.0 without
    #: carving; true relief between pairs 32.4, 32.3, 31.0)
    carve_margin: float = 0.05
    #: a face's color weight fades from full at this angle between the view ray and the
    #: face camera's ray ...
    fade_full_deg: float = 65.0
    #: ... to nothing at this one (grazing), and with it the object's alpha where no face
    #: sees it better: a lone face seen edge-on fades out instead of smearing its texture
    fade_zero_deg: float = 85.0
    near_m: float = 0.05
    far_m: float = 100.0
    floor_bgr: tuple[int, int, int] | None = None
    floor_tile_m: float = 0.5
    #: proxy geometry: "tight" = the box cut to the faces' crop frusta and height ranges
    #: (proxy.py), "box" = the whole bounding box (the reference; same image, slower)
    proxy: str = "tight"
    #: let faces that are not marched cut the proxy with their crop frustum too (they see
    #: the object inside it; removes phantom volume the marched faces cannot carve)
    carve_inactive: bool = True
    #: draw into an internal framebuffer this fraction of the output size, then upscale it
    #: bilinearly (the ray-march cost falls with the pixel count; 1.0 = draw directly, the
    #: reference the GL tests hold). 0.5 at 720x576 on llvmpipe: ~0.45x the frame time,
    #: ground-truth relief at 45 deg 32.5 dB against 32.9 dB at full size (bench render).
    #: A plate image is drawn at the internal size too (slightly blurred).
    render_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.proxy not in ("tight", "box"):
            raise ConfigError(f"ReliefConfig.proxy is '{self.proxy}'", hint="use 'tight' or 'box'")
        if not 0.0 <= self.fade_full_deg < self.fade_zero_deg <= 90.0:
            raise ConfigError(f"ReliefConfig fade angles are {self.fade_full_deg} (full) and "
                              f"{self.fade_zero_deg} (zero) deg",
                              hint="use 0 <= fade_full_deg < fade_zero_deg <= 90")
        if not 0.1 <= self.render_scale <= 1.0:
            raise ConfigError(f"ReliefConfig.render_scale is {self.render_scale}",
                              hint="use a fraction of the output size in [0.1, 1.0]")


class ReliefRenderer:
    """Relief-texture renderer for one output size.

    ``background``: BGR color tuple (0-255) or a BGR uint8 plate image (any size, stretched).
    """

    def __init__(self, ctx: moderngl.Context, width: int, height: int, box: BoxConfig,
                 background: tuple[int, int, int] | NDArray[np.uint8] = (40, 40, 40),
                 config: ReliefConfig | None = None) -> None:
        if width <= 0 or height <= 0:
            raise ConfigError(f"render size must be positive, got {width}x{height}")
        self.ctx = ctx
        self.width = width
        self.height = height
        self.box = box
        self.config = config or ReliefConfig()
        self._faces = FaceStore(ctx)
        self.frames_rendered = 0
        self._gil_free_finish = GilFreeFinish(ctx)

        # one relief program per marched-face count (N_FACES is a compile-time constant)
        self._relief_src = (load_shader("relief.vert"), load_shader("relief.frag"))
        self._progs: dict[int, tuple[moderngl.Program, moderngl.VertexArray,
                                     moderngl.VertexArray]] = {}
        c = np.asarray(box.centre_m, np.float64)
        half = np.asarray(box.size_m, np.float64) / 2
        self._box_centre = c
        verts = (c + _CUBE * half).astype("f4")
        self._box_vbo = ctx.buffer(verts.tobytes())
        self._box_ibo = ctx.buffer(_CUBE_TRIS.astype("i4").tobytes())
        # tight proxy (proxy.py): rebuilt when the shown faces or the marched set change
        self._proxy = TightProxy(c - half, c + half)
        self._proxy_vbo = ctx.buffer(reserve=256 * 36, dynamic=True)

        self._plate_prog = ctx.program(vertex_shader=load_shader("plate.vert"),
                                       fragment_shader=load_shader("plate.frag"))
        self._plate_vao = ctx.vertex_array(self._plate_prog, [])
        self._plate_tex: moderngl.Texture | None = None
        self._bg_rgb = (0.0, 0.0, 0.0)
        self.set_background(background)

        self._floor_prog = ctx.program(vertex_shader=load_shader("floor.vert"),
                                       fragment_shader=load_shader("floor.frag"))
        y0 = c[1] - half[1]
        r = 3.0 * float(max(half[0], half[2]))
        quad = np.array([[c[0] - r, y0, c[2] - r], [c[0] + r, y0, c[2] - r],
                         [c[0] - r, y0, c[2] + r], [c[0] + r, y0, c[2] + r]], "f4")
        self._floor_vbo = ctx.buffer(quad.tobytes())
        self._floor_vao = ctx.vertex_array(self._floor_prog,
                                           [(self._floor_vbo, "3f", "in_pos")])

        # render_scale < 1: draw into a smaller frame, then upscale it into the target
        s = self.config.render_scale
        self.internal_size = (max(1, round(width * s)), max(1, round(height * s)))
        self._inner: tuple[moderngl.Framebuffer, moderngl.Texture, moderngl.Texture] | None = None
        self._up_prog: moderngl.Program | None = None
        self._up_vao: moderngl.VertexArray | None = None
        if self.internal_size != (width, height):
            color = ctx.texture(self.internal_size, 4)
            color.filter = (moderngl.LINEAR, moderngl.LINEAR)
            color.repeat_x = color.repeat_y = False
            depth = ctx.depth_texture(self.internal_size)
            depth.filter = (moderngl.NEAREST, moderngl.NEAREST)
            depth.repeat_x = depth.repeat_y = False
            depth.compare_func = ""
            self._inner = (ctx.framebuffer(color_attachments=[color], depth_attachment=depth),
                           color, depth)
            self._up_prog = ctx.program(vertex_shader=load_shader("plate.vert"),
                                        fragment_shader=load_shader("upscale.frag"))
            self._up_vao = ctx.vertex_array(self._up_prog, [])

    # ------------------------------------------------------------------ inputs
    def set_background(self, background: tuple[int, int, int] | NDArray[np.uint8]) -> None:
        """A BGR color (0-255) or a BGR plate image that replaces the blue screen."""
        if isinstance(background, np.ndarray):
            img = np.ascontiguousarray(background, dtype=np.uint8)
            if img.ndim != 3 or img.shape[2] != 3:
                raise ConfigError(f"background plate must be (H, W, 3) BGR uint8, got shape "
                                  f"{img.shape}")
            if self._plate_tex is not None:
                self._plate_tex.release()
            self._plate_tex = self.ctx.texture((img.shape[1], img.shape[0]), 3, img.tobytes())
            self._plate_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        else:
            b, g, r = (float(v) / 255.0 for v in background)
            self._bg_rgb = (r, g, b)
            if self._plate_tex is not None:
                self._plate_tex.release()
                self._plate_tex = None

    @property
    def faces(self) -> list[FaceTexture]:
        """The faces the next ``render`` shows (pending updates included)."""
        return self._faces.faces

    @property
    def uploads(self) -> int:
        return self._faces.uploads

    def set_faces(self, faces: list[FaceTexture]) -> None:
        """Replace the whole face set (1-6 faces, at most one per box face)."""
        self._faces.set_faces(faces)

    def warm_up(self, faces: list[FaceTexture], view_camera: PinholeCamera) -> None:
        """Compile every relief program ``faces`` can need (1 to all of them marched) and
        draw each once, then forget the faces. Programs are built on first use and Mesa
        compiles a shader at its first draw: without this, the first frame with a new number
        of marched faces stalls the render loop for ~0.5 s on llvmpipe (a frame set backlog
        the server then has to drop). Any faces with the real cameras and sizes will do."""
        self.set_faces(faces)
        self._swap_pending()
        target = self.ctx.fbo
        scratch = None
        if target is None:   # no framebuffer bound yet (a headless viewer binds at show)
            scratch = target = offscreen_target(self.ctx, self.width, self.height)
            target.use()
        view = view_camera
        if self._inner is not None:
            self._inner[0].use()
            view = scaled_camera(view_camera, *self.internal_size)
        self.ctx.viewport = (0, 0, view.width, view.height)
        vp_bytes = gl_projection(view, self.config.near_m, self.config.far_m).T \
            .astype("f4").tobytes()
        for n in range(1, len(faces) + 1):
            self._draw_relief(view, vp_bytes, list(range(n)))
        # then frames as the server draws them: uploads through the PBOs into both layers of
        # every slot (Mesa builds shader variants per texture state at the first draw that
        # samples it: a cold second layer cost ~0.2 s on the second real frame)
        for _ in range(2):
            for face in faces:
                self.update_face(face)
            self.render(view_camera)   # the upscale and scene programs too
        self.ctx.finish()
        target.use()
        if scratch is not None:
            release_target(scratch)
        self._faces.clear()
        self._proxy.forget()

    def update_face(self, face: FaceTexture) -> None:
        """Upload a new frame for the slot of ``face.face``; shown from the next ``render``.

        The upload goes to the slot's back layer through an orphaned PBO, so the texture the
        current frame reads is never written (no stall, never a half-updated face)."""
        self._faces.update_face(face)

    def _swap_pending(self) -> None:
        if self._faces.swap_pending():
            self._proxy.invalidate()

    # ------------------------------------------------------------------ drawing
    def _set(self, prog: moderngl.Program, name: str, value: object) -> None:
        if name in prog:
            prog[name].value = value  # type: ignore[union-attr]

    def _write(self, prog: moderngl.Program, name: str, data: NDArray[np.floating]) -> None:
        if name in prog:
            prog[name].write(np.ascontiguousarray(data, dtype="f4").tobytes())  # type: ignore[union-attr]

    def active_faces(self, view_camera: PinholeCamera) -> list[int]:
        """Slots the shader marches for this view, those facing the viewer first: all of
        them (``march_all_faces``), or only the facing ones."""
        facing = self.facing_faces(view_camera)
        if not self.config.march_all_faces:
            return facing
        return facing + [i for i in range(len(self._faces.slots)) if i not in facing]

    def facing_faces(self, view_camera: PinholeCamera) -> list[int]:
        """Slots whose camera looks at the box from the viewer's side."""
        return facing_faces(view_camera.centre_m,
                            [s.face.camera.centre_m for s in self._faces.slots],
                            self._box_centre, self.config.min_facing)

    def proxy_triangles(self, active: list[int]) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
        """(T, 3, 3) world triangles of the tight proxy for the shown faces with ``active``
        marched (outward CCW; empty when the faces prove there is no object) and its
        (P, 4) face planes n . X <= d."""
        return self._proxy.triangles(self._shown(), active, self.config.carve_inactive,
                                     self._box_centre)

    def _shown(self) -> list[tuple[FaceTexture, FaceBounds | None]]:
        return [(s.face, s.bounds) for s in self._faces.slots]

    def _update_proxy(self, active: list[int]) -> None:
        tris = self._proxy.refresh(self._shown(), active, self.config.carve_inactive,
                                   self._box_centre)
        if tris is None:
            return
        data = tris.tobytes()
        if self._proxy_vbo.size < len(data):
            self._proxy_vbo.orphan(len(data))
        self._proxy_vbo.write(data)

    def render(self, view_camera: PinholeCamera) -> None:
        """Draw the scene as ``view_camera`` sees it into the bound framebuffer (viewport =
        the renderer's size); pending face uploads become visible now. With
        ``render_scale`` < 1 the scene is drawn at ``internal_size`` and upscaled into it."""
        if (view_camera.width, view_camera.height) != (self.width, self.height):
            raise ConfigError(f"view camera is {view_camera.width}x{view_camera.height}, the "
                              f"renderer draws {self.width}x{self.height}")
        if self._inner is None:
            self._draw_scene(view_camera)
            return
        assert self._up_prog is not None and self._up_vao is not None
        ctx = self.ctx
        target = ctx.fbo
        fbo, color, depth = self._inner
        fbo.use()
        self._draw_scene(scaled_camera(view_camera, *self.internal_size))
        # the upscale samples that frame: wait for it here with the GIL released, or the
        # next draw call waits inside moderngl holding it (and starves the decode threads)
        self._gil_free_finish()
        target.use()
        ctx.viewport = (0, 0, self.width, self.height)
        ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.depth_func = "1"    # always: the upscaled frame replaces color and depth
        color.use(0)
        depth.use(1)
        self._set(self._up_prog, "u_frame", 0)
        self._set(self._up_prog, "u_depth", 1)
        self._up_vao.render(moderngl.TRIANGLES, vertices=3)
        ctx.depth_func = "<"

    def _draw_scene(self, view_camera: PinholeCamera) -> None:
        self._swap_pending()
        ctx = self.ctx
        cfg = self.config
        ctx.viewport = (0, 0, view_camera.width, view_camera.height)
        ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
        ctx.depth_func = "<"
        if self._plate_tex is None:
            ctx.clear(*self._bg_rgb, 1.0, depth=1.0)
        else:
            ctx.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
            ctx.disable(moderngl.DEPTH_TEST)
            self._plate_tex.use(0)
            self._set(self._plate_prog, "u_plate", 0)
            self._plate_vao.render(moderngl.TRIANGLES, vertices=3)
        ctx.enable(moderngl.DEPTH_TEST)
        vp = gl_projection(view_camera, cfg.near_m, cfg.far_m)
        vp_bytes = vp.T.astype("f4").tobytes()  # GLSL matrices are column-major
        if cfg.floor_bgr is not None:
            self._floor_prog["u_view_proj"].write(vp_bytes)
            b, g, r = cfg.floor_bgr
            self._set(self._floor_prog, "u_floor_rgb", (r / 255, g / 255, b / 255))
            self._set(self._floor_prog, "u_tile_m", cfg.floor_tile_m)
            self._floor_vao.render(moderngl.TRIANGLE_STRIP)
        active = self.active_faces(view_camera)
        if active:
            self._draw_relief(view_camera, vp_bytes, active)
        self.frames_rendered += 1

    def _relief_program(self, n_faces: int) -> tuple[moderngl.Program, moderngl.VertexArray,
                                                     moderngl.VertexArray]:
        if n_faces not in self._progs:
            vert, frag = self._relief_src
            head, _, body = frag.partition("\n")   # the #version line stays first
            prog = self.ctx.program(vertex_shader=vert,
                                    fragment_shader=f"{head}\n#define N_FACES {n_faces}\n{body}")
            box = self.ctx.vertex_array(prog, [(self._box_vbo, "3f", "in_pos")],
                                        index_buffer=self._box_ibo)
            proxy = self.ctx.vertex_array(prog, [(self._proxy_vbo, "3f", "in_pos")])
            self._progs[n_faces] = (prog, box, proxy)
        return self._progs[n_faces]

    def _draw_relief(self, view: PinholeCamera, vp_bytes: bytes, active: list[int]) -> None:
        cfg = self.config
        n = len(active)
        # the shader takes the faces facing the viewer first (the others only carve)
        facing = set(self.facing_faces(view))
        active = [i for i in active if i in facing] + [i for i in active if i not in facing]
        n_facing = sum(i in facing for i in active)
        prog, box_vao, proxy_vao = self._relief_program(n)
        M = np.zeros((MAX_FACES, 3, 3))
        m = np.zeros((MAX_FACES, 3))
        hn = np.zeros((MAX_FACES, 3))
        hb = np.zeros(MAX_FACES)
        size = np.zeros((MAX_FACES, 2))
        centre = np.zeros((MAX_FACES, 3))
        layers = np.zeros(MAX_FACES, np.int32)
        for j, i in enumerate(active):
            s = self._faces.slots[i]
            cam, f = s.face.camera, s.face
            P = f.texel_projection
            M[j] = P[:, :3]
            m[j] = P[:, 3]
            hn[j], hb[j] = height_plane(f.normal, f.half_extent_m, self._box_centre)
            size[j] = (cam.width, cam.height)
            centre[j] = cam.centre_m
            layers[j] = s.layer
        prog["u_view_proj"].write(vp_bytes)  # type: ignore[union-attr]
        self._set(prog, "u_n_facing", n_facing)
        self._set(prog, "u_eye", tuple(view.centre_m))
        tight = cfg.proxy == "tight"
        if tight:
            self._update_proxy(active)
            if self._proxy.n_triangles == 0:
                return
        proxy = self._proxy
        planes = proxy.planes[:MAX_PLANES] if tight else proxy.box_planes
        self._set(prog, "u_n_planes", len(planes))
        self._write(prog, "u_planes", np.resize(planes, (MAX_PLANES, 4)))
        self._set(prog, "u_box_min", tuple(proxy.lo if tight else proxy.box_min))
        self._set(prog, "u_box_max", tuple(proxy.hi if tight else proxy.box_max))
        if "u_layer" in prog:
            prog["u_layer"].write(layers.astype("i4").tobytes())  # type: ignore[union-attr]
        # mat3 uniforms are column-major: write each K R transposed
        self._write(prog, "u_M", np.transpose(M, (0, 2, 1)))
        self._write(prog, "u_m", m)
        self._write(prog, "u_hn", hn)
        self._write(prog, "u_hb", hb)
        self._write(prog, "u_size_px", size)
        self._write(prog, "u_cam_centre", centre)
        tex_w, tex_h = self._faces.tex_size
        self._set(prog, "u_inv_tex_size", (1.0 / tex_w, 1.0 / tex_h))
        self._set(prog, "u_px_per_step", float(cfg.px_per_step))
        self._set(prog, "u_min_steps", int(cfg.min_steps))
        self._set(prog, "u_max_steps", int(cfg.max_steps))
        self._set(prog, "u_refine_steps", int(cfg.refine_steps))
        self._set(prog, "u_visible_eps", float(cfg.visible_eps))
        self._set(prog, "u_edge_eps", float(cfg.edge_eps))
        self._set(prog, "u_carve_margin", float(cfg.carve_margin))
        self._set(prog, "u_blend_power", float(cfg.blend_power))
        self._set(prog, "u_fade_cos_full", math.cos(math.radians(cfg.fade_full_deg)))
        self._set(prog, "u_fade_cos_zero", math.cos(math.radians(cfg.fade_zero_deg)))
        self._faces.use(height_unit=0, color_unit=1)
        self._set(prog, "u_height", 0)
        self._set(prog, "u_color", 1)
        # keep only the box's back faces: one fragment per pixel, eye may be inside the box.
        # OpenCV cameras flip both y and z against OpenGL's, so winding is preserved and the
        # outward-CCW triangles stay CCW when they face the viewer.
        self.ctx.front_face = "ccw"
        self.ctx.cull_face = "front"
        self.ctx.enable(moderngl.CULL_FACE)
        # a fragment's alpha is how well the faces see it (grazing faces fade out): blend it
        # over the background and floor already drawn (one fragment per pixel, so no order)
        self.ctx.enable(moderngl.BLEND)
        self.ctx.blend_func = moderngl.SRC_ALPHA, moderngl.ONE_MINUS_SRC_ALPHA
        if tight:
            proxy_vao.render(moderngl.TRIANGLES, vertices=3 * self._proxy.n_triangles)
        else:
            box_vao.render(moderngl.TRIANGLES)
        self.ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)

    # ------------------------------------------------------------------ read back
    def read_rgb(self, fbo: moderngl.Framebuffer | None = None) -> NDArray[np.uint8]:
        """(H, W, 3) uint8 RGB of the bound (or given) framebuffer, top row first."""
        target = fbo or self.ctx.fbo
        data = target.read(viewport=(0, 0, self.width, self.height), components=3)
        img = np.frombuffer(data, np.uint8).reshape(self.height, self.width, 3)
        return np.ascontiguousarray(img[::-1])

    def read_depth_m(self, fbo: moderngl.Framebuffer | None = None) -> NDArray[np.float64]:
        """(H, W) camera z (m) of the last render; inf where nothing was drawn."""
        target = fbo or self.ctx.fbo
        data = target.read(viewport=(0, 0, self.width, self.height), attachment=-1, components=1,
                           dtype="f4")
        d = np.frombuffer(data, np.float32).reshape(self.height, self.width)[::-1]
        return depth_buffer_to_z(d, self.config.near_m, self.config.far_m)

    def release(self) -> None:
        self._faces.release()
        for prog, box_vao, proxy_vao in self._progs.values():
            for obj in (box_vao, proxy_vao, prog):
                obj.release()
        self._progs.clear()
        for obj in (self._plate_tex, self._box_vbo, self._proxy_vbo, self._box_ibo,
                    self._floor_vao, self._floor_vbo, self._plate_vao, self._plate_prog,
                    self._floor_prog, self._up_vao, self._up_prog, *(self._inner or ())):
            if obj is not None:
                obj.release()
