/* Treelet restructuring (Karras and Aila 2013, "Fast parallel construction of high-quality
 * bounding volume hierarchies"), one work-item per treelet root, with leaf collapsing.
 *
 * The tree is in pointer form here (left/right need not be adjacent); the host lays it out
 * again afterwards. Its leaves hold one primitive each (the host splits the greedy build's
 * leaves first), and every node carries its primitive count and its optimal cost: the SAH
 * cost of its subtree when any of its subtrees of at most max_leaf primitives may be
 * collapsed into one leaf, node_cost(n, area, interior) below. The host collapses the tree
 * by the same rule at the end, so primitives regroup across the greedy leaves.
 *
 * A launch takes the roots of one depth: their subtrees are disjoint, so work-items never
 * touch each other's nodes, and launching the depths deepest first makes a pass bottom-up
 * (a treelet leaf's cost is final when its treelet is solved).
 *
 * The treelet of a root: start from its two children, then expand the treelet leaf of the
 * largest area that is an interior node (the first such one on ties) until it has
 * TREELET_LEAVES leaves or nothing to expand. Its internal topology is re-solved optimally
 * by dynamic programming over subsets of its leaves.
 *
 * Arithmetic contract (the numpy twin, service/engine/optimize_twin.py, repeats it): float32,
 * FP_CONTRACT off, areas by common.h half_area, node_cost as
 * written, partitions tried in one fixed order with strict <, and a treelet is rewritten
 * only when the optimum beats its current topology, costed the same way, by the factor
 * ACCEPT: the float32 costs are within ~1e-6 of their exact values, so every accepted change
 * lowers the exact cost.
 */
#include "common.h"

/* TREELET_LEAVES: from the host (service/engine/optimize.py), at most 7. */
#define SUBSETS (1 << TREELET_LEAVES)
#define ACCEPT (1.0f - 0x1p-16f)

inline int leaf_position(int mask) { return 31 - clz(mask); } /* mask has one bit */

/* A node's optimal cost: one leaf of its n primitives, or an interior node over children
 * of summed cost `children`, whichever is cheaper (the leaf on ties). */
inline float node_cost(int n, float area, float children, float c_trav, float c_isect,
                       int max_leaf) {
    float interior = c_trav * area + children;
    float leaf = n <= max_leaf ? (c_isect * area) * (float)n : INFINITY;
    return leaf <= interior ? leaf : interior;
}

