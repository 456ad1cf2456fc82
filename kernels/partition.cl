/* The stable partition of each splitting node's range: emit_offsets, partition_scatter,
 * finish_children.
 *
 * Stable and deterministic through a prefix sum instead of atomics, and without a counting
 * pass: the bins already hold how many primitives of each chunk go left.
 *   emit_offsets      per node: each chunk's left count (the sum over its runs' bins up to
 *                     the plane, or from the index for splits by index), their exclusive
 *                     scan, the two child ranges; for a bin split also the children's
 *                     centroid boxes (evaluate_splits read them off the bins) and their runs;
 *   partition_scatter per chunk: each primitive (index and box) to its side, in order,
 *                     into the other position buffer, the chunk's boxes and centroid boxes
 *                     of both sides, and -- one pass per level -- each primitive into its
 *                     child's bins, which the chunk stores as the child's run (slot 2c for
 *                     the left child, 2c + 1 for the right) when that child will be binned;
 *   finish_children   per node: the fold of those chunk boxes into the child records.
 * Levels alternate between two position buffers (the scatter's source and target swap), so
 * nothing is copied back; gather_index brings the odd buffer's leaves home at the end.
 * The boxes travel with the indices so that every later pass reads them sequentially.
 */
#include "common.h"

__kernel void emit_offsets(__global const int *level, __global const int *node_mode,
                           __global const int *node_axis, __global const int *node_plane,
                           __global const int *node_left, __global int *node_chunk_begin,
                           __global int *node_chunk_end, __global const int4 *chunks,
                           __global const int2 *chunk_runs, __global const int *runs,
                           __global const float16 *run_bins,
                           __global const float4 *split_cen, __global int *node_first,
                           __global int *node_count, __global int *node_n_left,
                           __global float4 *node_clo, __global float4 *node_chi,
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
            chunk_left[c] = n_left;
            int2 slots = chunk_runs[c];
            for (int r = slots.x; r < slots.y; r += 2) {
                if (runs[r] == 0) continue;
                __global const float16 *bins = run_bins + (size_t)r * BIN_RECORDS + base;
                for (int b = 0; b <= plane; ++b) n_left += as_int(bins[b].s3);
            }
        }
    }
    int left = node_left[i];
    node_n_left[i] = n_left;
    node_first[left] = first; node_count[left] = n_left;
    node_first[left + 1] = first + n_left; node_count[left + 1] = n - n_left;
    node_count[i] = 0;  // interior nodes have count 0; first stays the subtree's start
    if (mode == MODE_SPLIT_BIN) {
        // The children's runs are the slots this level's chunks will write (plan_binned_level),
        // their centroid boxes the ones the partition bins them with.
        node_chunk_begin[left] = 2 * c_begin; node_chunk_end[left] = 2 * c_end;
        node_chunk_begin[left + 1] = 2 * c_begin + 1; node_chunk_end[left + 1] = 2 * c_end + 1;
        __global const float4 *cen = split_cen + 4 * c_begin;
        node_clo[left] = cen[0]; node_chi[left] = cen[1];
        node_clo[left + 1] = cen[2]; node_chi[left + 1] = cen[3];
    } else {  // no bins: the children's centroid boxes come out of the partition
        node_chunk_begin[left] = node_chunk_begin[left + 1] = -1;
    }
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
        for (int k = 0; k < 8; ++k) b[k] = (k % 2 == 0) ? min4(b[k], in[k]) : max4(b[k], in[k]);
    }
    int left = node_left[i];
    node_lo[left] = b[0]; node_hi[left] = b[1]; node_clo[left] = b[2]; node_chi[left] = b[3];
    node_lo[left + 1] = b[4]; node_hi[left + 1] = b[5];
    node_clo[left + 1] = b[6]; node_chi[left + 1] = b[7];
}

