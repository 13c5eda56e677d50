#version 330 core
// Proxy geometry: the back faces of the bounding box (one fragment per covered pixel, also
// with the eye inside the box). The fragment shader gets the ray's exit point.
in vec3 in_pos;
uniform mat4 u_view_proj;
out vec3 v_world;

void main() {
    v_world = in_pos;
    gl_Position = u_view_proj * vec4(in_pos, 1.0);
}
