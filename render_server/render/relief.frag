#version 330 core
// Per-pixel relief rendering in the input cameras' frusta (Policarpo et al. 2005, projective
// form). The object is the set of box points that every camera agrees lie at or behind its
// visible surface: a point X projects to pixel p = K R X + K t of camera f and is inside f's
// volume when its relief height h_f(X) = dot(X, hn) + hb is at most the stored height at p.
// Along the view ray X(t) = o + t d both p and h_f are affine in t, so a step costs one madd,
// one divide and one texel fetch per face. Linear search for the first inside sample, then
// binary refinement. Faces 0 .. u_n_facing-1 look at the object from the viewer's side; the
// others (behind it) only carve: they are tested only where the facing ones say "inside"
// (the volume no facing camera can see through, e.g. between the legs seen between two
// pairs), with their silhouette taken half a texel wide so their nearest-texel lookup never
// eats the outline the facing faces draw. The hit's color blends the faces that see it,
// weighted by the angle between the view ray and each camera's ray, fading out at grazing.
#define MAX_FACES 6
#define MAX_PLANES 36

in vec3 v_world;
out vec4 f_color;

uniform vec3 u_eye;
uniform vec3 u_box_min;
uniform vec3 u_box_max;
uniform int u_n_planes;             // the proxy polytope: dot(n, X) <= d for every plane
uniform vec4 u_planes[MAX_PLANES];
uniform mat4 u_view_proj;
// N_FACES (the number of marched faces) is #defined by the renderer, one program per
// count: constant loop bounds let the shader compiler unroll the per-face loops
uniform int u_layer[MAX_FACES];
uniform int u_n_facing;             // faces [0, u_n_facing) face the viewer
uniform mat3 u_M[MAX_FACES];        // K R
uniform vec3 u_m[MAX_FACES];        // K t
uniform vec3 u_hn[MAX_FACES];       // n / (2 e)
uniform float u_hb[MAX_FACES];      // (e - dot(c, n)) / (2 e)
uniform vec2 u_size_px[MAX_FACES];  // camera width, height
uniform vec3 u_cam_centre[MAX_FACES];
uniform vec2 u_inv_tex_size;        // 1 / texture array size (px)
uniform sampler2DArray u_height;    // R32F: height01, -1 outside silhouette, 2 unknown
uniform sampler2DArray u_color;    // RGBA8: BGR premultiplied by silhouette, A = silhouette
uniform float u_px_per_step;
uniform int u_min_steps;
uniform int u_max_steps;
uniform int u_refine_steps;
uniform float u_visible_eps;
uniform float u_edge_eps;
uniform float u_carve_margin;
uniform float u_blend_power;
uniform float u_fade_cos_zero;     // cos(view ray, camera ray) at which a face stops counting
uniform float u_fade_cos_full;     // ... and from which it counts fully

vec3 g_p0[MAX_FACES];
vec3 g_dp[MAX_FACES];
float g_h0[MAX_FACES];
float g_dh[MAX_FACES];

// height stored at the projection of X(t) into face i (the largest of the four texels
// around it when ``wide``); < -5 when the point is outside the camera's image (the camera
// does not constrain it)
float stored_height(int i, float t, bool wide, out float own) {
    vec3 p = g_p0[i] + t * g_dp[i];
    own = g_h0[i] + t * g_dh[i];
    if (p.z <= 0.0) return -9.0;
    vec2 uv = p.xy / p.z;
    ivec2 size = ivec2(u_size_px[i]);
    ivec2 px = ivec2(floor(uv + 0.5));
    if (px.x < 0 || px.y < 0 || px.x >= size.x || px.y >= size.y) return -9.0;
    if (!wide) return texelFetch(u_height, ivec3(px, u_layer[i]), 0).r;
    ivec2 q = ivec2(floor(uv));
    float h = -1.0;
    for (int k = 0; k < 4; ++k) {
        ivec2 o = clamp(q + ivec2(k & 1, k >> 1), ivec2(0), size - 1);
        h = max(h, texelFetch(u_height, ivec3(o, u_layer[i]), 0).r);
    }
    return h;
}

bool inside(float t) {
    bool constrained = false;
    for (int i = 0; i < N_FACES; ++i) {
        float own;
        bool carver = i >= u_n_facing;
        float hs = stored_height(i, t, carver, own);
        if (hs < -5.0) continue;
        if (own > hs + (carver ? u_carve_margin : 0.0)) return false;
        constrained = true;
    }
    return constrained;
}

