// Object → clip space for one view (the viewport selects the view's band of the atlas).
// Optionally DEPTH_ONLY / TEXTURED are #defined by the Python side. Every varying costs llvmpipe
// per-triangle setup work, so each variant carries only the varyings it needs.

uniform mat4 u_clip_from_object;   // projection_from_K(K) @ TCO (metres, OpenCV camera axes)

layout(location = 0) in vec3 a_position;

#ifndef DEPTH_ONLY
uniform mat3 u_normal_matrix;      // Panda eye axes @ inverse-transpose(R_CO)

layout(location = 1) in vec3 a_normal;
layout(location = 2) in vec4 a_color;
out vec3 v_normal_panda;
out vec3 v_color;

#ifdef TEXTURED
layout(location = 3) in vec2 a_uv;
out vec2 v_uv;
#endif
#endif

void main() {
    gl_Position = u_clip_from_object * vec4(a_position, 1.0);
#ifndef DEPTH_ONLY
    // Panda's generated shader normalises the eye normal per vertex and again per fragment.
    v_normal_panda = normalize(u_normal_matrix * a_normal);
    v_color = a_color.rgb;
#ifdef TEXTURED
    v_uv = a_uv;
#endif
#endif
}
