/* The exact sweep (method="sweep", in place of bin_chunks/evaluate_splits/the partition): all
 * n-1 planes between a node's primitives sorted by centroid,
 * on each axis, from three presorted index lists (list a at lists[a*n_tri ...], each node's
 * segment sorted by (centroid a, triangle index)) kept sorted by stable partitions.
 *
 * Per level, over the chunks of the splitting nodes (chunk = node segment positions, the same
 * positions in all three lists):
 *   sweep_chunk_boxes  union box of each chunk, per axis list
 *   sweep_node_scan    per node: exclusive prefix (forward) and suffix (backward) of the
 *                      chunk boxes, so every chunk knows what lies before and after it
 *   sweep_chunk_eval   per chunk: forward scan writes the left area at every position,
 *                      backward scan forms the metric SA(L)·N(L) + SA(R)·N(R) of every
 *                      plane; the chunk's best per axis (ties: lowest position)
 *   sweep_decide       per node: best over chunks per axis (earliest chunk on ties), then
 *                      over axes (lowest axis on ties), leaf decision
 *   sweep_mark         side of every primitive from the chosen list (first k go left)
 *   sweep_count/emit/scatter/copy: the stable partition of all three lists by that side
 */
#include "common.h"
#include "bins.h"
#include "sweep.h"

__kernel void sweep_chunk_boxes(__global const int4 *chunks, int n_chunks, int n_tri,
                                __global const int *node_mode, __global const int *lists,
                                __global const float4 *prim_lo, __global const float4 *prim_hi,
                                __global float4 *chunk_box /* per chunk: 3 x (lo, hi) */) {
    int c = get_global_id(0);
    if (c >= n_chunks) return;
    int4 chunk = chunks[c];
    if (node_mode[chunk.x] != MODE_BIN) return;
    for (int axis = 0; axis < 3; ++axis) {
        __global const int *list = lists + (size_t)axis * n_tri;
        float4 lo = empty_lo(), hi = empty_hi();
        for (int j = chunk.y; j < chunk.z; ++j) {
            int p = list[j];
            lo = min4(lo, prim_lo[p]); hi = max4(hi, prim_hi[p]);
        }
        chunk_box[6 * c + 2 * axis] = lo;
        chunk_box[6 * c + 2 * axis + 1] = hi;
    }
}

__kernel void sweep_node_scan(__global const int *level, __global const int *node_mode,
                              __global const int *node_chunk_begin,
                              __global const int *node_chunk_end,
                              __global const float4 *chunk_box,
                              __global float4 *chunk_before, __global float4 *chunk_after) {
    int i = level[0] + get_global_id(0);
    if (i >= level[1] || node_mode[i] != MODE_BIN) return;
    int begin = node_chunk_begin[i], end = node_chunk_end[i];
    for (int axis = 0; axis < 3; ++axis) {
        // Forward scan: boxes of the chunks before each chunk.
        float4 lo = empty_lo(), hi = empty_hi();
        for (int c = begin; c < end; ++c) {
            chunk_before[6 * c + 2 * axis] = lo; chunk_before[6 * c + 2 * axis + 1] = hi;
            lo = min4(lo, chunk_box[6 * c + 2 * axis]); hi = max4(hi, chunk_box[6 * c + 2 * axis + 1]);
        }
        // Backward scan: boxes of the chunks after each chunk.
        lo = empty_lo(); hi = empty_hi();
        for (int c = end - 1; c >= begin; --c) {
            chunk_after[6 * c + 2 * axis] = lo; chunk_after[6 * c + 2 * axis + 1] = hi;
            lo = min4(lo, chunk_box[6 * c + 2 * axis]); hi = max4(hi, chunk_box[6 * c + 2 * axis + 1]);
        }
    }
}

