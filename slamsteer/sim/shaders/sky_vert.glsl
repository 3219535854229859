// Sky pass: one screen-covering triangle per tile at the far plane (depth test LEQUAL keeps it
// behind everything drawn).
uniform int u_tile_offset;
uniform int u_tiles_total;
flat out int v_tile;

void main() {
    vec2 p = vec2(float((gl_VertexID & 1) * 4 - 1), float((gl_VertexID & 2) * 2 - 1));
    vec4 c = vec4(p, 1.0, 1.0);
    gl_ClipDistance[0] = c.w + c.y;
    gl_ClipDistance[1] = c.w - c.y;
    float t = float(gl_InstanceID + u_tile_offset);
    c.y = (c.y + c.w * (1.0 + 2.0 * t)) / float(u_tiles_total) - c.w;
    gl_Position = c;
    v_tile = gl_InstanceID;
}
