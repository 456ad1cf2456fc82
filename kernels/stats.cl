/* The cost statistics on the device (node_sums, fold_sums): a two-stage reduction over the
 * final nodes.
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

/* One node's share of the cost sums: its half area if interior, half area x count if leaf. */
inline void add_node(int i, float area_scale, int unit_areas, __global const float *node_min,
                     __global const float *node_max, __global const int *node_left,
                     __global const int *node_count, float4 *sums) {
    float4 lo = (float4)(vload3(i, node_min), 0.0f), hi = (float4)(vload3(i, node_max), 0.0f);
    float area = unit_areas ? 1.0f : half_area(lo, hi, area_scale);
    float x = sums->x, y = sums->y, z = sums->z, w = sums->w;  // interior, carry, leaf, carry
    if (node_left[i] >= 0) kahan_add(&x, &y, area);
    else kahan_add(&z, &w, area * (float)node_count[i]);
    *sums = (float4)(x, y, z, w);
}

/* The Kahan sum of partials [begin, end), in order. */
inline float2 fold_range(__global const float2 *partial, int begin, int end) {
    float interior = 0.0f, interior_c = 0.0f, leaf = 0.0f, leaf_c = 0.0f;
    for (int c = begin; c < end; ++c) {
        kahan_add(&interior, &interior_c, partial[c].x);
        kahan_add(&leaf, &leaf_c, partial[c].y);
    }
    return (float2)(interior, leaf);
}

__kernel void node_sums(int n_nodes, float area_scale, int unit_areas,
                        __global const float *node_min,
                        __global const float *node_max, __global const int *node_left,
                        __global const int *node_count, __global float2 *partial) {
    int c = get_global_id(0);
    int begin = c * CHUNK, end = min(begin + CHUNK, n_nodes);
    float4 sums = (float4)(0.0f);
    for (int i = begin; i < end; ++i)
        add_node(i, area_scale, unit_areas, node_min, node_max, node_left, node_count, &sums);
    partial[c] = sums.xz;
}

__kernel void fold_sums(int n_partials, __global float2 *partial) {
    partial[0] = fold_range(partial, 0, n_partials);
}

/* The same two-stage reduction for several trees of one forest build (service/batch.py),
 * each summed exactly as node_sums/fold_sums sum a single build of that tree: tree t's
 * nodes, in that tree's own order, are node_order[tree_begin[t] .. tree_begin[t + 1]), split
 * into chunks of CHUNK; item_tree[w] is the tree of chunk work-item w, item_begin[w] its
 * first entry in node_order. partial[] holds every tree's chunk partials one tree after the
 * other (tree t's from item tree_items[t]); tree_fold_sums leaves tree t's totals in
 * totals[t]. */
__kernel void tree_node_sums(int n_items, float area_scale, __global const int *item_tree,
                             __global const int *item_begin, __global const int *tree_begin,
                             __global const int *tree_unit_areas,
                             __global const int *node_order,
                             __global const float *node_min, __global const float *node_max,
                             __global const int *node_left, __global const int *node_count,
                             __global float2 *partial) {
    int w = get_global_id(0);
    if (w >= n_items) return;
    int t = item_tree[w];
    int begin = item_begin[w], end = min(begin + CHUNK, tree_begin[t + 1]);
    float4 sums = (float4)(0.0f);
    for (int j = begin; j < end; ++j)
        add_node(node_order[j], area_scale, tree_unit_areas[t], node_min, node_max, node_left,
                 node_count, &sums);
    partial[w] = sums.xz;
}

__kernel void tree_fold_sums(int n_trees, __global const int *tree_items,
                             __global const float2 *partial, __global float2 *totals) {
    int t = get_global_id(0);
    if (t >= n_trees) return;
    totals[t] = fold_range(partial, tree_items[t], tree_items[t + 1]);
}
