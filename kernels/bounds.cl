/* primitive_bounds: every primitive's box, in position order; root_bounds/forest_roots: the
 * roots' boxes.
 *
 * primitive_bounds: one work-item per chunk of CHUNK positions; position j holds triangle
 * order[j] (the identity for a whole mesh, a list of subtree ranges for a forest build);
 * writes each position's box and the chunk's union of boxes and of centroids.
 * root_bounds (one work-item) folds the chunk partials into node 0; forest_roots gives each
 * root of a forest its boxes, one work-item per root.
 */
#include "common.h"

__kernel void primitive_bounds(__global const float *tri, __global const int *order, int n_tri,
                               __global float4 *prim_lo, __global float4 *prim_hi,
                               __global float4 *part /* 4 per chunk: lo, hi, clo, chi */) {
    int chunk = get_global_id(0);
    int begin = chunk * CHUNK, end = min(begin + CHUNK, n_tri);
    float4 lo = empty_lo(), hi = empty_hi(), clo = empty_lo(), chi = empty_hi();
    for (int t = begin; t < end; ++t) {
        __global const float *v = tri + 9 * (size_t)order[t];
        float4 a = (float4)(v[0], v[1], v[2], 0.0f);
        float4 b = (float4)(v[3], v[4], v[5], 0.0f);
        float4 c = (float4)(v[6], v[7], v[8], 0.0f);
        float4 plo = min4(min4(a, b), c), phi = max4(max4(a, b), c);
        prim_lo[t] = plo;
        prim_hi[t] = phi;
        float4 cen = box_centroid(plo, phi);
        lo = min4(lo, plo); hi = max4(hi, phi);
        clo = min4(clo, cen); chi = max4(chi, cen);
    }
    part[4 * chunk + 0] = lo; part[4 * chunk + 1] = hi;
    part[4 * chunk + 2] = clo; part[4 * chunk + 3] = chi;
}

__kernel void root_bounds(__global const float4 *part, int n_chunks, int n_tri,
                          __global float4 *node_lo, __global float4 *node_hi,
                          __global float4 *node_clo, __global float4 *node_chi,
                          __global int *node_first, __global int *node_count,
                          __global int *node_left) {
    float4 lo = empty_lo(), hi = empty_hi(), clo = empty_lo(), chi = empty_hi();
    for (int c = 0; c < n_chunks; ++c) {
        lo = min4(lo, part[4 * c]); hi = max4(hi, part[4 * c + 1]);
        clo = min4(clo, part[4 * c + 2]); chi = max4(chi, part[4 * c + 3]);
    }
    node_lo[0] = lo; node_hi[0] = hi; node_clo[0] = clo; node_chi[0] = chi;
    node_first[0] = 0; node_count[0] = n_tri; node_left[0] = -1;
}

__kernel void forest_roots(__global const int2 *roots, int n_roots,
                           __global const float4 *pos_lo, __global const float4 *pos_hi,
                           __global float4 *node_lo, __global float4 *node_hi,
                           __global float4 *node_clo, __global float4 *node_chi,
                           __global int *node_first, __global int *node_count,
                           __global int *node_left) {
    int r = get_global_id(0);
    if (r >= n_roots) return;
    int2 range = roots[r];  // (first position, count)
    float4 lo = empty_lo(), hi = empty_hi(), clo = empty_lo(), chi = empty_hi();
    for (int j = range.x; j < range.x + range.y; ++j) {
        float4 plo = pos_lo[j], phi = pos_hi[j], cen = box_centroid(plo, phi);
        lo = min4(lo, plo); hi = max4(hi, phi); clo = min4(clo, cen); chi = max4(chi, cen);
    }
    node_lo[r] = lo; node_hi[r] = hi; node_clo[r] = clo; node_chi[r] = chi;
    node_first[r] = range.x; node_count[r] = range.y; node_left[r] = -1;
}

/* The identity order of a whole mesh (position j holds triangle j), made on the device
 * instead of uploaded; one work-item per CHUNK positions. */
__kernel void identity_order(int n_tri, __global int *order) {
    int begin = get_global_id(0) * CHUNK, end = min(begin + CHUNK, n_tri);
    for (int t = begin; t < end; ++t) order[t] = t;
}
