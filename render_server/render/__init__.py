"""Relief rendering (pipeline step 9): relief faces in, novel views out (see renderer.py)."""

from render_server.render.face import (
    HEIGHT_EMPTY,
    HEIGHT_UNKNOWN,
    RELIEF_FACE_NORMALS,
    FaceTexture,
    face_from_depth,
    face_from_points,
    height_of_points,
    orthographic_face,
)
from render_server.render.renderer import (
    MAX_FACES,
    GilFreeFinish,
    ReliefConfig,
    ReliefRenderer,
    depth_buffer_to_z,
    gl_projection,
    offscreen_target,
    orbit_camera,
)

__all__ = ["GilFreeFinish", "HEIGHT_EMPTY", "HEIGHT_UNKNOWN", "MAX_FACES", "RELIEF_FACE_NORMALS",
           "FaceTexture",
           "ReliefConfig", "ReliefRenderer", "depth_buffer_to_z", "face_from_depth",
           "face_from_points", "gl_projection", "height_of_points", "offscreen_target",
           "orbit_camera", "orthographic_face"]
