"""GLSL sources of the previewer's AO compositing and display (OpenGL 4.3 core); the culling's are
`bake.gpu.shaders`."""
from ..gpu.shaders import CLEAR_VS

#: The G-buffer: world position relative to the scene's centre, unit normal (interpolated vertex normals),
#: baked AO (the vertices' `_AO`) and object id + 1, behind a depth test.
GBUFFER_VS = """
#version 430
in vec3 in_pos;
in vec3 in_normal;
in float in_ao;
in vec2 in_uv;
in uint in_id;
uniform mat4 mvp;
out vec3 v_pos;
out vec3 v_normal;
out float v_ao;
out vec2 v_uv;
flat out uint v_id;
void main() {
    v_pos = in_pos;
    v_normal = in_normal;
    v_ao = in_ao;
    v_uv = in_uv;
    v_id = in_id;
    gl_Position = mvp * vec4(in_pos, 1.0);
}
"""
#: Baked AO: the lightmap page (bilinear at the lightmap UV, glTF's top-left origin) where the primitive
#: has one, else the vertices' `_AO`.
GBUFFER_FS = """
#version 430
in vec3 v_pos;
in vec3 v_normal;
in float v_ao;
in vec2 v_uv;
flat in uint v_id;
layout(binding = 0) uniform sampler2D page;
uniform bool lightmapped;
layout(location = 0) out vec4 f_pos;
layout(location = 1) out vec4 f_normal;
layout(location = 2) out uint f_id;
void main() {
    float baked = lightmapped ? texture(page, v_uv).r : v_ao;
    f_pos = vec4(v_pos, baked);
    f_normal = vec4(normalize(v_normal), 0.0);
    f_id = v_id;
}
"""
#: One AO field splatted through its box's back faces (so a camera inside the box still covers it, with no
#: depth test): per pixel, the G-buffer's point in the field's grid, `bake.fields.sample`'s trilinear
#: (x, then y, then z) over texelFetch'd nodes, rgb turned to the world; the identity outside the box
#: and on the field's own object. Blended with the product (fixed-function: rgb = src.rgb dst.a +
#: dst.rgb src.a, a = src.a dst.a, `bake.fields.compose(..., "fixed")`). `scale` maps this target's
#: pixels to the G-buffer's (2: quarter resolution reads the top-left pixel of each 2 x 2).
SPLAT_VS = """
#version 430
in vec3 in_pos;
uniform mat4 mvp;
void main() { gl_Position = mvp * vec4(in_pos, 1.0); }
"""
#: What every splat's fragment shader starts with: the G-buffer, the nodes, the target; `gbuffer(p)` gives
#: the pixel's object id + 1 (0: none) and its point (relative to the centre).
_SPLAT_HEAD = """
#version 430
layout(binding = 0) uniform sampler2D gpos;
layout(binding = 1) uniform usampler2D gid;
layout(binding = 2) uniform sampler3D nodes;
uniform int scale;
layout(location = 0) out vec4 f_value;
uint gbuffer(out vec3 p) {
    ivec2 px = ivec2(gl_FragCoord.xy) * scale;
    p = texelFetch(gpos, px, 0).xyz;
    return texelFetch(gid, px, 0).r;
}
"""
SPLAT_FS = _SPLAT_HEAD + """
uniform mat4 to_grid;
uniform mat3 turn;
uniform ivec3 dims;
uniform uint own;
void main() {
    vec3 p;
    uint id = gbuffer(p);
    f_value = vec4(0.0, 0.0, 0.0, 1.0);
    if (id == 0u || id == own) return;
    vec3 g = (to_grid * vec4(p, 1.0)).xyz;
    vec3 top = vec3(dims - 1);
    if (any(lessThan(g, vec3(0.0))) || any(greaterThan(g, top))) return;
    ivec3 i0 = min(ivec3(floor(g)), dims - 2);
    vec3 f = g - vec3(i0);
    vec4 c[8];
    for (int k = 0; k < 8; k++) c[k] = texelFetch(nodes, i0 + ivec3(k & 1, (k >> 1) & 1, k >> 2), 0);
    for (int k = 0; k < 4; k++) c[k] = c[2 * k] + f.x * (c[2 * k + 1] - c[2 * k]);
    for (int k = 0; k < 2; k++) c[k] = c[2 * k] + f.y * (c[2 * k + 1] - c[2 * k]);
    vec4 a = c[0] + f.z * (c[1] - c[0]);
    f_value = vec4(turn * a.rgb, a.a);
}
"""
#: The level volume (`bake.fields.bricks.sample`), splatted like a field over its lattice's box: per pixel
#: of an object that reads it (`reads`, per object id, 4096 ids a row), the G-buffer's point on the lattice,
#: its brick through `lookup` (stored brick index + 1, 0: none, the identity), then the trilinear over that
#: brick's valid nodes (`valid`), renormalised (all invalid: the plain trilinear), in the `nodes` atlas
#: (bricks laid x fastest, `per_axis` bricks a side). World frame.
VOLUME_FS = _SPLAT_HEAD + """
layout(binding = 3) uniform usampler3D lookup;
layout(binding = 4) uniform usampler2D reads;
layout(binding = 5) uniform sampler3D valid;
uniform vec3 origin;
uniform float spacing;
uniform ivec3 brick_dims;
uniform ivec3 per_axis;
const int BRICK = %d;
void main() {
    vec3 p;
    uint id = gbuffer(p);
    f_value = vec4(0.0, 0.0, 0.0, 1.0);
    if (id == 0u || texelFetch(reads, ivec2(int(id) %% 4096, int(id) / 4096), 0).r == 0u) return;
    vec3 g = (p - origin) / spacing;
    if (any(lessThan(g, vec3(0.0))) || any(greaterThan(g, vec3(brick_dims * BRICK)))) return;
    ivec3 b = min(ivec3(floor(g / float(BRICK))), brick_dims - 1);
    int k = int(texelFetch(lookup, b, 0).r) - 1;
    if (k < 0) return;
    ivec3 base = ivec3(k %% per_axis.x, (k / per_axis.x) %% per_axis.y, k / (per_axis.x * per_axis.y)) * (BRICK + 1);
    vec3 local = g - vec3(b * BRICK);
    ivec3 i0 = min(ivec3(floor(local)), ivec3(BRICK - 1));
    vec3 f = local - vec3(i0);
    vec4 sum = vec4(0.0), plain = vec4(0.0);
    float total = 0.0;
    for (int c = 0; c < 8; c++) {
        ivec3 o = ivec3(c & 1, (c >> 1) & 1, c >> 2);
        vec3 t = mix(1.0 - f, f, vec3(o));
        float w = t.x * t.y * t.z;
        vec4 node = texelFetch(nodes, base + i0 + o, 0);
        float v = texelFetch(valid, base + i0 + o, 0).r;
        sum += w * v * node;
        total += w * v;
        plain += w * node;
    }
    f_value = total > 0.0 ? sum / total : plain;
}
"""
#: The full-resolution composite: the field product upsampled from `scale` (bilinear weights of the 4
#: nearest low-resolution samples times depth and normal agreement with this pixel: edge-aware), AO =
#: a + (2/sqrt 3) rgb.n clamped, and that times the baked AO. Outputs (composite, field term, baked).
COMPOSE_VS = CLEAR_VS
COMPOSE_FS = """
#version 430
layout(binding = 0) uniform sampler2D gpos;
layout(binding = 1) uniform sampler2D gnormal;
layout(binding = 2) uniform usampler2D gid;
layout(binding = 3) uniform sampler2D product;
uniform int scale;
uniform float depth_sigma;
layout(location = 0) out vec4 f_out;
void main() {
    ivec2 px = ivec2(gl_FragCoord.xy);
    uint id = texelFetch(gid, px, 0).r;
    if (id == 0u) { f_out = vec4(1.0, 1.0, 1.0, 0.0); return; }
    vec4 here = texelFetch(gpos, px, 0);
    vec3 n = texelFetch(gnormal, px, 0).xyz;
    vec4 a;
    if (scale == 1) a = texelFetch(product, px, 0);
    else {
        ivec2 lo_size = textureSize(product, 0);
        vec2 q = (vec2(px) + 0.5) / float(scale) - 0.5;
        ivec2 q0 = ivec2(floor(q));
        vec2 t = q - vec2(q0);
        vec4 sum = vec4(0.0);
        float wsum = 0.0;
        for (int k = 0; k < 4; k++) {
            ivec2 o = ivec2(k & 1, k >> 1);
            ivec2 s = clamp(q0 + o, ivec2(0), lo_size - 1);
            ivec2 at = s * scale;
            float w = (o.x == 1 ? t.x : 1.0 - t.x) * (o.y == 1 ? t.y : 1.0 - t.y);
            uint sid = texelFetch(gid, at, 0).r;
            vec3 sp = texelFetch(gpos, at, 0).xyz;
            vec3 sn = texelFetch(gnormal, at, 0).xyz;
            float dz = length(sp - here.xyz) / depth_sigma;
            w = w * (sid == 0u ? 0.0 : 1.0) * exp(-dz * dz) * pow(max(dot(sn, n), 0.0), 8.0) + 1e-6 * w;
            sum += w * texelFetch(product, s, 0);
            wsum += w;
        }
        a = sum / max(wsum, 1e-20);
    }
    float field = clamp(a.a + (2.0 / sqrt(3.0)) * dot(a.rgb, n), 0.0, 1.0);
    f_out = vec4(field * here.w, field, here.w, 1.0);
}
"""

