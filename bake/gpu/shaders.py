"""GLSL sources of the GPU culling (OpenGL 4.3 core), shared by the previewer and `bake validate --gpu`. They
mirror `bake.visibility.hzb` operation by operation (docs there); `precise` keeps the compiler from fusing
or reordering, so float32 and float64 results round exactly as numpy's do."""

#: Occluders to linear view depth d = -z_view (R32F) behind a depth test; the projection's y is flipped so
#: that framebuffer row 0 is the image's top row (`bake.visibility.hzb`'s convention), and ids to an R32UI target.
DEPTH_VS = """
#version 430
in vec3 in_pos;
in uint in_id;
uniform mat4 mvp;
uniform mat4 mv;
out float v_depth;
flat out uint v_id;
void main() {
    v_depth = -(mv * vec4(in_pos, 1.0)).z;
    v_id = in_id;
    gl_Position = mvp * vec4(in_pos, 1.0);
}
"""
DEPTH_FS = """
#version 430
in float v_depth;
layout(location = 0) out float f_depth;
void main() { f_depth = v_depth; }
"""
ID_FS = """
#version 430
flat in uint v_id;
layout(location = 0) out uint f_id;
void main() { f_id = v_id; }
"""
#: A full-screen triangle writing `value` (+inf depth, or id 0) at the far plane: integer targets are
#: cleared by drawing (glClear of an integer attachment with float colours is undefined).
CLEAR_VS = """
#version 430
void main() {
    vec2 p = vec2((gl_VertexID & 1) * 4.0 - 1.0, (gl_VertexID & 2) * 2.0 - 1.0);
    gl_Position = vec4(p, 1.0, 1.0);
}
"""
CLEAR_DEPTH_FS = """
#version 430
layout(location = 0) out float f_depth;
void main() { f_depth = uintBitsToFloat(0x7f800000u); }
"""
CLEAR_ID_FS = """
#version 430
layout(location = 0) out uint f_id;
void main() { f_id = 0u; }
"""

