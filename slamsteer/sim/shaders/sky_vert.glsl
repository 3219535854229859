// Sky pass: one screen-covering triangle per tile at the far plane (depth test LEQUAL keeps it
// behind everything drawn). The viewing ray is affine in the pixel, so it is computed per vertex.
uniform int u_tile_offset;
uniform int u_tiles_total;
uniform int u_width;
uniform int u_first_instance;           // camera of instance 0 within this chunk
uniform mat3 u_world_from_cam_rot[MAX_TILES];
uniform vec4 u_intrinsics;              // fx, fy, cx, cy (OpenCV pixels) of every tile
out vec3 v_dir;                         // world direction of the pixel's ray (not unit)
flat out int v_tile;
flat out uint v_stream;

void main() {
    vec2 p = vec2(float((gl_VertexID & 1) * 4 - 1), float((gl_VertexID & 2) * 2 - 1));
    int b = gl_InstanceID + u_first_instance;
    vec4 k = u_intrinsics;
    // OpenCV pixel of this corner: window (p + 1) / 2 * size, pixel centres at +0.5
    vec2 uv = (p + 1.0) * 0.5 * vec2(float(u_width), float(u_tile_height)) - 0.5;
    v_dir = u_world_from_cam_rot[b] * vec3((uv.x - k.z) / k.x, (uv.y - k.w) / k.y, 1.0);
    vec4 c = vec4(p, 1.0, 1.0);
    gl_ClipDistance[0] = c.w + c.y;
    gl_ClipDistance[1] = c.w - c.y;
    int tile = b + u_tile_offset;
    c.y = (c.y + c.w * (1.0 + 2.0 * float(tile))) / float(u_tiles_total) - c.w;
    gl_Position = c;
    v_tile = tile;
    v_stream = u_streams[tile];
}