#: One character ellipsoid splatted like a field (`bake.characters.field_values`): per pixel, A =
#: (-(sqrt 3 / 2) b s, 1 - a) from the 2-band table at x, and A = 0 inside. "cone" (mapping 1): the
#: tangent cone from the pixel's point, the dual quadric Q* = e e^T - B (units of the largest radius)
#: diagonalised in closed form (Smith 1961), its solid angle by `occlusion._cone_solid_angle`'s quadrature,
#: x = 1 - cos^2 of the cap of that solid angle, s its axis; "unit_sphere" (mapping 0): the talk's map
#: into the ellipsoid's unit sphere.
ELLIPSOID_FS = """
#version 430
layout(binding = 0) uniform sampler2D gpos;
layout(binding = 1) uniform usampler2D gid;
uniform vec3 centre;      // relative to the scene's centre
uniform mat3 rotation;    // columns: the axes
uniform vec3 radii;
uniform float scale;      // the largest radius
uniform mat3 quadric;     // B = R diag(r^2) R^T / scale^2
uniform int mapping;
uniform uint own;
uniform int scale_px;
uniform int table_size;
uniform vec2 table[256];
uniform float psi_c2[48];
uniform float psi_s2[48];
uniform float psi_w[48];
layout(location = 0) out vec4 f_value;

vec2 lookup(float x) {
    float g = clamp(x, 0.0, 1.0) * float(table_size - 1);
    int i = min(int(floor(g)), table_size - 2);
    float t = g - float(i);
    return table[i] + t * (table[i + 1] - table[i]);
}

float solid_angle(float tw, float tn) {
    float rho = tw > 0.0 ? sqrt(tn * (1.0 + tw) / (tw * (1.0 + tn))) : 1.0;
    float total = 0.0;
    for (int k = 0; k < 48; k++) {
        float den = psi_c2[k] + rho * rho * psi_s2[k];
        float jac = rho / den;
        float t2 = tw * tn / max(tn * (psi_c2[k] / den) + tw * (rho * rho * psi_s2[k] / den), 1e-30);
        total += t2 / (1.0 + t2 + sqrt(1.0 + t2)) * jac * psi_w[k];
    }
    return 4.0 * total;
}

void main() {
    ivec2 px = ivec2(gl_FragCoord.xy) * scale_px;
    uint id = texelFetch(gid, px, 0).r;
    f_value = vec4(0.0, 0.0, 0.0, 1.0);
    if (id == 0u || id == own) return;
    vec3 rel = texelFetch(gpos, px, 0).xyz - centre;
    float x;
    vec3 s;
    bool inside;
    if (mapping == 0) {
        vec3 q = (transpose(rotation) * rel) / radii;
        float d2 = dot(q, q);
        vec3 sl = -q / sqrt(max(d2, 1e-30));
        s = normalize(rotation * (sl * radii));
        x = 1.0 / max(d2, 1.0);
        inside = d2 < 1.0;
    } else {
        vec3 e = rel / scale;
        mat3 a = outerProduct(e, e) - quadric;
        float p1 = a[0][1] * a[0][1] + a[0][2] * a[0][2] + a[1][2] * a[1][2];
        float q = (a[0][0] + a[1][1] + a[2][2]) / 3.0;
        float p2 = (a[0][0] - q) * (a[0][0] - q) + (a[1][1] - q) * (a[1][1] - q) + (a[2][2] - q) * (a[2][2] - q) + 2.0 * p1;
        float p = sqrt(max(p2 / 6.0, 1e-30));
        mat3 b = (a - q * mat3(1.0)) / p;
        float r = clamp(determinant(b) / 2.0, -1.0, 1.0);
        float phi = acos(r) / 3.0;
        float top = q + 2.0 * p * cos(phi);
        float low = q + 2.0 * p * cos(phi + 2.0943951023931953);
        float mid = 3.0 * q - top - low;
        float tol = 1e-6 * (1.0 + dot(e, e));
        inside = top < -tol;
        float safe = max(top, tol);
        float tw = max(-low / safe, 0.0), tn = max(-mid / safe, 0.0);
        // The axis: the top eigenvector, the longest cross product of two rows of A - top I.
        mat3 m = a - top * mat3(1.0);
        vec3 c0 = cross(m[0], m[1]), c1 = cross(m[0], m[2]), c2 = cross(m[1], m[2]);
        vec3 axis = dot(c0, c0) > dot(c1, c1) ? c0 : c1;
        axis = dot(axis, axis) > dot(c2, c2) ? axis : c2;
        axis = normalize(axis);
        s = dot(axis, rel) > 0.0 ? -axis : axis;
        float omega = solid_angle(tw, tn);
        float cos_a = clamp(1.0 - omega / 6.283185307179586, -1.0, 1.0);
        x = clamp(1.0 - cos_a * cos_a, 0.0, 1.0);
    }
    if (inside) { f_value = vec4(0.0); return; }
    vec2 ab = lookup(x);
    f_value = vec4(-0.8660254037844386 * ab.y * s, 1.0 - ab.x);
}
"""

#: The window's picture (`bake.preview.window`): one channel of the compositor's result (0 composite AO,
#: 1 field term alone), gray, with the image's top row (the result's row 0) at the window's top.
DISPLAY_FS = """
#version 430
layout(binding = 0) uniform sampler2D result;
uniform int channel;
layout(location = 0) out vec4 f_out;
void main() {
    ivec2 size = textureSize(result, 0);
    ivec2 px = ivec2(gl_FragCoord.xy);
    vec4 r = texelFetch(result, ivec2(px.x, size.y - 1 - px.y), 0);
    float v = r.a > 0.0 ? r[channel] : 1.0;
    f_out = vec4(v, v, v, 1.0);
}
"""

#: Overlays drawn over the window's picture without a depth test (x-ray): occluder triangles, culled boxes.
OVERLAY_VS = """
#version 430
in vec3 in_pos;
uniform mat4 mvp;
void main() { gl_Position = mvp * vec4(in_pos, 1.0); }
"""
OVERLAY_FS = """
#version 430
uniform vec4 colour;
layout(location = 0) out vec4 f_out;
void main() { f_out = colour; }
"""
