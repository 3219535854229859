// Geometry pass: one instance per camera tile, tiles stacked along window y. Everything that is
// affine in the world position (the vector to the camera, shadow-map coordinates) or constant on
// a triangle (normals are per face: sun and sky light, texture layer, tint) is computed here, so
// the fragment shaders only sample and combine.
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;
in vec3 in_color;
in vec2 in_matlayer;  // Material id (ground quads: 254 road level, 255 kerb level), texture layer

uniform mat4 u_clip_from_world[MAX_TILES];
uniform vec3 u_cam_pos[MAX_TILES];
uniform int u_tile_offset;     // index of instance 0 in the framebuffer's stack of tiles
uniform int u_tiles_total;     // tiles stacked in the framebuffer
uniform int u_first_instance;  // camera of instance 0 within this chunk (per-camera culled draws)
uniform mat4 u_shadow_from_world;
uniform float u_shadow_bias;   // depth-range units
uniform vec2 u_layer_scale[LAYER_COUNT];
uniform int u_facade_ground_offset;

invariant gl_Position;  // the ground prepass and colour pass must agree bit for bit (depth EQUAL)

out vec3 v_to_cam;            // camera centre - point (world metres)
out vec4 v_shadow;            // xyz: shadow-map texture coords and biased depth; w: world z
out vec2 v_uv;                // mesh: uv in metres; ground: world xy
flat out vec3 v_sun;          // sun colour * n.l (0 when the face looks away from the sun)
flat out vec3 v_ambient;      // hemispheric sky light of the face
flat out vec3 v_tint;
flat out ivec3 v_mat_layers;  // material, layer, layer below the ground-floor height
flat out vec4 v_inv_scale;    // 1 / tile size (m) of the two layers
flat out int v_tile;          // tile in the stack
flat out uint v_stream;

void main() {
    int b = gl_InstanceID + u_first_instance;
    vec4 c = u_clip_from_world[b] * vec4(in_pos, 1.0);
    // clip to this camera's own tile, then move the tile into its rows of the stack
    gl_ClipDistance[0] = c.w + c.y;
    gl_ClipDistance[1] = c.w - c.y;
    int tile = b + u_tile_offset;
    c.y = (c.y + c.w * (1.0 + 2.0 * float(tile))) / float(u_tiles_total) - c.w;
    gl_Position = c;
    vec3 to_cam = u_cam_pos[b] - in_pos;
    v_to_cam = to_cam;
    vec3 n = in_normal;
    if (dot(n, to_cam) < 0.0) n = -n;   // the side the camera sees (faces are flat)
    vec4 s = u_shadow_from_world * vec4(in_pos + n * 0.05, 1.0);
    v_shadow = vec4(s.xyz * 0.5 + 0.5 - vec3(0.0, 0.0, u_shadow_bias), in_pos.z);
    v_uv = in_matlayer.x > 253.5 ? in_pos.xy : in_uv;
    v_sun = u_sun_color * max(dot(n, u_sun_dir), 0.0);
    vec3 sky_avg = 0.5 * (u_sky_zenith + u_sky_horizon);
    v_ambient = u_ambient * mix(vec3(0.25, 0.24, 0.22), sky_avg, 0.55 + 0.45 * n.z);
    v_tint = in_color;
    int mat = int(in_matlayer.x + 0.5);
    int layer = int(in_matlayer.y + 0.5);
    int low = (mat & 15) == 6 ? layer + u_facade_ground_offset : layer;
    v_mat_layers = ivec3(mat, layer, low);
    v_inv_scale = vec4(1.0 / u_layer_scale[layer], 1.0 / u_layer_scale[low]);
    v_tile = tile;
    v_stream = u_streams[tile];
}
