/* The stable partition of each splitting node's range: emit_offsets, partition_scatter,
 * finish_children.
 *
 * Stable and deterministic through a prefix sum instead of atomics, and without a counting
 * pass: the bins already hold how many primitives of each chunk go left.
 *   emit_offsets      per node: each chunk's left count (from its bin histogram, or from
 *                     the index for splits by index), their exclusive scan, the two child
 *                     ranges;
 *   partition_scatter per chunk: each primitive (index and box) to its side, in order,
 *                     into the tmp arrays, and the chunk's boxes and centroid boxes of
 *                     both sides;
 *   finish_children   per node: the fold of those chunk boxes into the child records.
 * Levels alternate between two position buffers (the scatter's source and target swap), so
 * nothing is copied back; gather_index brings the odd buffer's leaves home at the end.
 * The boxes travel with the indices so that every later pass reads them sequentially.
 */
#include "common.h"

/* The side test of one node, its loop invariants computed once. */
typedef struct {
    int median, first, half_n, axis, plane, nb;
    float c_lo, k;
} SideTest;

inline SideTest side_test(int mode, int axis, int plane, int first, int n, float4 c_lo,
                          float4 c_hi, int adaptive) {
    SideTest t;
    t.median = mode == MODE_MEDIAN;
    t.first = first; t.half_n = n / 2;
    t.axis = max(axis, 0); t.plane = plane;
    t.nb = bins_for(n, adaptive);
    t.c_lo = axis_of(c_lo, t.axis);
    t.k = bin_scale(axis_of(c_hi, t.axis) - t.c_lo, t.nb);
    return t;
}

inline int goes_left(const SideTest *t, int position, float4 centroid) {
    if (t->median) return position - t->first < t->half_n;
    return bin_of(axis_of(centroid, t->axis), t->c_lo, t->k, t->nb) <= t->plane;
}

__kernel void emit_offsets(__global const int *level, __global const int *node_mode,
                           __global const int *node_axis, __global const int *node_plane,
                           __global const int *node_left,
                           __global const int *node_chunk_begin,
                           __global const int *node_chunk_end, __global const int4 *chunks,
                           __global const float4 *chunk_bins, __global int *node_first,
                           __global int *node_count, __global int *node_n_left,
                           __global int *chunk_left) {
    int i = level[0] + get_global_id(0);
    if (i >= level[1]) return;
    int mode = node_mode[i];
    if (!is_split(mode)) return;
    int first = node_first[i], n = node_count[i];
    int c_begin = node_chunk_begin[i], c_end = node_chunk_end[i];
    int n_left = 0;
    if (mode == MODE_MEDIAN) {
        int half_n = n / 2;
        for (int c = c_begin; c < c_end; ++c) {
            int4 chunk = chunks[c];
            chunk_left[c] = n_left;  // exclusive scan: left slots before this chunk
            n_left += clamp(half_n - (chunk.y - first), 0, chunk.z - chunk.y);
        }
    } else if (c_end - c_begin == 1) {
        chunk_left[c_begin] = 0;
        n_left = node_n_left[i];  // evaluate_splits counted it from the node's bins
    } else {
        int base = node_axis[i] * BINS, plane = node_plane[i];
        for (int c = c_begin; c < c_end; ++c) {
            __global const float4 *bins = chunk_bins + (size_t)chunks[c].w * 6 * BINS;
            chunk_left[c] = n_left;
            for (int b = 0; b <= plane; ++b) n_left += as_int(bins[2 * (base + b)].w);
        }
    }
    int left = node_left[i];
    node_n_left[i] = n_left;
    node_first[left] = first; node_count[left] = n_left;
    node_first[left + 1] = first + n_left; node_count[left + 1] = n - n_left;
    node_count[i] = 0;  // interior nodes have count 0; first stays the subtree's start
}

