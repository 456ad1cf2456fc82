/* Per-level plan (host bookkeeping moved to the device): one work-item walks the level's
 * nodes in order and decides what each needs (bins.h plan_mode), so that nothing a node does
 * not need is run:
 *   one primitive                      -> leaf, no work
 *   at most subtree_threshold prims    -> deferred to the subtree kernel (MODE_SMALL)
 *   no centroid extent, or too deep    -> split by index (MODE_MEDIAN), no binning
 *   otherwise                          -> binned (MODE_BIN)
 * and gives the nodes that will be partitioned their chunks, each one work-item of the
 * level's kernels.
 * node_odd[i]: a level's data lives in position buffer `odd` (the parity of the level's
 * index in this build, which need not be its depth: forests start deeper) -- the partition
 * scatters from one buffer into the other instead of copying back (see builder.py).
 * level[] = {begin, end, n_chunks, n_small, next_end, n_nodes, n_fresh}: plan_level moves
 * [begin, end) on to the level that allocate_children announced in next_end; the host reads
 * it once per level.
 */
#include "common.h"
#include "bins.h"

/* A node's plan (bins.h plan_mode), recorded with the buffer its data is in (node_odd); a
 * deferred node joins the small list, in node order. */
inline int decide_node(int i, int n, float4 extent, int depth, int odd, int subtree_threshold,
                       int max_leaf, __global int *node_mode, __global uchar *node_odd,
                       __global int *small_nodes, __global int *small_depth, int *n_small) {
    int mode = plan_mode(n, extent, depth, subtree_threshold, max_leaf);
    if (mode == MODE_SMALL) {
        small_depth[*n_small] = depth;
        small_nodes[(*n_small)++] = i;
    }
    node_mode[i] = mode;
    node_odd[i] = odd;
    return mode;
}

/* The sweep's plan: ceil(n / CHUNK) chunks (node, begin, end, -1) per partitioned node. */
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
    int n_chunks = 0, n_small = level[3];
    for (int i = begin; i < end; ++i) {
        int n = node_count[i];
        int mode = decide_node(i, n, node_chi[i] - node_clo[i], depth, odd, subtree_threshold,
                               max_leaf, node_mode, node_odd, small_nodes, small_depth,
                               &n_small);
        node_chunk_begin[i] = n_chunks;
        if (mode == MODE_BIN || mode == MODE_MEDIAN) {
            int first = node_first[i];
            for (int b = 0; b < n; b += CHUNK)
                chunks[n_chunks++] = (int4)(i, first + b, first + min(b + CHUNK, n), -1);
        }
        node_chunk_end[i] = n_chunks;
    }
    level[2] = n_chunks;
    level[3] = n_small;
}

/* The binned plan. A binned node's bins were made by its parent's partition, one slot per
 * parent chunk ("runs": the primitives that chunk sent to this child, consecutive in the
 * child's range); emit_offsets left the node its runs' slots as node_chunk_begin (first
 * slot, stride 2: a parent chunk c wrote slots 2c and 2c + 1) and node_chunk_end (end
 * slot), or node_chunk_begin -1 when there are none (the roots, children of index splits).
 * Chunks group consecutive runs up to CHUNK primitives (runs[slot] = their counts), and
 * chunk_runs[c] = (first slot, end slot) names the runs of chunk c, so that
 * evaluate_splits and emit_offsets read the level's bins and left counts off its runs
 * instead of the primitives. A binned node without runs gets ceil(n / CHUNK) chunks with
 * fresh slots (2 * the previous level's chunk count + k, past every run slot in use), which
 * bin_chunks fills: chunks[c].w = that slot, -1 elsewhere. Median nodes get plain chunks.
 * Two consecutive groups hold more than CHUNK, so a node gets at most 2 ceil(n / CHUNK) - 1
 * chunks. */
__kernel void plan_binned_level(__global int *level, int depth, int odd,
                                int subtree_threshold, int max_leaf, int first_level,
                                __global const int *node_first, __global const int *node_count,
                                __global const float4 *node_clo,
                                __global const float4 *node_chi, __global int *node_mode,
                                __global int *node_chunk_begin, __global int *node_chunk_end,
                                __global int4 *chunks, __global int2 *chunk_runs,
                                __global const int *runs, __global int *small_nodes,
                                __global int *small_depth, __global uchar *node_odd) {
    int begin = level[1], end = level[4];
    // Slots: the previous level's partition wrote 2 per chunk of its first level[7] chunks
    // (the run-binned ones); fresh slots follow them.
    int fresh = 2 * level[7];
    level[0] = begin;
    level[1] = end;
    int n_chunks = 0, n_small = level[3], n_fresh = 0;
    for (int i = begin; i < end; ++i) {
        int n = node_count[i];
        int mode = decide_node(i, n, node_chi[i] - node_clo[i], depth, odd, subtree_threshold,
                               max_leaf, node_mode, node_odd, small_nodes, small_depth,
                               &n_small);
        int run_first = first_level ? -1 : node_chunk_begin[i];  // read before overwriting
        int run_end = node_chunk_end[i];
        if (mode == MODE_BIN && n <= DIRECT_BIN_MAX) continue;  // chunks after the others
        node_chunk_begin[i] = n_chunks;
        int first = node_first[i];
        if (mode == MODE_BIN && run_first >= 0) {
            int at = first, group_n = 0, group_run = run_first;
            for (int r = run_first; r < run_end; r += 2) {
                int count = runs[r];
                if (group_n > 0 && group_n + count > CHUNK) {
                    chunk_runs[n_chunks] = (int2)(group_run, r);
                    chunks[n_chunks++] = (int4)(i, at, at + group_n, -1);
                    at += group_n; group_n = 0; group_run = r;
                }
                group_n += count;
            }
            chunk_runs[n_chunks] = (int2)(group_run, run_end);
            chunks[n_chunks++] = (int4)(i, at, at + group_n, -1);
        } else if (mode == MODE_BIN || mode == MODE_MEDIAN) {
            for (int b = 0; b < n; b += CHUNK) {
                int slot = mode == MODE_BIN ? fresh + n_fresh++ : -1;
                chunk_runs[n_chunks] = (int2)(slot, slot + 2);
                chunks[n_chunks++] = (int4)(i, first + b, first + min(b + CHUNK, n), slot);
            }
        }
        node_chunk_end[i] = n_chunks;
    }
    // Nodes of at most DIRECT_BIN_MAX primitives: one chunk each, binned by evaluate_splits
    // from their primitives. Their children are never run-binned, so their chunks come last
    // and the partition's slots scale with the first level[7] chunks only: a build of many
    // small level nodes (a low subtree_threshold) holds no bins per node.
    level[7] = n_chunks;
    for (int i = begin; i < end; ++i) {
        int n = node_count[i];
        if (node_mode[i] != MODE_BIN || n > DIRECT_BIN_MAX) continue;
        int first = node_first[i];
        node_chunk_begin[i] = n_chunks;
        chunk_runs[n_chunks] = (int2)(DIRECT_RUNS, DIRECT_RUNS);
        chunks[n_chunks++] = (int4)(i, first, first + n, -1);
        node_chunk_end[i] = n_chunks;
    }
    level[2] = n_chunks;
    level[3] = n_small;
    level[6] = n_fresh;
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
