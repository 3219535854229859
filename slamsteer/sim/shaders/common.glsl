// Shared by every slamsteer shader (prepended after the #version line by render.py).
// World: z up, metres. Colours: linear RGB until encode_srgb().

uniform vec3 u_sun_dir;        // unit vector toward the sun (world)
uniform vec3 u_sun_color;      // sun colour * intensity
uniform float u_ambient;       // hemispheric sky light intensity
uniform vec3 u_sky_zenith;
uniform vec3 u_sky_horizon;
uniform float u_cloudiness;
uniform vec3 u_cloud_color;
uniform sampler2DArray u_tex;  // the texture array of textures.py
uniform int u_clouds_layer;

uint hash_u(uint x) {
    x ^= x >> 16; x *= 0x7feb352du; x ^= x >> 15; x *= 0x846ca68bu; x ^= x >> 16;
    return x;
}
uint hash3(uint a, uint b, uint c) { return hash_u(a ^ hash_u(b ^ hash_u(c))); }
float to_unit(uint h) { return float(h >> 8) * (1.0 / 16777216.0); }

// Radiance of the sky seen along unit direction d (world). Cloudy skies are flat and grey.
vec3 sky_radiance(vec3 d, bool with_sun) {
    float up = clamp(d.z, -1.0, 1.0);
    float t = sqrt(max(up, 0.0));
    vec3 clear = mix(u_sky_horizon, u_sky_zenith, t);
    float cs = max(dot(d, u_sun_dir), 0.0);
    float cs2 = cs * cs, cs8 = cs2 * cs2 * cs2 * cs2;
    float cs64 = cs8 * cs8; cs64 *= cs64; cs64 *= cs64;
    clear += u_sun_color * (0.06 * cs8 + 0.25 * cs64);
    // clouds: a tiled noise layer projected on a plane above the camera
    vec2 p = d.xy / (max(up, 0.0) + 0.12) * 0.18;
    float c = texture(u_tex, vec3(p, float(u_clouds_layer))).r;
    float cover = smoothstep(1.0 - u_cloudiness - 0.15, 1.0 - u_cloudiness + 0.35, c);
    cover = max(cover, smoothstep(0.5, 1.0, u_cloudiness));
    vec3 cloud = u_cloud_color * (0.85 + 0.3 * c) * (0.55 + 0.45 * u_ambient);
    vec3 col = mix(clear, cloud, clamp(cover, 0.0, 1.0) * (0.2 + 0.8 * t + 0.3));
    if (with_sun && cs > 0.99985) col += u_sun_color * (1.0 - cover) * 4.0;
    if (up < 0.0) col = mix(col, u_sky_horizon * 0.6, clamp(-up * 4.0, 0.0, 1.0));
    return col;
}

// Display gamma 2.0 (cheap on llvmpipe: a square root and a square instead of pow).
vec3 encode_srgb(vec3 c) { return sqrt(clamp(c, 0.0, 1.0)); }
vec3 decode_srgb(vec3 c) { return c * c; }

// Camera effects shared by the geometry/sky passes (when no post pass runs) and the post pass.
uniform float u_contrast;
uniform vec3 u_grey;       // contrast pivot (display space)
uniform float u_noise;     // sensor noise sigma in [0, 1] units; 0 = off in this pass
uniform uint u_streams[MAX_STACK];   // per tile: hash of (seed, frame, eye)
uniform int u_tile_height;           // pixels; tile t covers framebuffer rows t*H .. (t+1)*H

// c: display-space colour; pix: framebuffer pixel; tile: index in the stack; stream: the tile's
// hash of (seed, frame, eye). One hash per pixel; its two 16-bit halves make a triangle variate.
vec3 camera_effects(vec3 c, ivec2 pix, int tile, uint stream) {
    c = mix(u_grey, c, u_contrast);
    if (u_noise > 0.0) {
        uint h = hash_u((uint(pix.x) * 0x9e3779b1u) ^ (uint(pix.y - tile * u_tile_height) * 0x85ebca77u)
                        ^ (stream * 0xc2b2ae3du) ^ 0x5bd1e995u);
        float n = (float(h & 0xffffu) + float(h >> 16)) * (1.0 / 65536.0) - 1.0;
        c += n * (2.449 * u_noise);  // unit-variance triangle on [-1, 1] * sqrt(6)
    }
    return c;
}