__kernel void partition_scatter(__global const int4 *chunks, int n_chunks, int adaptive,
                                int depth, int subtree_threshold, int max_leaf,
                                __global const int *node_mode, __global const int *node_axis,
                                __global const int *node_plane, __global const int *node_first,
                                __global const int *node_left, __global const int *node_count,
                                __global const int *node_n_left,
                                __global const float4 *node_clo, __global const float4 *node_chi,
                                __global const int *idx, __global const float4 *pos_lo,
                                __global const float4 *pos_hi, __global const int *chunk_left,
                                __global int *idx_tmp, __global float4 *tmp_lo,
                                __global float4 *tmp_hi, __global float4 *chunk_boxes,
                                __global int *runs, __global float16 *run_bins) {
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
    int n_left = node_n_left[node], median = mode == MODE_MEDIAN;
    float4 c_lo = node_clo[node];
    int nb = bins_for(n, adaptive);
    float4 scale = bin_scales(node_chi[node] - c_lo, nb);
    int4 top = (int4)(nb - 1), planes = (int4)(plane);
    int4 on_axis = (int4)(axis == 0, axis == 1, axis == 2, 0) * -1;
    // Per side (l left, r right): the child's bin frame when the next level bins it
    // (plan_mode, as the plan will decide), else one bin that is never stored.
    float16 bins[2 * BIN_RECORDS];
    int bin_n[2 * BIN_RECORDS];
    float4 frame_clo[2], frame_scale[2];
    int frame_nb[2], frame_binned[2];
    for (int s = 0; s < 2; ++s) {
        int child = left + s, cn = node_count[child];
        float4 clo = node_clo[child], extent = node_chi[child] - clo;
        int binned = !median && cn > DIRECT_BIN_MAX &&
                     plan_mode(cn, extent, depth + 1, subtree_threshold, max_leaf) == MODE_BIN;
        int cnb = bins_for(cn, adaptive);
        frame_binned[s] = binned;
        frame_nb[s] = binned ? cnb : 1;
        frame_clo[s] = binned ? clo : (float4)(0.0f);
        frame_scale[s] = binned ? bin_scales(extent, cnb) : (float4)(0.0f);
        clear_level_bins(bins + s * BIN_RECORDS, bin_n + s * BIN_RECORDS, frame_nb[s]);
    }
    float4 l_clo = frame_clo[0], r_clo = frame_clo[1];
    float4 l_scale = frame_scale[0], r_scale = frame_scale[1];
    int4 l_top = (int4)(frame_nb[0] - 1), r_top = (int4)(frame_nb[1] - 1);
    int l_first = first + chunk_left[c];
    int r_first = first + n_left + (chunk.y - first - chunk_left[c]);
    int l_at = l_first, r_at = r_first;
    // Both sides' boxes, centroid boxes and positions in registers; the bins of the side at
    // its offset. (The compiler makes the side a branch, which measured faster than lane
    // masks: sides come in long runs.) The parent's bin test runs on all lanes and keeps
    // the split axis's.
    float8 l_box = (float8)(INFINITY), r_box = l_box, l_cen = l_box, r_cen = l_box;
    for (int j = chunk.y; j < chunk.z; ++j) {
        float4 lo = pos_lo[j], hi = pos_hi[j], cen = box_centroid(lo, hi);
        int4 below = (bins_of(cen, c_lo, scale, top) <= planes) & on_axis;
        int goes_left = median ? (j - first < n_left) : (below.x | below.y | below.z) != 0;
        int out = goes_left ? l_at : r_at;
        l_at += goes_left;
        r_at += 1 - goes_left;
        idx_tmp[out] = idx[j]; tmp_lo[out] = lo; tmp_hi[out] = hi;
        float16 rec = bin_record(lo, hi, cen);
        float8 box = rec.lo, cbox = rec.hi;
        l_box = goes_left ? min8(l_box, box) : l_box;
        l_cen = goes_left ? min8(l_cen, cbox) : l_cen;
        r_box = goes_left ? r_box : min8(r_box, box);
        r_cen = goes_left ? r_cen : min8(r_cen, cbox);
        int4 k = goes_left ? bins_of(cen, l_clo, l_scale, l_top)
                           : bins_of(cen, r_clo, r_scale, r_top) + (int4)(BIN_RECORDS);
        int kx = k.x, ky = BINS + k.y, kz = 2 * BINS + k.z;
        bins[kx] = level_min16(bins[kx], rec); bin_n[kx] += 1;
        bins[ky] = level_min16(bins[ky], rec); bin_n[ky] += 1;
        bins[kz] = level_min16(bins[kz], rec); bin_n[kz] += 1;
    }
    float8 side_box[2] = {l_box, r_box}, side_cen[2] = {l_cen, r_cen};
    int side_count[2] = {l_at - l_first, r_at - r_first};
    __global float4 *out = chunk_boxes + 8 * c;
    out[0] = side_box[0].lo; out[1] = -side_box[0].hi;
    out[2] = side_cen[0].lo; out[3] = -side_cen[0].hi;
    out[4] = side_box[1].lo; out[5] = -side_box[1].hi;
    out[6] = side_cen[1].lo; out[7] = -side_cen[1].hi;
    // Only run-binned children read their runs (plan_binned_level); they exist only under
    // the level's first level[7] chunks, for which the slots are sized.
    for (int s = 0; s < 2; ++s) {
        int count = side_count[s], slot = 2 * c + s;
        if (!frame_binned[s]) continue;
        runs[slot] = count;
        if (count > 0)
            store_level_bins(run_bins + (size_t)slot * BIN_RECORDS, bins + s * BIN_RECORDS,
                             bin_n + s * BIN_RECORDS, frame_nb[s]);
    }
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
