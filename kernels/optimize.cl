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
 * FP_CONTRACT off, areas by common.h half_area, node_cost as written, partitions tried in one
 * fixed order with strict <, and a treelet is rewritten only when the optimum beats its
 * current topology, costed the same way, by the factor ACCEPT: the float32 costs are within
 * ~1e-6 of their exact values, so every accepted change lowers the exact cost.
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
        box_lo[s] = fmin(box_lo[s ^ low], box_lo[low]);
        box_hi[s] = fmax(box_hi[s ^ low], box_hi[low]);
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
