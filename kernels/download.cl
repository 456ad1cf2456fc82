/* The download: the finished nodes, compacted into the arrays the host returns (boxes as
 * packed (x, y, z) rows, left and right links, first, count, depth). On a device that
 * computes on the host's memory those arrays are the host's own (builder.py), so these
 * kernels are the whole download; elsewhere the host copies them as they are. Copies only:
 * the same bits.
 *
 * pack_nodes: nodes [0, n_nodes) as they are (the level nodes, or every node of a build
 * without subtrees), one work-item per CHUNK nodes. pack_subtrees: one work-item per small
 * node, its descendants moved from the slots build_subtrees wrote them to
 * (subtree_slot[k] + l - 1) to their place in the compacted tree (subtree_offset[k] + l - 1),
 * links renumbered, depths from the small node's down (with_depth). */
#include "common.h"

inline int pack_node(int src, int dst, int shift, __global const float4 *node_lo,
                      __global const float4 *node_hi, __global const int *node_left,
                      __global const int *node_first, __global const int *node_count,
                      __global float *out_min, __global float *out_max, __global int *out_left,
                      __global int *out_right, __global int *out_first,
                      __global int *out_count) {
    vstore3(node_lo[src].xyz, dst, out_min);
    vstore3(node_hi[src].xyz, dst, out_max);
    int left = node_left[src];
    left = left >= 0 ? left - shift : -1;
    out_left[dst] = left;
    out_right[dst] = left >= 0 ? left + 1 : -1;
    out_first[dst] = node_first[src];
    out_count[dst] = node_count[src];
    return left;  /* in the compact numbering */
}

__kernel void pack_nodes(int n_nodes, __global const float4 *node_lo,
                         __global const float4 *node_hi, __global const int *node_left,
                         __global const int *node_first, __global const int *node_count,
                         __global float *out_min, __global float *out_max,
                         __global int *out_left, __global int *out_right,
                         __global int *out_first, __global int *out_count) {
    int begin = get_global_id(0) * CHUNK;
    int end = min(begin + CHUNK, n_nodes);
    for (int i = begin; i < end; ++i)
        (void)pack_node(i, i, 0, node_lo, node_hi, node_left, node_first, node_count, out_min,
                  out_max, out_left, out_right, out_first, out_count);
}

__kernel void pack_subtrees(__global const int *small_nodes, __global const int *small_depth,
                            int n_small, int with_depth, __global const int *subtree_slot,
                            __global const int *subtree_size,
                            __global const int *subtree_offset,
                            __global const float4 *node_lo, __global const float4 *node_hi,
                            __global const int *node_left, __global const int *node_first,
                            __global const int *node_count, __global float *out_min,
                            __global float *out_max, __global int *out_left,
                            __global int *out_right, __global int *out_first,
                            __global int *out_count, __global int *out_depth) {
    int k = get_global_id(0);
    if (k >= n_small) return;
    int root = small_nodes[k];
    int slot = subtree_slot[k], offset = subtree_offset[k], shift = slot - offset;
    // The small node keeps its index (pack_nodes copied it); only its link moves.
    int root_left = pack_node(root, root, shift, node_lo, node_hi, node_left, node_first,
                              node_count, out_min, out_max, out_left, out_right, out_first,
                              out_count);
    if (with_depth && root_left >= 0)
        out_depth[root_left] = out_depth[root_left + 1] = small_depth[k] + 1;
    // Children come after their parent in slot order, so a parent's depth is known first.
    for (int l = 0; l < subtree_size[k]; ++l) {
        int dst = offset + l;
        int child = pack_node(slot + l, dst, shift, node_lo, node_hi, node_left, node_first,
                              node_count, out_min, out_max, out_left, out_right, out_first,
                              out_count);
        if (with_depth && child >= 0)
            out_depth[child] = out_depth[child + 1] = out_depth[dst] + 1;
    }
}
