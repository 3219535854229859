// Geometry pass: textured, lit, wet, hazy surfaces. Ground quads carry material 254 (road level)
// and 255 (kerb level) and sample the top-down ground raster. Lighting terms, shadow-map
// coordinates and the vector to the camera come from the vertex shader (scene_vert.glsl).
in vec4 v_shadow;
in vec2 v_uv;
flat in vec2 v_light;
flat in vec3 v_tint;
flat in int v_mat_layer;
flat in int v_tile;
flat in uint v_stream;

uniform vec3 u_cam_pos[MAX_TILES];
uniform vec4 u_intrinsics;           // fx, fy, cx, cy (OpenCV pixels) of every tile
uniform vec4 u_floor_layer;          // facades below the ground-floor height: layer offset,
                                     // uv scale (x, y) of the ground-floor tile
uniform sampler2D u_ground_albedo;   // rgb albedo (sRGB), a = sealed (wet-able) mask
uniform sampler2D u_ground_id;       // r = material / 255, g = raised (kerb level), nearest
uniform vec2 u_ground_origin;
uniform vec2 u_ground_inv_size;      // 1 / metres covered by the raster (x, y)
uniform ivec2 u_ground_texels;
uniform vec3 u_ground_detail[16];    // per material: detail layer, 1 / tile size (x, y)
uniform int u_puddle_layer;
uniform float u_puddle_inv_scale;
uniform float u_ground_floor_height;
uniform int u_tile_offset;
uniform float u_wetness;
uniform float u_puddles;
uniform float u_fog_density;
uniform vec3 u_fog_rgb;              // haze colour (linear)
uniform float u_exposure;
uniform sampler2DShadow u_shadow;
uniform float u_shadow_on;

#if PASS != 1
layout(location = 0) out vec4 out_color;
#if MATERIAL
layout(location = 1) out float out_material;
#endif
#endif

float sun_visibility() {
    if (u_shadow_on < 0.5) return 1.0;
    vec3 q = v_shadow.xyz;
    if (any(lessThan(q.xy, vec2(0.0))) || any(greaterThan(q.xy, vec2(1.0)))) return 1.0;
    return texture(u_shadow, q);
}

// PASS 0: standing mesh; PASS 1: ground depth prepass (picks the visible level per pixel, the
// only shader with discard, so that the others keep llvmpipe's early depth test); PASS 2: ground
// colour with depth test EQUAL (each visible ground pixel shaded once).
void main() {
#if PASS == 1
    ivec2 texel1 = ivec2(floor((v_uv - u_ground_origin) * u_ground_inv_size * vec2(u_ground_texels)));
    if (any(lessThan(texel1, ivec2(0))) || any(greaterThanEqual(texel1, u_ground_texels))) discard;
    bool raised1 = texelFetch(u_ground_id, texel1, 0).g > 0.5;
    if (raised1 != ((v_mat_layer & 255) == 255)) discard;
#else
    vec3 albedo;
    int mat;
    float vis = v_light.x > 0.0 ? sun_visibility() : 0.0;
    vec3 sky_avg = 0.5 * (u_sky_zenith + u_sky_horizon);
    vec3 light = u_ambient * mix(vec3(0.25, 0.24, 0.22), sky_avg, 0.55 + 0.45 * v_light.y)
                 + u_sun_color * (v_light.x * vis);
    // distance to the camera from the depth (1 / gl_FragCoord.w) and the pixel's ray
    vec2 ray = (vec2(gl_FragCoord.x, gl_FragCoord.y - float(v_tile * u_tile_height)) - 0.5
                - u_intrinsics.zw) / u_intrinsics.xy;
    float dist = length(vec3(ray, 1.0)) / gl_FragCoord.w;
#if PASS == 2
    vec2 st = (v_uv - u_ground_origin) * u_ground_inv_size;
    ivec2 texel = clamp(ivec2(floor(st * vec2(u_ground_texels))), ivec2(0), u_ground_texels - 1);
    mat = int(texelFetch(u_ground_id, texel, 0).r * 255.0 + 0.5);
    vec4 g = texture(u_ground_albedo, st);
    vec3 dl = u_ground_detail[mat & 15];
    float detail = texture(u_tex, vec3(v_uv * dl.yz, dl.x)).r;
    albedo = decode_srgb(g.rgb) * (2.0 * detail);
    vec3 col;
    if (g.a > 0.0 && u_wetness > 0.0) {
        float puddle = texture(u_tex, vec3(v_uv * u_puddle_inv_scale, float(u_puddle_layer))).r;
        float wet = u_wetness * g.a * mix(0.55, 1.0, clamp(puddle * 2.0 * u_puddles, 0.0, 1.0));
        albedo *= 1.0 - 0.5 * wet;
        col = albedo * light;
        vec3 V = normalize(u_cam_pos[v_tile - u_tile_offset] - vec3(v_uv, v_shadow.w));
        vec3 R = vec3(-V.xy, V.z);   // reflect(-V, N) with N = +z
        float ndv = max(V.z, 0.0);
        float m5 = 1.0 - ndv;
        float m2 = m5 * m5;
        float fres = 0.02 + 0.98 * (m2 * m2 * m5);
        vec3 H = normalize(V + u_sun_dir);
        float sh = max(H.z, 0.0);
        float spec = pow(sh, 180.0) * 6.0;
        col += wet * (fres * sky_radiance(R, false) * 0.9 + spec * u_sun_color * vis * fres * 4.0);
    } else {
        col = albedo * light;
    }
#else
    mat = v_mat_layer & 255;
    int layer = v_mat_layer >> 8;
    vec2 uv = v_uv;
    if ((mat & 15) == 6 && v_shadow.w < u_ground_floor_height) {
        layer += int(u_floor_layer.x);
        uv *= u_floor_layer.yz;
    }
    vec4 t = texture(u_tex, vec3(uv, float(layer)));
    albedo = decode_srgb(t.rgb) * mix(vec3(1.0), v_tint, t.a);
    vec3 col = albedo * light;
#endif
    float fog = 1.0 - exp(-u_fog_density * dist);
    col = mix(col, u_fog_rgb, fog);
    out_color = vec4(camera_effects(encode_srgb(col * u_exposure), ivec2(gl_FragCoord.xy),
                                    v_tile, v_stream), 1.0);
#if MATERIAL
    out_material = float(mat) / 255.0;
#endif
#endif
}
