// One mesh, many views: instance i of a draw is view (u_first_view + i) of the atlas.
// The per-view clip matrix already maps the view into its horizontal band of the atlas; the two
// clip distances cut everything outside that band (an emulated per-view viewport, so that a whole
// batch of views of one mesh is a single instanced draw call).
// MAX_VIEWS and (optionally) DEPTH_ONLY are #defined by the Python side.

struct View {
    mat4 clip_from_object;   // atlas projection @ TCO (metres, OpenCV camera axes)
    vec4 band_planes[2];     // clip distances >= 0 inside the view's band
    vec4 normal_rows[3];     // rows of (Panda eye axes) @ inverse-transpose(R_CO)
};

layout(std140, row_major) uniform Views {
    View views[MAX_VIEWS];
};

uniform int u_first_view;

layout(location = 0) in vec3 a_position;
#ifndef DEPTH_ONLY
layout(location = 1) in vec3 a_normal;
layout(location = 2) in vec4 a_color;
layout(location = 3) in vec2 a_uv;

out vec3 v_normal_panda;
out vec4 v_color;
out vec2 v_uv;
#endif


void main() {
    View view = views[u_first_view + gl_InstanceID];
    vec4 p = vec4(a_position, 1.0);
    gl_Position = view.clip_from_object * p;
    gl_ClipDistance[0] = dot(view.band_planes[0], p);
    gl_ClipDistance[1] = dot(view.band_planes[1], p);
#ifndef DEPTH_ONLY
    vec3 n = vec3(dot(view.normal_rows[0].xyz, a_normal),
                  dot(view.normal_rows[1].xyz, a_normal),
                  dot(view.normal_rows[2].xyz, a_normal));
    // Panda's generated shader normalises the eye normal per vertex and again per fragment.
    v_normal_panda = normalize(n);
    v_color = a_color;
    v_uv = a_uv;
#endif
}