__kernel void finish_children(__global const int *level, __global const int *node_mode,
                              __global const int *node_left,
                              __global const int *node_chunk_begin,
                              __global const int *node_chunk_end,
                              __global float4 *node_lo, __global float4 *node_hi,
                              __global float4 *node_clo, __global float4 *node_chi,
                              __global const float4 *chunk_boxes) {
    int i = level[0] + get_global_id(0);
    if (i >= level[1] || !is_split(node_mode[i])) return;
    float4 b[8];
    for (int k = 0; k < 8; ++k) b[k] = (k % 2 == 0) ? empty_lo() : empty_hi();
    for (int c = node_chunk_begin[i]; c < node_chunk_end[i]; ++c) {
        __global const float4 *in = chunk_boxes + 8 * c;
        for (int k = 0; k < 8; ++k) b[k] = (k % 2 == 0) ? fmin(b[k], in[k]) : fmax(b[k], in[k]);
    }
    int left = node_left[i];
    node_lo[left] = b[0]; node_hi[left] = b[1]; node_clo[left] = b[2]; node_chi[left] = b[3];
    node_lo[left + 1] = b[4]; node_hi[left + 1] = b[5];
    node_clo[left + 1] = b[6]; node_chi[left + 1] = b[7];
}

__kernel void partition_scatter(__global const int4 *chunks, int n_chunks, int adaptive,
                                __global const int *node_mode, __global const int *node_axis,
                                __global const int *node_plane, __global const int *node_first,
                                __global const int *node_left, __global const int *node_count,
                                __global const int *node_n_left,
                                __global const float4 *node_clo, __global const float4 *node_chi,
                                __global const int *idx, __global const float4 *pos_lo,
                                __global const float4 *pos_hi, __global const int *chunk_left,
                                __global int *idx_tmp, __global float4 *tmp_lo,
                                __global float4 *tmp_hi, __global float4 *chunk_boxes) {
    // idx/pos: this level's buffer; idx_tmp/tmp: the next level's.
    int c = get_global_id(0);
    if (c >= n_chunks) return;
    int4 chunk = chunks[c];
    int node = chunk.x, mode = node_mode[node];
    if (!is_split(mode)) return;
    int axis = node_axis[node], plane = node_plane[node];
    int first = node_first[node];
    // emit_offsets zeroed the node's count: the children hold the two halves.
    int left = node_left[node];
    int n = node_count[left] + node_count[left + 1];
    int n_left = node_n_left[node];
    float4 c_lo = node_clo[node], c_hi = node_chi[node];
    int to_left = first + chunk_left[c];
    int to_right = first + n_left + (chunk.y - first - chunk_left[c]);
    SideTest test = side_test(mode, axis, plane, first, n, c_lo, c_hi, adaptive);
    float4 llo = empty_lo(), lhi = empty_hi(), lclo = empty_lo(), lchi = empty_hi();
    float4 rlo = empty_lo(), rhi = empty_hi(), rclo = empty_lo(), rchi = empty_hi();
    for (int j = chunk.y; j < chunk.z; ++j) {
        float4 lo = pos_lo[j], hi = pos_hi[j], cen = box_centroid(lo, hi);
        int to;
        if (goes_left(&test, j, cen)) {
            to = to_left++;
            llo = fmin(llo, lo); lhi = fmax(lhi, hi); lclo = fmin(lclo, cen); lchi = fmax(lchi, cen);
        } else {
            to = to_right++;
            rlo = fmin(rlo, lo); rhi = fmax(rhi, hi); rclo = fmin(rclo, cen); rchi = fmax(rchi, cen);
        }
        idx_tmp[to] = idx[j];
        tmp_lo[to] = lo;
        tmp_hi[to] = hi;
    }
    __global float4 *out = chunk_boxes + 8 * c;
    out[0] = llo; out[1] = lhi; out[2] = lclo; out[3] = lchi;
    out[4] = rlo; out[5] = rhi; out[6] = rclo; out[7] = rchi;
}

/* After the last level: every leaf made at an odd level has its primitive indices in
 * buffer 1; copy them into buffer 0, the one the build downloads. One work-item per level
 * node. */
__kernel void gather_index(int n_level_nodes, int with_small, __global const int *node_left,
                           __global const int *node_mode, __global const uchar *node_odd,
                           __global const int *node_first, __global const int *node_count,
                           __global const int *idx_odd, __global int *idx_even) {
    int i = get_global_id(0);
    // Small nodes only when asked (a shared build's top levels hand them out unbuilt):
    // otherwise build_subtrees brings their leaves home itself.
    if (i >= n_level_nodes || node_left[i] >= 0 || !node_odd[i] ||
        (node_mode[i] == MODE_SMALL && !with_small))
        return;
    int first = node_first[i];
    for (int j = first; j < first + node_count[i]; ++j) idx_even[j] = idx_odd[j];
}
