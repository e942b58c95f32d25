// RGB (ambient white light = the surface colour), official normals encoding and metric depth in
// one pass, one channel per attachment (see framebuffer.py).

#ifndef DEPTH_ONLY
in vec3 v_normal_panda;
in vec3 v_color;
#ifdef TEXTURED
in vec2 v_uv;
uniform sampler2D u_texture;
#endif

layout(location = 0) out float out_r;
layout(location = 1) out float out_g;
layout(location = 2) out float out_b;
layout(location = 3) out float out_normal_r;
layout(location = 4) out float out_normal_g;
layout(location = 5) out float out_normal_b;
#endif
layout(location = 6) out float out_depth;

#ifndef DEPTH_ONLY
// Texel k of the official 32-level ramp (make_rgb_texture_normal_map(32)): floor(k * 255 / 32).
float ramp_texel(float k) {
    return floor(k * 7.96875);  // 255 / 32, exact in binary
}

// One component c of the unit Panda-eye normal used as a texture coordinate into the ramp with
// REPEAT wrap and linear filtering: t = frac(c) * 32 - 0.5 lies between texels k = floor(t) in
// [-1, 31] and k + 1, where texel -1 wraps to texel 31 (247) and texel 32 to texel 0 (0).
// Official llvmpipe filtered only R and G linearly and took the nearest texel for B; a GPU filters
// all three, so all three are filtered linearly here. Returns round(value) / 255 so that the 8-bit
// attachment stores exactly round(value).
float encode_component(float c) {
    float t = fract(c) * 32.0 - 0.5;
    float k = floor(t);
    float lo = k < 0.0 ? 247.0 : ramp_texel(k);
    float hi = k >= 31.0 ? 0.0 : ramp_texel(k + 1.0);
    return floor(mix(lo, hi, t - k) + 0.5) / 255.0;
}
#endif

void main() {
#ifndef DEPTH_ONLY
#ifdef TEXTURED
    vec3 color = texture(u_texture, v_uv).rgb * v_color;
#else
    vec3 color = v_color;
#endif
    color = clamp(color, 0.0, 1.0);   // saturate(ambient (1,1,1) * colour)
    out_r = color.r;
    out_g = color.g;
    out_b = color.b;
    vec3 n = normalize(v_normal_panda);
    out_normal_r = encode_component(n.x);
    out_normal_g = encode_component(n.y);
    out_normal_b = encode_component(n.z);
#endif
    // Metric z (not ray length): the clip w of our projection is the camera z, gl_FragCoord.w = 1/w.
    out_depth = 1.0 / gl_FragCoord.w;
}
