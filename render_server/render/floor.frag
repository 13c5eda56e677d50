#version 330 core
in vec3 v_world;
out vec4 f_color;
uniform vec3 u_floor_rgb;
uniform float u_tile_m;
void main() {
    ivec2 cell = ivec2(floor(v_world.xz / u_tile_m));
    float k = ((cell.x + cell.y) & 1) == 0 ? 1.0 : 0.8;
    f_color = vec4(u_floor_rgb * k, 1.0);
}