void main() {
    vec3 d = v_world - u_eye;
    float t_out = length(d);
    d /= t_out;
    vec3 inv_d = 1.0 / (d + vec3(equal(d, vec3(0.0))) * 1e-9);
    vec3 ta = (u_box_min - u_eye) * inv_d;
    vec3 tb = (u_box_max - u_eye) * inv_d;
    vec3 tmin = min(ta, tb);
    float t_in = max(max(max(tmin.x, tmin.y), tmin.z), 0.0);
    // the ray enters the proxy where it crosses the last plane it enters through
    for (int j = 0; j < u_n_planes; ++j) {
        float nd = dot(u_planes[j].xyz, d);
        if (nd < 0.0) t_in = max(t_in, (u_planes[j].w - dot(u_planes[j].xyz, u_eye)) / nd);
    }
    if (t_in >= t_out) discard;

    float max_len = 0.0;
    for (int i = 0; i < N_FACES; ++i) {
        g_p0[i] = u_M[i] * u_eye + u_m[i];
        g_dp[i] = u_M[i] * d;
        g_h0[i] = dot(u_eye, u_hn[i]) + u_hb[i];
        g_dh[i] = dot(d, u_hn[i]);
        vec3 a = g_p0[i] + t_in * g_dp[i];
        vec3 b = g_p0[i] + t_out * g_dp[i];
        if (a.z > 0.0 && b.z > 0.0) max_len = max(max_len, length(a.xy / a.z - b.xy / b.z));
    }
    // step count from the view angle: as many steps as the ray's footprint in the input
    // images needs (grazing views cover many texels, head-on views few)
    int n_steps = clamp(int(ceil(max_len / u_px_per_step)), u_min_steps, u_max_steps);
    float dt = (t_out - t_in) / float(n_steps);

    float t_hit = -1.0;
    if (inside(t_in)) {
        t_hit = t_in;
    } else {
        float t = t_in;
        for (int k = 0; k < n_steps; ++k) {
            t += dt;
            if (inside(t)) { t_hit = t; break; }
        }
        if (t_hit < 0.0) discard;
        float lo = t_hit - dt;
        float hi = t_hit;
        for (int k = 0; k < u_refine_steps; ++k) {
            float mid = 0.5 * (lo + hi);
            if (inside(mid)) hi = mid; else lo = mid;
        }
        t_hit = hi;
    }

    vec3 X = u_eye + t_hit * d;
    // Color. A face *sees* X when the texel X projects to stores X's own height (within
    // u_visible_eps). The faces that see X blend their texels around its projection (only
    // texels of the same surface: across a depth edge they belong to another one), weighted
    // by cos^p of the angle between the view ray and the face camera's ray and by a fade
    // that goes to 0 as that angle nears grazing (u_fade_cos_full -> u_fade_cos_zero). Where
    // no face within the fade sees X, a face beyond it that does gives the color of the
    // point (a surface color, seen from far off), and where none sees it at all, the face
    // whose surface is nearest. The fragment's alpha is the best fade of any face whose
    // silhouette X lies in: an object seen only by faces at grazing angles (a lone face
    // edge-on) fades out over the background instead of smearing texture along its rays.
    vec3 acc = vec3(0.0);
    float wsum = 0.0;
    float cover = 0.0;
    vec3 seen = vec3(0.0);
    float seen_cos = -2.0;
    vec3 fallback = vec3(0.0);
    float best_gap = 1e9;
    for (int i = 0; i < N_FACES; ++i) {
        vec3 p = g_p0[i] + t_hit * g_dp[i];
        if (p.z <= 0.0) continue;
        vec2 uv = p.xy / p.z;
        ivec2 size = ivec2(u_size_px[i]);
        ivec2 pn = ivec2(floor(uv + 0.5));
        if (pn.x < 0 || pn.y < 0 || pn.x >= size.x || pn.y >= size.y) continue;
        float hn = texelFetch(u_height, ivec3(pn, u_layer[i]), 0).r;
        if (hn < -0.5 || hn > 1.5) continue;          // empty, or no depth known
        float cosv = dot(normalize(u_cam_centre[i] - X), -d);
        float fade = smoothstep(u_fade_cos_zero, u_fade_cos_full, cosv);
        cover = max(cover, fade);
        float gap = hn - (g_h0[i] + t_hit * g_dh[i]);
        if (gap < best_gap) {
            best_gap = gap;
            fallback = texelFetch(u_color, ivec3(pn, u_layer[i]), 0).bgr;
        }
        if (gap >= u_visible_eps) continue;           // the face sees a surface nearer it
        vec2 base = floor(uv);
        vec2 f = uv - base;
        ivec2 q0 = ivec2(base);
        vec3 col = vec3(0.0);
        float cw = 0.0;
        for (int k = 0; k < 4; ++k) {
            ivec2 o = ivec2(k & 1, k >> 1);
            ivec2 q = q0 + o;
            if (q.x < 0 || q.y < 0 || q.x >= size.x || q.y >= size.y) continue;
            float hq = texelFetch(u_height, ivec3(q, u_layer[i]), 0).r;
            if (hq < -0.5 || hq > 1.5 || abs(hq - hn) > u_edge_eps) continue;
            float bw = (o.x == 1 ? f.x : 1.0 - f.x) * (o.y == 1 ? f.y : 1.0 - f.y);
            col += bw * texelFetch(u_color, ivec3(q, u_layer[i]), 0).bgr;
            cw += bw;
        }
        col /= cw;                                    // cw > 0: the nearest texel counts
        if (fade > 0.0) {
            float w = pow(cosv, u_blend_power) * fade * cw * (1.0 - max(gap, 0.0) / u_visible_eps);
            acc += w * col;
            wsum += w;
        } else if (cosv > seen_cos) {
            seen_cos = cosv;
            seen = col;
        }
    }
    if (cover < 1.0 / 255.0) discard;
    vec3 color = wsum > 0.0 ? acc / wsum : (seen_cos > -1.5 ? seen : fallback);
    f_color = vec4(color, cover);
    vec4 clip = u_view_proj * vec4(X, 1.0);
    gl_FragDepth = clamp(0.5 * clip.z / clip.w + 0.5, 0.0, 1.0);
}
