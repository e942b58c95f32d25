// RGB (ambient white light = the surface colour), official normals encoding and metric depth,
// written to three colour attachments in one pass.

#ifndef DEPTH_ONLY
in vec3 v_normal_panda;
in vec4 v_color;
in vec2 v_uv;

uniform bool u_use_texture;
uniform sampler2D u_texture;

layout(location = 0) out vec4 out_rgb;
layout(location = 1) out vec4 out_normals;
#endif
layout(location = 2) out float out_depth;

#ifndef DEPTH_ONLY
// Texel k of the official 32-level ramp (make_rgb_texture_normal_map(32)): floor(k * 255 / 32),
// k taken modulo 32 (REPEAT wrap).
float ramp_texel(float k) {
    return floor(mod(k, 32.0) * 255.0 / 32.0);
}

// One component of the unit Panda-eye normal used as a texture coordinate into the ramp, with
// linear filtering: t = frac(c) * 32 - 0.5 between texels floor(t) and floor(t) + 1. Official
// llvmpipe filtered only R and G linearly and took the nearest texel for B; a GPU filters all three,
// so all three are filtered linearly here. Returns round(value) / 255 so that the 8-bit attachment
// stores exactly round(value).
float encode_component(float c) {
    float t = fract(c) * 32.0 - 0.5;
    float k = floor(t);
    float value = mix(ramp_texel(k), ramp_texel(k + 1.0), t - k);
    return floor(value + 0.5) / 255.0;
}
#endif

void main() {
#ifndef DEPTH_ONLY
    vec3 color = u_use_texture ? texture(u_texture, v_uv).rgb * v_color.rgb : v_color.rgb;
    out_rgb = vec4(clamp(color, 0.0, 1.0), 1.0);   // saturate(ambient (1,1,1) * colour)
    vec3 n = normalize(v_normal_panda);
    out_normals = vec4(encode_component(n.x), encode_component(n.y), encode_component(n.z), 1.0);
#endif
    // Metric z (not ray length): the clip w of our projection is the camera z, gl_FragCoord.w = 1/w.
    out_depth = 1.0 / gl_FragCoord.w;
}
