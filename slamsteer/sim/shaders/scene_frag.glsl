// Geometry pass: textured, lit, wet, hazy surfaces. Ground quads carry v_mat 254 (road level)
// and 255 (kerb level) and sample the top-down ground raster.
in vec3 v_world;
in vec3 v_normal;
in vec2 v_uv;
in vec3 v_color;
flat in int v_mat;
flat in int v_style;
flat in int v_tile;

uniform vec3 u_cam_pos[MAX_TILES];
uniform sampler2D u_ground_albedo;   // rgb albedo (sRGB), a = sealed (wet-able) mask
uniform sampler2D u_ground_id;       // r = material / 255, g = raised (kerb level), nearest
uniform vec2 u_ground_origin;
uniform vec2 u_ground_size;          // metres covered by the raster (x, y)
uniform ivec2 u_ground_texels;
uniform int u_layer_base[16];
uniform int u_layer_count[16];
uniform vec2 u_layer_scale[LAYER_COUNT];
uniform int u_puddle_layer;
uniform int u_facade_ground_offset;
uniform float u_ground_floor_height;
uniform float u_wetness;
uniform float u_puddles;
uniform float u_fog_density;
uniform vec3 u_fog_color;
uniform float u_exposure;
uniform int u_tile_offset;
uniform sampler2DShadow u_shadow;
uniform mat4 u_shadow_from_world;
uniform float u_shadow_on;
uniform float u_shadow_bias;   // depth-range units

layout(location = 0) out vec4 out_color;
layout(location = 1) out float out_material;

float sun_visibility(vec3 p, vec3 n) {
    if (u_shadow_on < 0.5) return 1.0;
    vec4 s = u_shadow_from_world * vec4(p + n * 0.05, 1.0);
    vec3 q = s.xyz * 0.5 + 0.5;
    if (any(lessThan(q.xy, vec2(0.0))) || any(greaterThan(q.xy, vec2(1.0)))) return 1.0;
    return texture(u_shadow, vec3(q.xy, q.z - u_shadow_bias));
}

// PASS 0: standing mesh; PASS 1: ground depth prepass (picks the visible level per pixel, the
// only shader with discard, so that the others keep llvmpipe's early depth test); PASS 2: ground
// colour with depth test EQUAL (each visible ground pixel shaded once).
void main() {
#if PASS == 1
    {
        vec2 st1 = (v_world.xy - u_ground_origin) / u_ground_size;
        ivec2 texel1 = ivec2(floor(st1 * vec2(u_ground_texels)));
        if (any(lessThan(texel1, ivec2(0))) || any(greaterThanEqual(texel1, u_ground_texels))) discard;
        bool raised1 = texelFetch(u_ground_id, texel1, 0).g > 0.5;
        if (raised1 != (v_mat == 255)) discard;
        out_color = vec4(0.0);
        out_material = 0.0;
        return;
    }
#endif
    vec3 cam = u_cam_pos[v_tile];
    vec3 to_cam = cam - v_world;
    float dist = length(to_cam);
    vec3 V = to_cam / dist;
    vec3 N;
    vec3 albedo;
    float sealed = 0.0;
    int mat;
    const bool ground = PASS == 2;
    if (ground) {
        vec2 st = (v_world.xy - u_ground_origin) / u_ground_size;
        ivec2 texel = clamp(ivec2(floor(st * vec2(u_ground_texels))), ivec2(0), u_ground_texels - 1);
        mat = int(texelFetch(u_ground_id, texel, 0).r * 255.0 + 0.5);
        vec4 g = texture(u_ground_albedo, st);
        int layer = u_layer_base[mat & 15];
        float detail = texture(u_tex, vec3(v_world.xy / u_layer_scale[layer], float(layer))).r;
        albedo = decode_srgb(g.rgb) * (2.0 * detail);
        sealed = g.a;
        N = vec3(0.0, 0.0, 1.0);
    } else {
        mat = v_mat;
        int m = mat & 15;
        int layer = u_layer_base[m] + v_style % u_layer_count[m];
        if (m == 6 && v_world.z < u_ground_floor_height) layer += u_facade_ground_offset;
        vec4 t = texture(u_tex, vec3(v_uv / u_layer_scale[layer], float(layer)));
        vec3 tint = mix(vec3(1.0), v_color, t.a);
        albedo = decode_srgb(t.rgb) * tint;
        N = normalize(v_normal);
        if (dot(N, V) < 0.0) N = -N;
    }
    float ndl = max(dot(N, u_sun_dir), 0.0);
    float vis = ndl > 0.0 ? sun_visibility(v_world, N) : 0.0;
    vec3 sky_avg = 0.5 * (u_sky_zenith + u_sky_horizon);
    vec3 ambient = u_ambient * mix(vec3(0.25, 0.24, 0.22), sky_avg, 0.55 + 0.45 * N.z);
    vec3 col;
    if (ground && sealed > 0.0 && u_wetness > 0.0) {
        float puddle = texture(u_tex, vec3(v_world.xy / u_layer_scale[u_puddle_layer],
                                           float(u_puddle_layer))).r;
        float wet = u_wetness * sealed * mix(0.55, 1.0, clamp(puddle * 2.0 * u_puddles, 0.0, 1.0));
        albedo *= 1.0 - 0.5 * wet;
        col = albedo * (u_sun_color * ndl * vis + ambient);
        vec3 R = reflect(-V, N);
        float ndv = max(dot(N, V), 0.0);
        float fres = 0.02 + 0.98 * pow(1.0 - ndv, 5.0);
        vec3 H = normalize(V + u_sun_dir);
        float spec = pow(max(dot(N, H), 0.0), 180.0) * 6.0;
        col += wet * (fres * sky_radiance(R, false) * 0.9 + spec * u_sun_color * vis * fres * 4.0);
    } else {
        col = albedo * (u_sun_color * ndl * vis + ambient);
    }
    float fog = 1.0 - exp(-u_fog_density * dist);
    col = mix(col, u_fog_color * (0.35 + 0.5 * u_ambient), fog);
    ivec2 pix = ivec2(gl_FragCoord.xy);
    out_color = vec4(camera_effects(encode_srgb(col * u_exposure), pix, v_tile + u_tile_offset), 1.0);
    out_material = float(mat) / 255.0;
}