__kernel void restructure_treelets(int n_roots, int root_offset, float scale, float c_trav,
                                   float c_isect, int max_leaf,
                                   __global const int *roots,
                                   __global float4 *lo, __global float4 *hi,
                                   __global int *left, __global int *right,
                                   __global int *count, __global float *cost_of,
                                   __global int *changed) {
    int gid = get_global_id(0);
    if (gid >= n_roots) return;
    int root = roots[root_offset + gid];

    /* Step 1: form the treelet. internal[0] is the root; internal[j] for j > 0 were
     * expanded in that order, so each one's children are leaves or later internals. */
    int leaf[TREELET_LEAVES];
    int internal[TREELET_LEAVES - 1];
    leaf[0] = left[root];
    leaf[1] = right[root];
    internal[0] = root;
    int k = 2, n_internal = 1;
    while (k < TREELET_LEAVES) {
        int best = -1;
        float best_area = -1.0f;
        for (int i = 0; i < k; ++i) {
            if (left[leaf[i]] < 0) continue;
            float a = half_area(lo[leaf[i]], hi[leaf[i]], scale);
            if (a > best_area) { best_area = a; best = i; }
        }
        if (best < 0) break;
        int node = leaf[best];
        internal[n_internal++] = node;
        leaf[best] = left[node];
        leaf[k++] = right[node];
    }
    changed[root_offset + gid] = 0;

    /* Step 2: boxes, areas, counts and optimal costs of every subset of leaves. */
    float4 box_lo[SUBSETS], box_hi[SUBSETS];
    float area[SUBSETS], cost[SUBSETS];
    int part[SUBSETS], prims[SUBSETS];
    int full = (1 << k) - 1;
    for (int s = 1; s <= full; ++s) {
        int low = s & -s;
        if (s == low) {
            int i = leaf_position(s);
            box_lo[s] = lo[leaf[i]];
            box_hi[s] = hi[leaf[i]];
            area[s] = 0.0f;
            cost[s] = cost_of[leaf[i]];
            prims[s] = count[leaf[i]];
            part[s] = 0;
            continue;
        }
        box_lo[s] = min4(box_lo[s ^ low], box_lo[low]);
        box_hi[s] = max4(box_hi[s ^ low], box_hi[low]);
        area[s] = half_area(box_lo[s], box_hi[s], scale);
        prims[s] = prims[s ^ low] + prims[low];
        /* Partitions {P, S\P} with the lowest leaf in P, P from the largest down. */
        int rest = s ^ low, sub = rest, best_p = 0;
        float best = INFINITY;
        do {
            sub = (sub - 1) & rest;
            int p = sub | low;
            float c = cost[p] + cost[s ^ p];
            if (c < best) { best = c; best_p = p; }
        } while (sub != 0);
        cost[s] = node_cost(prims[s], area[s], best, c_trav, c_isect, max_leaf);
        part[s] = best_p;
    }

    /* Step 3: the current topology's cost, the same way: internals from the last formed. */
    int mask[TREELET_LEAVES - 1];
    float current[TREELET_LEAVES - 1];
    for (int j = n_internal - 1; j >= 0; --j) {
        int node = internal[j];
        int kids[2] = {left[node], right[node]};
        int m[2];
        float c[2];
        for (int side = 0; side < 2; ++side) {
            m[side] = 0;
            c[side] = 0.0f;
            for (int i = 0; i < k; ++i)
                if (leaf[i] == kids[side]) { m[side] = 1 << i; c[side] = cost[1 << i]; }
            for (int q = j + 1; q < n_internal; ++q)
                if (internal[q] == kids[side]) { m[side] = mask[q]; c[side] = current[q]; }
        }
        mask[j] = m[0] | m[1];
        current[j] = node_cost(prims[mask[j]], area[mask[j]], c[0] + c[1], c_trav, c_isect,
                               max_leaf);
    }
    if (!(cost[full] < current[0] * ACCEPT)) {
        cost_of[root] = current[0];
        return;
    }

    /* Step 4: rewrite the internals breadth-first from the root, reusing their slots. */
    int queue_node[TREELET_LEAVES - 1], queue_mask[TREELET_LEAVES - 1];
    int head = 0, tail = 1, next_slot = 1;
    queue_node[0] = root;
    queue_mask[0] = full;
    cost_of[root] = cost[full];
    while (head < tail) {
        int node = queue_node[head], s = queue_mask[head];
        ++head;
        int halves[2] = {part[s], s ^ part[s]};
        int kid[2];
        for (int side = 0; side < 2; ++side) {
            int m = halves[side];
            if ((m & (m - 1)) == 0) {
                kid[side] = leaf[leaf_position(m)];
            } else {
                kid[side] = internal[next_slot++];
                lo[kid[side]] = box_lo[m];
                hi[kid[side]] = box_hi[m];
                count[kid[side]] = prims[m];
                cost_of[kid[side]] = cost[m];
                queue_node[tail] = kid[side];
                queue_mask[tail] = m;
                ++tail;
            }
        }
        left[node] = kid[0];
        right[node] = kid[1];
    }
    changed[root_offset + gid] = 1;
}

/* The optimiser's bottom-up costs and its final collapse, over a tree of one-primitive
 * leaves, CHUNK nodes a work-item (service/engine/optimize.py subtree_costs and collapsed
 * are their numpy twins, operation for operation). */

