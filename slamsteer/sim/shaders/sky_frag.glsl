in vec3 v_dir;
flat in int v_tile;
flat in uint v_stream;
uniform vec3 u_fog_rgb;       // haze colour (linear)
uniform float u_sky_haze;     // haze fraction toward u_fog_rgb
uniform float u_exposure;
layout(location = 0) out vec4 out_color;
#if MATERIAL
layout(location = 1) out float out_material;
#endif

void main() {
    vec3 col = mix(sky_radiance(normalize(v_dir), true), u_fog_rgb, u_sky_haze);
    out_color = vec4(camera_effects(encode_srgb(col * u_exposure), ivec2(gl_FragCoord.xy),
                                    v_tile, v_stream), 1.0);
#if MATERIAL
    out_material = 0.0;
#endif
}
