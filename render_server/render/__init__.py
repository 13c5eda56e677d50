"""Relief rendering (pipeline step 9): relief faces in, novel views out.

face.py: what a pair hands the renderer (``FaceTexture``); face_store.py: those faces on the
GPU; proxy.py: the geometry the rays are marched in; projection.py: camera math;
renderer.py: ``ReliefRenderer``, the draw passes. ``GilFreeFinish`` and ``offscreen_target``
are re-exported from render_server.gl for the callers that import them from here.
"""

from render_server.gl import GilFreeFinish, offscreen_target
from render_server.render.face import (
    HEIGHT_EMPTY,
    HEIGHT_UNKNOWN,
    RELIEF_FACE_NORMALS,
    FaceTexture,
    face_from_decoded,
    face_from_depth,
    face_from_points,
    height_of_points,
    orthographic_face,
)
from render_server.render.face_store import MAX_FACES
from render_server.render.projection import depth_buffer_to_z, gl_projection, orbit_camera
from render_server.render.renderer import ReliefConfig, ReliefRenderer

__all__ = ["GilFreeFinish", "HEIGHT_EMPTY", "HEIGHT_UNKNOWN", "MAX_FACES", "RELIEF_FACE_NORMALS",
           "FaceTexture",
           "ReliefConfig", "ReliefRenderer", "depth_buffer_to_z", "face_from_decoded",
           "face_from_depth",
           "face_from_points", "gl_projection", "height_of_points", "offscreen_target",
           "orbit_camera", "orthographic_face"]
