#version 330
// Forward kinematics on the GPU, one vertex per joint, captured with transform feedback: the
// five outputs are the joint's five palette texels (livemocap/render/posing.py), copied into
// the palette texture afterwards. Inputs, from the pose texture:
//   0: local rotation (w, x, y, z in .xyzw), 1: local translation (xyz, metres), w = parent's
//   global index (-1: root), 2: rotation of B^-1, 3: translation of B^-1 (xyz), 4: the
//   subject's up rotation, which premultiplies its roots.
// Each joint walks its chain up to the root, composing W = W_parent * L on the left as it
// goes; a chain is at most MAX_DEPTH nodes (the bus allows 1024 per skeleton). Texels 3 and 4
// (bind position; style and parent) are static: they pass through from the palette.
#include "palette.glsl"

uniform sampler2D u_poses;
out vec4 o_skin_real;
out vec4 o_skin_dual;
out vec4 o_skin_translation;
out vec4 o_bind;
out vec4 o_style;

const int MAX_DEPTH = 1024;

// The pose texture is laid out as the palette (palette_texel).
vec4 pose_texel(int joint, int k) {
    int t = joint * TEXELS_PER_JOINT + k;
    return texelFetch(u_poses, ivec2(t % PALETTE_WIDTH, t / PALETTE_WIDTH), 0);
}

// Hamilton product of quaternions stored w, x, y, z in .xyzw.
vec4 quat_mul(vec4 a, vec4 b) {
    return vec4(a.x * b.x - dot(a.yzw, b.yzw), a.x * b.yzw + b.x * a.yzw + cross(a.yzw, b.yzw));
}

void main() {
    int g = gl_VertexID;
    vec4 q = pose_texel(g, 0);
    vec4 lt = pose_texel(g, 1);
    vec3 p = lt.xyz;
    int parent = int(lt.w);  // exact as a float below 2^24
    for (int i = 0; i < MAX_DEPTH && parent >= 0; ++i) {
        vec4 pq = pose_texel(parent, 0);
        vec4 pt = pose_texel(parent, 1);
        p = pt.xyz + quat_rotate(pq, p);
        q = quat_mul(pq, q);
        parent = int(pt.w);
    }
    vec4 up = pose_texel(g, 4);
    q = quat_mul(up, q);
    p = quat_rotate(up, p);
    // S = W * B^-1: rotation q * qi, translation p + q ti; its dual part 0.5 (0, t) r, as
    // posing.dual_quaternion() has it.
    vec4 r = quat_mul(q, pose_texel(g, 2));
    vec3 ts = p + quat_rotate(q, pose_texel(g, 3).xyz);
    o_skin_real = r;
    o_skin_dual = 0.5 * quat_mul(vec4(0.0, ts), r);
    o_skin_translation = vec4(ts, 0.0);
    o_bind = palette_texel(g, 3);
    o_style = palette_texel(g, 4);
}