/* Leaves: count 1 and cost c_isect * area; interior nodes 0 until their level sets them. */
__kernel void leaf_costs(int n_nodes, float scale, float c_isect,
                         __global const float4 *lo, __global const float4 *hi,
                         __global const int *left, __global int *count,
                         __global float *cost_of) {
    int begin = get_global_id(0) * CHUNK, end = min(begin + CHUNK, n_nodes);
    for (int i = begin; i < end; ++i) {
        int leaf = left[i] < 0;
        count[i] = leaf;
        cost_of[i] = leaf ? c_isect * half_area(lo[i], hi[i], scale) : 0.0f;
    }
}

/* One depth's interior nodes (nodes[node_offset ...]), whose children are final. */
__kernel void interior_costs(int n_nodes, int node_offset, float scale, float c_trav,
                             float c_isect, int max_leaf, __global const int *nodes,
                             __global const float4 *lo, __global const float4 *hi,
                             __global const int *left, __global const int *right,
                             __global int *count, __global float *cost_of) {
    int begin = get_global_id(0) * CHUNK, end = min(begin + CHUNK, n_nodes);
    for (int j = begin; j < end; ++j) {
        int node = nodes[node_offset + j];
        int l = left[node], r = right[node];
        int n = count[l] + count[r];
        count[node] = n;
        cost_of[node] = node_cost(n, half_area(lo[node], hi[node], scale),
                                  cost_of[l] + cost_of[r], c_trav, c_isect, max_leaf);
    }
}

/* Whether each node is cheaper as one leaf (leaves are). */
__kernel void leaf_choices(int n_nodes, float scale, float c_trav, float c_isect,
                           int max_leaf, __global const float4 *lo, __global const float4 *hi,
                           __global const int *left, __global const int *right,
                           __global const int *count, __global const float *cost_of,
                           __global uchar *as_leaf) {
    int begin = get_global_id(0) * CHUNK, end = min(begin + CHUNK, n_nodes);
    for (int i = begin; i < end; ++i) {
        int l = left[i];
        if (l < 0) {
            as_leaf[i] = 1;
            continue;
        }
        float area = half_area(lo[i], hi[i], scale);
        float interior = c_trav * area + (cost_of[l] + cost_of[right[i]]);
        float leaf = count[i] <= max_leaf ? (c_isect * area) * (float)count[i] : INFINITY;
        as_leaf[i] = leaf <= interior;
    }
}

/* The layout's primitive slots (pointer_tree.primitive_slots is the twin): one depth's
 * interior nodes pass their first slot down, the right child after the left's count. */
__kernel void pass_slots_down(int n_nodes, int node_offset, __global const int *nodes,
                              __global const int *left, __global const int *right,
                              __global const int *count, __global int *first) {
    int begin = get_global_id(0) * CHUNK, end = min(begin + CHUNK, n_nodes);
    for (int j = begin; j < end; ++j) {
        int node = nodes[node_offset + j];
        int l = left[node], start = first[node];
        first[l] = start;
        first[right[node]] = start + count[l];
    }
}

/* Every one-primitive leaf's primitive into its slot. */
__kernel void place_primitives(int n_nodes, __global const int *prim,
                               __global const int *first, __global int *prim_index) {
    int begin = get_global_id(0) * CHUNK, end = min(begin + CHUNK, n_nodes);
    for (int i = begin; i < end; ++i)
        if (prim[i] >= 0) prim_index[first[i]] = prim[i];
}

/* The greedy tree's leaves split into leaves of one primitive (pointer_tree.split_leaves
 * is the twin, slot for slot): the greedy nodes keep their boxes (w = 0); each greedy leaf,
 * one after another in a work-item, is halved round by round, its first half left, its
 * split nodes' children numbered where the twin's rounds put them (round r's first free
 * slot plus twice the splits of round r before this leaf's, from the host), and the boxes
 * are the primitives' (min and max of the three corners, in corner order) and their
 * unions, children bottom-up (left operand first, as np.minimum). MAX_SPLIT bounds a leaf's
 * count (options.py: max_leaf_size <= 255). */
#define MAX_SPLIT 256