#: Level 0 of the pyramid: the depth texture copied into the flat buffer (row-major, row 0 on top).
COPY_CS = """
#version 430
layout(local_size_x = 16, local_size_y = 16) in;
layout(r32f, binding = 0) readonly uniform image2D depth;
layout(std430, binding = 1) buffer Pyramid { float flat_[]; };
uniform ivec2 size;
void main() {
    ivec2 p = ivec2(gl_GlobalInvocationID.xy);
    if (p.x < size.x && p.y < size.y) flat_[p.y * size.x + p.x] = imageLoad(depth, p).r;
}
"""
#: One level from the one below: the max of its up to 2 x 2 children, the last row or column of an odd
#: level replicated (`bake.visibility.hzb.build_pyramid`'s edge padding), so no texel is dropped.
REDUCE_CS = """
#version 430
layout(local_size_x = 16, local_size_y = 16) in;
layout(std430, binding = 1) buffer Pyramid { float flat_[]; };
uniform int src_offset;
uniform ivec2 src_size;
uniform int dst_offset;
uniform ivec2 dst_size;
void main() {
    ivec2 p = ivec2(gl_GlobalInvocationID.xy);
    if (p.x >= dst_size.x || p.y >= dst_size.y) return;
    float m = uintBitsToFloat(0xff800000u);
    for (int dy = 0; dy < 2; dy++)
        for (int dx = 0; dx < 2; dx++) {
            ivec2 c = min(2 * p + ivec2(dx, dy), src_size - 1);
            m = max(m, flat_[src_offset + c.y * src_size.x + c.x]);
        }
    flat_[dst_offset + p.y * dst_size.x + p.x] = m;
}
"""
#: Every box against the pyramid: `bake.visibility.hzb.project_boxes` and `test_aabbs`, line by line.
TEST_CS = """
#version 430
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer Boxes { double box[]; };
layout(std430, binding = 1) readonly buffer Pyramid { float flat_[]; };
layout(std430, binding = 2) readonly buffer Levels { ivec4 level_[]; };
layout(std430, binding = 3) writeonly buffer Visible { uint visible[]; };
uniform int count;
uniform int levels;
uniform int width;
uniform int height;
uniform int texels;
uniform double near;
uniform float margin;
uniform double rounding;
uniform double slack;
uniform double grow;
uniform dvec4 vz;
uniform dvec4 mx;
uniform dvec4 my;

// hzb.project_boxes' corners(): the centre's value in float64, the signed half-extent terms in float32,
// summed corner by corner in float32; and the bound on their rounding.
void corners(dvec4 row, dvec3 c, dvec3 h, out float v[8], out double err) {
    precise double base = c.x * row.x + c.y * row.y + c.z * row.z + row.w;
    precise double t0 = h.x * row.x;
    precise double t1 = h.y * row.y;
    precise double t2 = h.z * row.z;
    precise double e = abs(base) + abs(t0) + abs(t1) + abs(t2);
    err = rounding * e;
    float b = float(base), a0 = float(t0), a1 = float(t1), a2 = float(t2);
    for (int k = 0; k < 8; k++) {
        float s0 = float((k & 1) * 2 - 1), s1 = float(((k >> 1) & 1) * 2 - 1), s2 = float(((k >> 2) & 1) * 2 - 1);
        precise float x = b + s0 * a0 + s1 * a1 + s2 * a2;
        v[k] = x;
    }
}

void main() {
    int i = int(gl_GlobalInvocationID.x);
    if (i >= count) return;
    double a[6];
    for (int k = 0; k < 6; k++) a[k] = box[6 * i + k];
    precise double total = a[0];
    for (int k = 1; k < 6; k++) total = total + a[k];  // left to right, as bake.visibility.hzb.project_boxes
    bool nan_ = isnan(total) || isinf(total);
    if (nan_) for (int k = 0; k < 6; k++) a[k] = 0.0lf;
    dvec3 lo = dvec3(a[0], a[1], a[2]), hi = dvec3(a[3], a[4], a[5]);
    precise dvec3 c = (lo + hi) * 0.5lf;
    precise dvec3 h = (hi - lo) * 0.5lf;
    // hzb.depth_range: the nearest view depth, column by column.
    precise double centre = -vz.w;
    precise double reach = 0.0lf;
    for (int k = 0; k < 3; k++) {
        precise double half_z = 0.5lf * vz[k];
        precise double half_abs = 0.5lf * abs(vz[k]);
        centre = centre - (lo[k] + hi[k]) * half_z;
        reach = reach + (hi[k] - lo[k]) * half_abs;
    }
    precise double nearest = centre - reach;
    float d[8], x[8], y[8];
    double d_err, x_err, y_err;
    corners(vz, c, h, d, d_err);
    corners(mx, c, h, x, x_err);
    corners(my, c, h, y, y_err);
    precise double d_low = nearest - d_err;
    bool forced = nan_ || nearest <= near || d_low <= 0.0lf;
    if (forced) { visible[i] = 1u; return; }
    float xl, xh, yl, yh;
    for (int k = 0; k < 8; k++) {
        // float32 1 / (-d), correctly rounded (a float64 quotient rounded once more is: 53 >= 2 * 24 + 2).
        float inv = float(1.0lf / double(-d[k]));
        precise float xs = x[k] * inv;
        precise float ys = y[k] * inv;
        if (k == 0) { xl = xs; xh = xs; yl = ys; yh = ys; }
        else { xl = min(xl, xs); xh = max(xh, xs); yl = min(yl, ys); yh = max(yh, ys); }
    }
    double span_lo[2] = double[2](double(xl), double(yl));
    double span_hi[2] = double[2](double(xh), double(yh));
    double errs[2] = double[2](x_err, y_err);
    for (int k = 0; k < 2; k++) {
        precise double r = max(abs(span_lo[k]), abs(span_hi[k])) * grow;
        precise double bound = (errs[k] + r * d_err) / d_low + (4.0lf * rounding) * r;
        span_lo[k] = span_lo[k] - bound;
        span_hi[k] = span_hi[k] + bound;
    }
    double w = double(width), hgt = double(height);
    precise double u0 = (span_lo[0] + 1.0lf) / 2.0lf * w - slack;
    precise double u1 = (span_hi[0] + 1.0lf) / 2.0lf * w + slack;
    precise double v0 = (1.0lf - span_hi[1]) / 2.0lf * hgt - slack;
    precise double v1 = (1.0lf - span_lo[1]) / 2.0lf * hgt + slack;
    if (u1 < 0.0lf || u0 > w || v1 < 0.0lf || v0 > hgt) { visible[i] = 0u; return; }
    int x0 = int(clamp(floor(u0), 0.0lf, w - 1.0lf)), x1 = int(clamp(floor(u1), 0.0lf, w - 1.0lf));
    int y0 = int(clamp(floor(v0), 0.0lf, hgt - 1.0lf)), y1 = int(clamp(floor(v1), 0.0lf, hgt - 1.0lf));
    // The finest level touching at most `texels` per axis: floor(log2(span / (texels - 1))) in integers.
    int span = max(x1 - x0, y1 - y0);
    int lv = 0;
    if (span >= texels)
        while (((texels - 1) << (lv + 1)) <= span) lv++;
    for (int k = 0; k < 3; k++)
        if (((x1 >> lv) - (x0 >> lv)) >= texels || ((y1 >> lv) - (y0 >> lv)) >= texels) lv++;
    lv = min(lv, levels - 1);
    ivec4 L = level_[lv];
    int tx0 = x0 >> lv, ty0 = y0 >> lv;
    int tx1 = min(x1 >> lv, L.y - 1), ty1 = min(y1 >> lv, L.z - 1);
    float farthest = uintBitsToFloat(0xff800000u);
    for (int dy = 0; dy < texels; dy++) {
        int row = L.x + min(ty0 + dy, ty1) * L.y;
        for (int dx = 0; dx < texels; dx++) farthest = max(farthest, flat_[row + min(tx0 + dx, tx1)]);
    }
    precise float behind = farthest + margin;
    visible[i] = nearest > double(behind) ? 0u : 1u;
}
"""