__kernel void sweep_chunk_eval(__global const int4 *chunks, int n_chunks, int n_tri,
                               float area_scale, __global const int *node_mode,
                               __global const int *node_first, __global const int *node_count,
                               __global const int *lists, __global const float4 *prim_lo,
                               __global const float4 *prim_hi,
                               __global const float4 *chunk_before,
                               __global const float4 *chunk_after, __global float *left_area,
                               __global float2 *chunk_best /* per chunk: 3 x (metric, k) */) {
    int c = get_global_id(0);
    if (c >= n_chunks) return;
    int4 chunk = chunks[c];
    int node = chunk.x;
    if (node_mode[node] != MODE_BIN) return;
    int first = node_first[node], n = node_count[node];
    for (int axis = 0; axis < 3; ++axis) {
        int best_k;
        float best = sweep_planes(lists + (size_t)axis * n_tri, chunk.y, chunk.z, first, n,
                                  chunk_before[6 * c + 2 * axis],
                                  chunk_before[6 * c + 2 * axis + 1],
                                  chunk_after[6 * c + 2 * axis],
                                  chunk_after[6 * c + 2 * axis + 1], area_scale, prim_lo,
                                  prim_hi, left_area, &best_k);
        chunk_best[3 * c + axis] = (float2)(best, as_float(best_k));
    }
}

__kernel void sweep_decide(__global const int *level, float area_scale, float c_trav,
                           float c_isect, int max_leaf, __global int *node_mode,
                           __global int *node_axis, __global int *node_plane,
                           __global const int *node_chunk_begin,
                           __global const int *node_chunk_end, __global const int *node_count,
                           __global const float4 *node_lo, __global const float4 *node_hi,
                           __global const float2 *chunk_best) {
    int i = level[0] + get_global_id(0);
    if (i >= level[1] || node_mode[i] != MODE_BIN) return;
    float best = INFINITY;
    int best_axis = -1, best_k = -1;
    for (int axis = 0; axis < 3; ++axis) {
        float axis_best = INFINITY;
        int axis_k = -1;
        for (int c = node_chunk_begin[i]; c < node_chunk_end[i]; ++c) {
            float2 b = chunk_best[3 * c + axis];
            if (as_int(b.y) >= 0 && b.x < axis_best) { axis_best = b.x; axis_k = as_int(b.y); }
        }
        if (axis_k >= 0 && axis_best < best) { best = axis_best; best_axis = axis; best_k = axis_k; }
    }
    node_mode[i] = split_decision(node_count[i], best_axis, best,
                                  half_area(node_lo[i], node_hi[i], area_scale),
                                  c_trav, c_isect, max_leaf);
    node_axis[i] = best_axis;
    node_plane[i] = best_k;
}

/* Side of every primitive of a splitting node: the first k of the chosen list go left
 * (index splits: the first n/2 of the x list). */
__kernel void sweep_mark(__global const int4 *chunks, int n_chunks, int n_tri,
                         __global const int *node_mode, __global const int *node_axis,
                         __global const int *node_plane, __global const int *node_first,
                         __global const int *node_count, __global const int *lists,
                         __global uchar *side) {
    int c = get_global_id(0);
    if (c >= n_chunks) return;
    int4 chunk = chunks[c];
    int node = chunk.x, mode = node_mode[node];
    if (!is_split(mode)) return;
    int axis = mode == MODE_MEDIAN ? 0 : node_axis[node];
    int k = mode == MODE_MEDIAN ? node_count[node] / 2 : node_plane[node];
    int first = node_first[node];
    __global const int *list = lists + (size_t)axis * n_tri;
    for (int j = chunk.y; j < chunk.z; ++j) side[list[j]] = (j - first) < k;
}

/* Per chunk and list: left count; from list 0 also the children's boxes and centroid boxes. */
__kernel void sweep_count(__global const int4 *chunks, int n_chunks, int n_tri,
                          __global const int *node_mode, __global const int *lists,
                          __global const uchar *side, __global const float4 *prim_lo,
                          __global const float4 *prim_hi, __global int *chunk_left /* 3/chunk */,
                          __global float4 *chunk_boxes /* 8/chunk */) {
    int c = get_global_id(0);
    if (c >= n_chunks) return;
    int4 chunk = chunks[c];
    if (!is_split(node_mode[chunk.x])) return;
    float4 b[8];
    for (int k = 0; k < 8; ++k) b[k] = (k % 2 == 0) ? empty_lo() : empty_hi();
    for (int axis = 0; axis < 3; ++axis) {
        __global const int *list = lists + (size_t)axis * n_tri;
        int n_left = 0;
        for (int j = chunk.y; j < chunk.z; ++j) {
            int p = list[j];
            int s = side[p];
            n_left += s;
            if (axis == 0) {
                float4 lo = prim_lo[p], hi = prim_hi[p], cen = box_centroid(lo, hi);
                int o = s ? 0 : 4;
                b[o] = min4(b[o], lo); b[o + 1] = max4(b[o + 1], hi);
                b[o + 2] = min4(b[o + 2], cen); b[o + 3] = max4(b[o + 3], cen);
            }
        }
        chunk_left[3 * c + axis] = n_left;
    }
    for (int k = 0; k < 8; ++k) chunk_boxes[8 * c + k] = b[k];
}