__kernel void greedy_boxes(int n_nodes, __global const float *node_min,
                           __global const float *node_max, __global float4 *lo,
                           __global float4 *hi) {
    int begin = get_global_id(0) * CHUNK, end = min(begin + CHUNK, n_nodes);
    for (int i = begin; i < end; ++i) {
        lo[i] = (float4)(node_min[3 * i], node_min[3 * i + 1], node_min[3 * i + 2], 0.0f);
        hi[i] = (float4)(node_max[3 * i], node_max[3 * i + 1], node_max[3 * i + 2], 0.0f);
    }
}

__kernel void split_greedy_leaves(int n_leaves, int n_rounds, __global const int *slots,
                                  __global const int *greedy_first,
                                  __global const int *greedy_count,
                                  __global const int *prim_index, __global const float *tri,
                                  __global const int *round_free,
                                  __global const int *split_offset,
                                  __global float4 *lo, __global float4 *hi,
                                  __global int *left, __global int *right,
                                  __global int *prim) {
    int begin = get_global_id(0) * CHUNK, end = min(begin + CHUNK, n_leaves);
    int node_of[2][MAX_SPLIT], first_of[2][MAX_SPLIT], count_of[2][MAX_SPLIT];
    int split[MAX_SPLIT];
    for (int i = begin; i < end; ++i) {
        int cur = 0, n_cur = 1, n_split = 0;
        node_of[0][0] = slots[i];
        first_of[0][0] = greedy_first[i];
        count_of[0][0] = greedy_count[i];
        for (int r = 0; n_cur > 0 && r < n_rounds + 1; ++r) {
            int n_next = 0, j = 0;
            for (int q = 0; q < n_cur; ++q) {
                int node = node_of[cur][q], f = first_of[cur][q], n = count_of[cur][q];
                if (n == 1) {
                    int p = prim_index[f];
                    __global const float *t = tri + 9 * p;
                    float4 v0 = (float4)(t[0], t[1], t[2], 0.0f);
                    float4 v1 = (float4)(t[3], t[4], t[5], 0.0f);
                    float4 v2 = (float4)(t[6], t[7], t[8], 0.0f);
                    prim[node] = p;
                    lo[node] = min4(min4(v0, v1), v2);
                    hi[node] = max4(max4(v0, v1), v2);
                    continue;
                }
                int kid = round_free[r] + 2 * (split_offset[r * n_leaves + i] + j);
                ++j;
                left[node] = kid;
                right[node] = kid + 1;
                split[n_split++] = node;
                int larger = (n + 1) / 2;
                node_of[1 - cur][n_next] = kid;
                first_of[1 - cur][n_next] = f;
                count_of[1 - cur][n_next++] = larger;
                node_of[1 - cur][n_next] = kid + 1;
                first_of[1 - cur][n_next] = f + larger;
                count_of[1 - cur][n_next++] = n - larger;
            }
            cur = 1 - cur;
            n_cur = n_next;
        }
        for (int q = n_split - 1; q >= 0; --q) {
            int node = split[q];
            lo[node] = min4(lo[left[node]], lo[right[node]]);
            hi[node] = max4(hi[left[node]], hi[right[node]]);
        }
    }
}

/* The laid-out tree's boxes, first slots and counts (pointer_tree.gather_layout is the
 * twin): new slot i takes node order[i]'s, interior nodes counting 0. */
__kernel void gather_layout(int n_nodes, __global const int *order,
                            __global const int *new_left, __global const float4 *lo,
                            __global const float4 *hi, __global const int *first,
                            __global const int *count, __global float *node_min,
                            __global float *node_max, __global int *new_first,
                            __global int *new_count) {
    int begin = get_global_id(0) * CHUNK, end = min(begin + CHUNK, n_nodes);
    for (int i = begin; i < end; ++i) {
        int old = order[i];
        float4 a = lo[old], b = hi[old];
        node_min[3 * i] = a.x;
        node_min[3 * i + 1] = a.y;
        node_min[3 * i + 2] = a.z;
        node_max[3 * i] = b.x;
        node_max[3 * i + 1] = b.y;
        node_max[3 * i + 2] = b.z;
        new_first[i] = first[old];
        new_count[i] = new_left[i] >= 0 ? 0 : count[old];
    }
}
