/* evaluate_splits: one work-item per node of the level: gather the node's bins
 * (directly for a one-chunk node, else by merging bin_chunks' per-chunk histograms in chunk
 * order), then the prefix-scan plane search and leaf decision of bins.h.
 */
#include "common.h"
#include "bins.h"

__kernel void evaluate_splits(__global const int *level, float area_scale,
                              float c_trav, float c_isect, int max_leaf, int adaptive,
                              __global int *node_mode, __global int *node_axis,
                              __global int *node_plane,
                              __global const int *node_chunk_begin,
                              __global const int *node_chunk_end,
                              __global const int *node_first, __global const int *node_count,
                              __global const float4 *node_lo, __global const float4 *node_hi,
                              __global const float4 *node_clo, __global const float4 *node_chi,
                              __global const float4 *pos_lo, __global const float4 *pos_hi,
                              __global const int4 *chunks,
                              __global const float4 *chunk_bins, __global int *node_n_left) {
    int i = level[0] + get_global_id(0);
    if (i >= level[1] || node_mode[i] != MODE_BIN) return;
    float4 bin_lo[3 * BINS], bin_hi[3 * BINS];
    int bin_n[3 * BINS];
    int n = node_count[i];
    int nb = bins_for(n, adaptive);
    clear_bins(bin_lo, bin_hi, bin_n, nb);
    int c_begin = node_chunk_begin[i], c_end = node_chunk_end[i];
    float4 c_lo = node_clo[i];
    float4 scale = bin_scales(node_chi[i] - c_lo, nb);
    if (c_end - c_begin == 1) {
        int first = node_first[i];
        accumulate_bins(first, first + n, pos_lo, pos_hi, c_lo, scale, nb, bin_lo, bin_hi,
                        bin_n);
    } else {
        // Merge the per-chunk histograms of bin_chunks, in chunk order.
        for (int c = c_begin; c < c_end; ++c) {
            __global const float4 *in = chunk_bins + (size_t)chunks[c].w * 6 * BINS;
            for (int k = 0; k < 3 * BINS; ++k) {
                if (k % BINS >= nb) continue;
                float4 lo = in[2 * k];
                bin_n[k] += as_int(lo.w);
                bin_lo[k] = fmin(bin_lo[k], lo);
                bin_hi[k] = fmax(bin_hi[k], in[2 * k + 1]);
            }
        }
    }
    int best_axis, best_plane;
    float best = best_bin_plane(bin_lo, bin_hi, bin_n, nb, scale, area_scale, &best_axis,
                                &best_plane);
    node_mode[i] = split_decision(n, best_axis, best,
                                  half_area(node_lo[i], node_hi[i], area_scale),
                                  c_trav, c_isect, max_leaf);
    node_axis[i] = best_axis;
    node_plane[i] = best_plane;
    // The left count of the chosen plane, for the partition of a one-chunk node.
    int n_left = 0;
    for (int b = 0; b <= best_plane; ++b) n_left += bin_n[best_axis * BINS + b];
    node_n_left[i] = n_left;
}
