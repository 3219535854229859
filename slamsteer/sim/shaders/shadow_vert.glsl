// Shadow map pass: depth of the standing geometry seen from the sun (orthographic).
in vec3 in_pos;
uniform mat4 u_shadow_from_world;
void main() { gl_Position = u_shadow_from_world * vec4(in_pos, 1.0); }
