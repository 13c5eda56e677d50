#version 330 core
// Bilinear upscale of the internal (render_scale < 1) frame into the target framebuffer:
// color filtered, depth nearest (a blend of object and background depth means nothing).
in vec2 v_uv;
out vec4 f_color;
uniform sampler2D u_frame;   // RGBA8, the internal frame, GL rows (bottom first)
uniform sampler2D u_depth;   // its depth texture, NEAREST
void main() {
    vec2 uv = vec2(v_uv.x, 1.0 - v_uv.y);   // plate.vert's v_uv runs top-down
    f_color = vec4(texture(u_frame, uv).rgb, 1.0);
    gl_FragDepth = texture(u_depth, uv).r;
}
