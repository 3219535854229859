// Camera effects on the whole stack of tiles: blur, contrast, rain streaks, sensor noise.
uniform sampler2D u_scene;           // sRGB colour of the geometry + sky passes
uniform float u_blur;                // radius in pixels of this image size
uniform float u_rain;
uniform float u_scale;               // image height / 512
out vec4 out_color;

float streaks(vec2 p, uint stream, float rain) {
    // p: pixel position in a 512-high reference frame. Three layers of slanted streaks: columns
    // of width cw, each cut into cells of the streak length with a random phase; a cell holds a
    // streak with probability dens. One hash per column and one per cell.
    float a = 0.0;
    const float slant = 0.2;                       // dx per dy (wind)
    float qx = p.x + slant * p.y;
    for (int k = 0; k < 3; ++k) {
        float cw = 5.0 + 4.0 * float(k);           // column width (px)
        float len = 28.0 + 30.0 * float(k);        // streak length (px)
        float dens = rain * (0.10 + 0.05 * float(k));
        float colf = qx / cw;
        float col = floor(colf);
        uint ck = hash_u(uint(int(col) + 100000) * 0x9e3779b1u ^ stream ^ uint(k) * 0x68e31da4u);
        float yoff = to_unit(ck) * len;
        float cellf = (p.y + yoff) / len;
        uint h = hash_u(uint(int(floor(cellf)) + 100000) * 0x85ebca77u ^ ck);
        if (to_unit(h) < dens) {
            float cx = 0.5 + (float(h & 0xffu) * (1.0 / 256.0) - 0.5) * 0.5;
            float dx = (fract(colf) - cx) * cw;
            float along = fract(cellf);
            float w = 0.45 + 0.35 * float(k);
            a = max(a, exp(-dx * dx / (w * w)) * sin(3.14159 * along) * (0.35 + 0.2 * float(k)));
        }
    }
    return a;
}

void main() {
    ivec2 pix = ivec2(gl_FragCoord.xy);
    int tile = pix.y / u_tile_height;
    vec2 inv_size = 1.0 / vec2(textureSize(u_scene, 0));
    vec3 c;
    if (u_blur > 0.01) {
        float y0 = float(tile * u_tile_height) + 0.5;
        float y1 = float((tile + 1) * u_tile_height) - 0.5;
        vec2 base = gl_FragCoord.xy;
        // centre 1/4 and four bilinear taps on the diagonals at radius u_blur: the per-axis
        // variance of a ring of 8 taps (0.375 u_blur^2) at half the texture reads
        c = texelFetch(u_scene, pix, 0).rgb * 0.25;
        const vec2 offs[4] = vec2[](vec2(0.7071, 0.7071), vec2(-0.7071, 0.7071),
                                    vec2(0.7071, -0.7071), vec2(-0.7071, -0.7071));
        for (int i = 0; i < 4; ++i) {
            vec2 q = base + offs[i] * u_blur;
            q.y = clamp(q.y, y0, y1);
            c += textureLod(u_scene, q * inv_size, 0.0).rgb * 0.1875;
        }
    } else {
        c = texelFetch(u_scene, pix, 0).rgb;
    }
    uint stream = u_streams[tile];
    if (u_rain > 0.0) {
        vec2 p = vec2(gl_FragCoord.x, gl_FragCoord.y - float(u_tile_height * tile)) / u_scale;
        float a = streaks(p, stream, u_rain);
        c = mix(c, vec3(0.82, 0.84, 0.88), a);
    }
    out_color = vec4(camera_effects(c, pix, tile, stream), 1.0);
}
