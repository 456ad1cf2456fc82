/* Per-level plan (host bookkeeping moved to the device): one work-item walks the level's
 * nodes in order and decides what each needs, so that nothing a node does not need is run:
 *   one primitive                      -> leaf, no work
 *   at most subtree_threshold prims    -> deferred to the subtree kernel (MODE_SMALL)
 *   no centroid extent, or too deep    -> split by index (MODE_MEDIAN), no binning
 *   otherwise                          -> binned (MODE_BIN)
 * Nodes that will be partitioned get ceil(n / CHUNK) chunks (node, begin, end, bin_slot);
 * the chunks of binned nodes with more than one chunk also get consecutive bin slots
 * (bin_chunks' output rows; -1 elsewhere), so bin storage scales with n / CHUNK.
 * node_odd[i]: a level's data lives in position buffer `odd` (the parity of the level's
 * index in this build, which need not be its depth: forests start deeper) -- the partition
 * scatters from one buffer into the other instead of copying back (see builder.py).
 * level[] = {begin, end, n_chunks, n_small, next_end}: plan_level moves [begin, end) on to
 * the level that allocate_children announced in next_end; the host reads it once per level.
 */
#include "common.h"

__kernel void plan_level(__global int *level, int depth, int odd, int subtree_threshold,
                         int max_leaf,
                         __global const int *node_first, __global const int *node_count,
                         __global const float4 *node_clo, __global const float4 *node_chi,
                         __global int *node_mode, __global int *node_chunk_begin,
                         __global int *node_chunk_end, __global int4 *chunks,
                         __global int *small_nodes, __global int *small_depth,
                         __global uchar *node_odd) {
    int begin = level[1], end = level[4];
    level[0] = begin;
    level[1] = end;
    int n_chunks = 0, n_small = level[3], n_slots = 0;
    for (int i = begin; i < end; ++i) {
        int n = node_count[i];
        float4 extent = node_chi[i] - node_clo[i];
        int mode;
        if (n == 1) {
            mode = MODE_LEAF;
        } else if (n <= subtree_threshold) {
            mode = MODE_SMALL;
            small_depth[n_small] = depth;
            small_nodes[n_small++] = i;
        } else if (depth >= SAH_DEPTH_LIMIT || !(extent.x > 0.0f || extent.y > 0.0f || extent.z > 0.0f)) {
            mode = n <= max_leaf ? MODE_LEAF : MODE_MEDIAN;
        } else {
            mode = MODE_BIN;
        }
        node_mode[i] = mode;
        node_odd[i] = odd;  // which of the two position buffers holds the node's data
        node_chunk_begin[i] = n_chunks;
        if (mode == MODE_BIN || mode == MODE_MEDIAN) {
            int first = node_first[i];
            int binned = mode == MODE_BIN && n > CHUNK;
            for (int b = 0; b < n; b += CHUNK)
                chunks[n_chunks++] = (int4)(i, first + b, first + min(b + CHUNK, n),
                                            binned ? n_slots++ : -1);
        }
        node_chunk_end[i] = n_chunks;
    }
    level[2] = n_chunks;
    level[3] = n_small;
}

/* Child allocation, in level order so the numbering never depends on scheduling:
 * the k-th splitting node of the level gets children end + 2k and end + 2k + 1. */
__kernel void allocate_children(__global int *level, __global const int *node_mode,
                                __global int *node_left) {
    int begin = level[0], end = level[1];
    int next = end;
    for (int i = begin; i < end; ++i) {
        int mode = node_mode[i];
        if (mode == MODE_SPLIT_BIN || mode == MODE_MEDIAN) {
            node_left[i] = next;
            next += 2;
        } else {
            node_left[i] = -1;
        }
    }
    level[4] = next;
}
