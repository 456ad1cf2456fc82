/* evaluate_splits: one work-item per binned node of the level: merge the bins of its runs
 * (bins.h; slots named by its chunks' chunk_runs, stride 2, empty runs skipped), then the
 * prefix-scan plane search and the leaf decision. For a bin split it also reads each
 * child's primitive count and centroid box off the bins (union of the bins on either side
 * of the plane: exact), into split_cen at the node's first chunk (left lo, hi, right lo,
 * hi), so that the partition can bin the children while it moves them.
 */
#include "common.h"
#include "bins.h"

__kernel void evaluate_splits(__global const int *level, float area_scale,
                              float c_trav, float c_isect, int max_leaf, int adaptive,
                              __global int *node_mode, __global int *node_axis,
                              __global int *node_plane,
                              __global const int *node_chunk_begin,
                              __global const int *node_chunk_end,
                              __global const int *node_count,
                              __global const float4 *node_lo, __global const float4 *node_hi,
                              __global const float4 *node_clo, __global const float4 *node_chi,
                              __global const int2 *chunk_runs, __global const int *runs,
                              __global const float16 *run_bins, __global int *node_n_left,
                              __global float4 *split_cen, __global const int4 *chunks,
                              __global const float4 *pos_lo, __global const float4 *pos_hi) {
    int i = level[0] + get_global_id(0);
    if (i >= level[1] || node_mode[i] != MODE_BIN) return;
    float16 bins[BIN_RECORDS];
    int bin_n[BIN_RECORDS];
    int n = node_count[i];
    int nb = bins_for(n, adaptive);
    clear_level_bins(bins, bin_n, nb);
    int c_begin = node_chunk_begin[i], c_end = node_chunk_end[i];
    float4 c_lo = node_clo[i];
    float4 scale = bin_scales(node_chi[i] - c_lo, nb);
    if (chunk_runs[c_begin].x == DIRECT_RUNS) {  // a small node: one chunk, its primitives
        int4 chunk = chunks[c_begin];
        accumulate_level_bins(chunk.y, chunk.z, pos_lo, pos_hi, c_lo, scale, nb, bins, bin_n);
    }
    for (int c = c_begin; c < c_end; ++c) {
        int2 slots = chunk_runs[c];
        for (int r = slots.x; r < slots.y; r += 2)
            if (runs[r] > 0) merge_level_bins(run_bins + (size_t)r * BIN_RECORDS, nb, bins, bin_n);
    }
    int best_axis, best_plane;
    float best = level_best_plane(bins, bin_n, nb, scale, area_scale, &best_axis, &best_plane);
    int mode = split_decision(n, best_axis, best, half_area(node_lo[i], node_hi[i], area_scale),
                              c_trav, c_isect, max_leaf);
    node_mode[i] = mode;
    node_axis[i] = best_axis;
    node_plane[i] = best_plane;
    if (mode != MODE_SPLIT_BIN) return;
    // The children's counts and centroid boxes, read off the chosen axis's bins.
    int base = best_axis * BINS, n_left = 0;
    float8 left = (float8)(INFINITY), right = (float8)(INFINITY);
    for (int b = 0; b < nb; ++b) {
        float8 cen = bins[base + b].hi;
        if (b <= best_plane) {
            n_left += bin_n[base + b];
            left = min8(left, cen);
        } else {
            right = min8(right, cen);
        }
    }
    node_n_left[i] = n_left;
    __global float4 *out = split_cen + 4 * c_begin;
    out[0] = left.lo; out[1] = -left.hi; out[2] = right.lo; out[3] = -right.hi;
}
