flat in int v_tile;
uniform mat3 u_world_from_cam_rot[MAX_TILES];
uniform vec4 u_intrinsics[MAX_TILES];   // fx, fy, cx, cy (OpenCV pixels)
uniform int u_tile_offset;
uniform vec3 u_fog_color;
uniform float u_fog_density;
uniform float u_exposure;
layout(location = 0) out vec4 out_color;
layout(location = 1) out float out_material;

void main() {
    vec4 k = u_intrinsics[v_tile];
    float u = gl_FragCoord.x - 0.5;
    float v = gl_FragCoord.y - 0.5 - float((v_tile + u_tile_offset) * u_tile_height);
    vec3 d_cam = vec3((u - k.z) / k.x, (v - k.w) / k.y, 1.0);
    vec3 d = normalize(u_world_from_cam_rot[v_tile] * d_cam);
    vec3 col = sky_radiance(d, true);
    float haze = 1.0 - exp(-u_fog_density * 600.0);
    col = mix(col, u_fog_color * (0.35 + 0.5 * u_ambient), haze * 0.85);
    ivec2 pix = ivec2(gl_FragCoord.xy);
    out_color = vec4(camera_effects(encode_srgb(col * u_exposure), pix, v_tile + u_tile_offset), 1.0);
    out_material = 0.0;
}
