#version 330 core
in vec2 v_uv;
out vec4 f_color;
uniform sampler2D u_plate;  // RGB8 uploaded from BGR rows, top row first
void main() {
    f_color = vec4(texture(u_plate, v_uv).bgr, 1.0);
}
