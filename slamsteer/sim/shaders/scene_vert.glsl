// Geometry pass: one instance per camera tile, tiles stacked along window y.
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;
in vec3 in_color;
in vec2 in_matstyle;

uniform mat4 u_clip_from_world[MAX_TILES];
uniform int u_tile_offset;     // index of instance 0 in the framebuffer's stack of tiles
uniform int u_tiles_total;     // tiles stacked in the framebuffer
uniform int u_first_instance;  // camera of instance 0 within this chunk (per-camera culled draws)

invariant gl_Position;  // the ground prepass and colour pass must agree bit for bit (depth EQUAL)

out vec3 v_world;
out vec3 v_normal;
out vec2 v_uv;
out vec3 v_color;
flat out int v_mat;
flat out int v_style;
flat out int v_tile;

void main() {
    int b = gl_InstanceID + u_first_instance;
    vec4 c = u_clip_from_world[b] * vec4(in_pos, 1.0);
    // clip to this camera's own tile, then move the tile into its rows of the stack
    gl_ClipDistance[0] = c.w + c.y;
    gl_ClipDistance[1] = c.w - c.y;
    float t = float(b + u_tile_offset);
    c.y = (c.y + c.w * (1.0 + 2.0 * t)) / float(u_tiles_total) - c.w;
    gl_Position = c;
    v_world = in_pos;
    v_normal = in_normal;
    v_uv = in_uv;
    v_color = in_color;
    v_mat = int(in_matstyle.x + 0.5);
    v_style = int(in_matstyle.y + 0.5);
    v_tile = b;
}