__kernel void sweep_emit(__global const int *level, __global const int *node_mode,
                         __global const int *node_left, __global const int *node_chunk_begin,
                         __global const int *node_chunk_end, __global int *node_first,
                         __global int *node_count, __global float4 *node_lo,
                         __global float4 *node_hi, __global float4 *node_clo,
                         __global float4 *node_chi, __global int *node_n_left,
                         __global int *chunk_left, __global const float4 *chunk_boxes) {
    int i = level[0] + get_global_id(0);
    if (i >= level[1] || !is_split(node_mode[i])) return;
    float4 b[8];
    for (int k = 0; k < 8; ++k) b[k] = (k % 2 == 0) ? empty_lo() : empty_hi();
    int n_left[3] = {0, 0, 0};
    for (int c = node_chunk_begin[i]; c < node_chunk_end[i]; ++c) {
        for (int axis = 0; axis < 3; ++axis) {  // exclusive scans in place
            int here = chunk_left[3 * c + axis];
            chunk_left[3 * c + axis] = n_left[axis];
            n_left[axis] += here;
        }
        __global const float4 *in = chunk_boxes + 8 * c;
        for (int k = 0; k < 8; ++k) b[k] = (k % 2 == 0) ? min4(b[k], in[k]) : max4(b[k], in[k]);
    }
    int first = node_first[i], n = node_count[i], left = node_left[i], nl = n_left[0];
    node_n_left[i] = nl;
    node_lo[left] = b[0]; node_hi[left] = b[1]; node_clo[left] = b[2]; node_chi[left] = b[3];
    node_first[left] = first; node_count[left] = nl;
    node_lo[left + 1] = b[4]; node_hi[left + 1] = b[5]; node_clo[left + 1] = b[6]; node_chi[left + 1] = b[7];
    node_first[left + 1] = first + nl; node_count[left + 1] = n - nl;
    node_count[i] = 0;
}

__kernel void sweep_scatter(__global const int4 *chunks, int n_chunks, int n_tri,
                            __global const int *node_mode, __global const int *node_first,
                            __global const int *node_n_left, __global const int *lists,
                            __global const uchar *side, __global const int *chunk_left,
                            __global int *lists_tmp) {
    int c = get_global_id(0);
    if (c >= n_chunks) return;
    int4 chunk = chunks[c];
    int node = chunk.x;
    if (!is_split(node_mode[node])) return;
    int first = node_first[node], nl = node_n_left[node];
    for (int axis = 0; axis < 3; ++axis) {
        size_t base = (size_t)axis * n_tri;
        int before = chunk_left[3 * c + axis];
        int to_left = first + before;
        int to_right = first + nl + (chunk.y - first - before);
        for (int j = chunk.y; j < chunk.z; ++j) {
            int p = lists[base + j];
            if (side[p]) lists_tmp[base + to_left++] = p;
            else lists_tmp[base + to_right++] = p;
        }
    }
}

__kernel void sweep_copy_back(__global const int4 *chunks, int n_chunks, int n_tri,
                              __global const int *node_mode, __global const int *lists_tmp,
                              __global int *lists) {
    int c = get_global_id(0);
    if (c >= n_chunks) return;
    int4 chunk = chunks[c];
    if (!is_split(node_mode[chunk.x])) return;
    for (int axis = 0; axis < 3; ++axis) {
        size_t base = (size_t)axis * n_tri;
        for (int j = chunk.y; j < chunk.z; ++j) lists[base + j] = lists_tmp[base + j];
    }
}
