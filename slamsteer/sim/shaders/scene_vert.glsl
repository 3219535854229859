// Geometry pass: one instance per camera tile, tiles stacked along window y. What is affine in
// the world position (shadow-map coordinates) or constant on a face (normals are per face: the
// sun and sky terms) is computed here. The outputs are few: llvmpipe sets up every output of
// every triangle on the one thread that also runs this shader.
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;        // mesh: uv in tiles of the texture layer; ground quads: unused
in vec3 in_color;
in vec2 in_matlayer;  // Material id (ground quads: 254 road level, 255 kerb level), texture layer

uniform mat4 u_clip_from_world[MAX_TILES];
uniform vec3 u_cam_pos[MAX_TILES];
uniform int u_tile_offset;     // index of instance 0 in the framebuffer's stack of tiles
uniform int u_tiles_total;     // tiles stacked in the framebuffer
uniform int u_first_instance;  // camera of instance 0 within this chunk (per-camera culled draws)
uniform mat4 u_shadow_from_world;
uniform float u_shadow_bias;   // depth-range units

invariant gl_Position;  // the ground prepass and colour pass must agree bit for bit (depth EQUAL)

out vec4 v_shadow;            // xyz: shadow-map texture coords and biased depth; w: world z
out vec2 v_uv;                // mesh: uv in layer tiles; ground: world xy (metres)
flat out vec2 v_light;        // n.l toward the sun (0 when away), n.z of the side seen
flat out vec3 v_tint;
flat out int v_mat_layer;     // material | layer << 8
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
    vec3 n = in_normal;
    if (dot(n, u_cam_pos[b] - in_pos) < 0.0) n = -n;   // the side the camera sees (flat faces)
    vec4 s = u_shadow_from_world * vec4(in_pos + n * 0.05, 1.0);
    v_shadow = vec4(s.xyz * 0.5 + 0.5 - vec3(0.0, 0.0, u_shadow_bias), in_pos.z);
    v_uv = in_matlayer.x > 253.5 ? in_pos.xy : in_uv;
    v_light = vec2(max(dot(n, u_sun_dir), 0.0), n.z);
    v_tint = in_color;
    v_mat_layer = int(in_matlayer.x + 0.5) | (int(in_matlayer.y + 0.5) << 8);
    v_tile = tile;
    v_stream = u_streams[tile];
}
