/* The cost statistics on the device (step 7): a two-stage reduction over the final nodes.
 * node_sums: one work-item per CHUNK nodes, Kahan-compensated float32 sums of the interior
 * half areas and of the leaves' half area x count; fold_sums (one work-item) adds the chunk
 * partials the same way. Areas are scaled by the build's power-of-two area_scale; a root of
 * zero area (all triangles on a line or a point) takes every area as 1, as stats.py does. */
#include "common.h"

inline void kahan_add(float *sum, float *carry, float value) {
    float y = value - *carry;
    float t = *sum + y;
    *carry = (t - *sum) - y;
    *sum = t;
}

__kernel void node_sums(int n_nodes, float area_scale, int unit_areas,
                        __global const float4 *node_lo,
                        __global const float4 *node_hi, __global const int *node_left,
                        __global const int *node_count, __global float2 *partial) {
    int c = get_global_id(0);
    int begin = c * CHUNK, end = min(begin + CHUNK, n_nodes);
    float interior = 0.0f, interior_c = 0.0f, leaf = 0.0f, leaf_c = 0.0f;
    for (int i = begin; i < end; ++i) {
        float area = unit_areas ? 1.0f : half_area(node_lo[i], node_hi[i], area_scale);
        if (node_left[i] >= 0) kahan_add(&interior, &interior_c, area);
        else kahan_add(&leaf, &leaf_c, area * (float)node_count[i]);
    }
    partial[c] = (float2)(interior, leaf);
}

__kernel void fold_sums(int n_partials, __global float2 *partial) {
    float interior = 0.0f, interior_c = 0.0f, leaf = 0.0f, leaf_c = 0.0f;
    for (int c = 0; c < n_partials; ++c) {
        kahan_add(&interior, &interior_c, partial[c].x);
        kahan_add(&leaf, &leaf_c, partial[c].y);
    }
    partial[0] = (float2)(interior, leaf);
}
