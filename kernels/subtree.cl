/* Small subtrees in one launch: every node the plan deferred (MODE_SMALL: at most
 * subtree_threshold primitives) is finished by one work-item, all of them in a single launch,
 * instead of one level-by-level round trip per remaining depth. The rules are those of the
 * level kernels (bins.h), applied depth first with an explicit stack.
 *
 * Nodes are written to scratch at slots [2*first, 2*first + 2n - 1) (local numbering, root =
 * local 0): the ranges of different small nodes never overlap, so no allocation is shared.
 * relocate_subtrees then moves them after the level nodes, in small-list order.
 */
#include "common.h"
#include "bins.h"

#define STACK_SIZE (MAX_DEPTH + 2)

__kernel void build_subtrees(__global const int *small_nodes, __global const int *small_depth,
                             __global const uchar *node_odd,
                             int n_small, float area_scale,
                             float c_trav, float c_isect, int max_leaf, int adaptive,
                             __global const int *node_first, __global const int *node_count,
                             __global const float4 *node_lo, __global const float4 *node_hi,
                             __global const float4 *node_clo, __global const float4 *node_chi,
                             __global int *idx_even, __global int *idx_odd,
                             __global float4 *lo_even, __global float4 *hi_even,
                             __global float4 *lo_odd, __global float4 *hi_odd,
                             __global float4 *t_lo, __global float4 *t_hi,
                             __global int *t_first, __global int *t_count, __global int *t_left,
                             __global int *subtree_size) {
    int k = get_global_id(0);
    if (k >= n_small) return;
    int root = small_nodes[k];
    int root_first = node_first[root];
    // Two position buffers, as in the level loop: a node's data is in buffer `odd`, its
    // partition writes the children into the other one, so nothing is copied back. The
    // small node's data is where its level left it (node_odd).
    __global int *idx_of[2] = {idx_even, idx_odd};
    __global float4 *lo_of[2] = {lo_even, lo_odd}, *hi_of[2] = {hi_even, hi_odd};
    int base = 2 * root_first;  // scratch slots of this subtree
    t_lo[base] = node_lo[root]; t_hi[base] = node_hi[root];
    t_first[base] = root_first; t_count[base] = node_count[root];
    // Stack entries: local node, depth, buffer, and the node's centroid bounds (computed by
    // the parent's partition pass, so no node reads its primitives an extra time for them).
    int stack_node[STACK_SIZE], stack_depth[STACK_SIZE];
    uchar stack_odd[STACK_SIZE];
    float4 stack_clo[STACK_SIZE], stack_chi[STACK_SIZE];
    int top = 0, used = 1;
    stack_node[top] = 0; stack_depth[top] = small_depth[k]; stack_odd[top] = node_odd[root];
    stack_clo[top] = node_clo[root]; stack_chi[top++] = node_chi[root];
    float4 bin_lo[3 * BINS], bin_hi[3 * BINS];
    int bin_n[3 * BINS];
    while (top > 0) {
        --top;
        int here = stack_node[top], depth = stack_depth[top], odd = stack_odd[top];
        float4 c_lo = stack_clo[top], c_hi = stack_chi[top];
        __global int *idx = idx_of[odd];
        __global const float4 *pos_lo = lo_of[odd], *pos_hi = hi_of[odd];
        int slot = base + here;
        int first = t_first[slot], n = t_count[slot];
        t_left[slot] = -1;
        float4 extent = c_hi - c_lo;
        int mode = MODE_LEAF, axis = -1, plane = -1, nb = BINS, n_left = n / 2;
        float4 scale = (float4)(0.0f);
        if (n == 1) {
            mode = MODE_LEAF;
        } else if (depth >= SAH_DEPTH_LIMIT ||
                   !(extent.x > 0.0f || extent.y > 0.0f || extent.z > 0.0f)) {
            mode = n <= max_leaf ? MODE_LEAF : MODE_MEDIAN;
        } else if (n == 2) {
            // Two primitives: every plane between them splits {a} | {b}, so the bins' answer
            // is known without binning (same float32 operations, same result): the first
            // binnable axis, plane 0, metric SA(left) * 1 + SA(right) * 1, where the left
            // one is in bin 0 (its centroid is the node's minimum on that axis).
            nb = bins_for(n, adaptive);
            scale = bin_scales(extent, nb);
            axis = scale.x > 0.0f ? 0 : (scale.y > 0.0f ? 1 : (scale.z > 0.0f ? 2 : -1));
            float best = INFINITY;
            if (axis >= 0) {
                plane = 0;
                float4 lo_a = pos_lo[first], hi_a = pos_hi[first];
                float4 lo_b = pos_lo[first + 1], hi_b = pos_hi[first + 1];
                int a_left = axis_of(box_centroid(lo_a, hi_a), axis) == axis_of(c_lo, axis);
                float area_a = half_area(lo_a, hi_a, area_scale);
                float area_b = half_area(lo_b, hi_b, area_scale);
                best = a_left ? area_a * 1.0f + area_b * 1.0f : area_b * 1.0f + area_a * 1.0f;
            }
            mode = split_decision(n, axis, best, half_area(t_lo[slot], t_hi[slot], area_scale),
                                  c_trav, c_isect, max_leaf);
            n_left = 1;
        } else {
            nb = bins_for(n, adaptive);
            scale = bin_scales(extent, nb);
            clear_bins(bin_lo, bin_hi, bin_n, nb);
            accumulate_bins(first, first + n, pos_lo, pos_hi, c_lo, scale, nb, bin_lo, bin_hi,
                            bin_n);
            float best = best_bin_plane(bin_lo, bin_hi, bin_n, nb, scale, area_scale, &axis,
                                        &plane);
            mode = split_decision(n, axis, best, half_area(t_lo[slot], t_hi[slot], area_scale),
                                  c_trav, c_isect, max_leaf);
            if (mode == MODE_SPLIT_BIN) {  // the left count, read off the bins
                n_left = 0;
                for (int b = 0; b <= plane; ++b) n_left += bin_n[axis * BINS + b];
            }
        }
        if (mode == MODE_LEAF) {
            // The download reads buffer 0: a leaf in buffer 1 sends its indices home.
            if (odd)
                for (int j = first; j < first + n; ++j) idx_even[j] = idx_odd[j];
            continue;
        }
        // Stable partition in one pass into the other buffer: the left count is known, so
        // both sides are written forward in order.
        __global int *to_idx = idx_of[!odd];
        __global float4 *to_lo = lo_of[!odd], *to_hi = hi_of[!odd];
        float4 llo = empty_lo(), lhi = empty_hi(), lclo = empty_lo(), lchi = empty_hi();
        float4 rlo = empty_lo(), rhi = empty_hi(), rclo = empty_lo(), rchi = empty_hi();
        int to_left = first, to_right = first + n_left;
        float lo_c = axis >= 0 ? axis_of(c_lo, axis) : 0.0f;
        float k_c = axis >= 0 ? axis_of(scale, axis) : 0.0f;
        for (int j = first; j < first + n; ++j) {
            float4 lo = pos_lo[j], hi = pos_hi[j], cen = box_centroid(lo, hi);
            int left = mode == MODE_MEDIAN ? (j - first < n_left)
                                           : bin_of(axis_of(cen, axis), lo_c, k_c, nb) <= plane;
            int out = left ? to_left++ : to_right++;
            to_idx[out] = idx[j]; to_lo[out] = lo; to_hi[out] = hi;
            if (left) { llo = fmin(llo, lo); lhi = fmax(lhi, hi); lclo = fmin(lclo, cen); lchi = fmax(lchi, cen); }
            else { rlo = fmin(rlo, lo); rhi = fmax(rhi, hi); rclo = fmin(rclo, cen); rchi = fmax(rchi, cen); }
        }
        // Children: adjacent local slots; push the right one first so the left is next.
        int child = used;
        used += 2;
        t_left[slot] = child;
        t_count[slot] = 0;
        int ls = base + child, rs = ls + 1;
        t_lo[ls] = llo; t_hi[ls] = lhi; t_first[ls] = first; t_count[ls] = n_left;
        t_lo[rs] = rlo; t_hi[rs] = rhi; t_first[rs] = first + n_left; t_count[rs] = n - n_left;
        stack_node[top] = child + 1; stack_depth[top] = depth + 1; stack_odd[top] = !odd;
        stack_clo[top] = rclo; stack_chi[top++] = rchi;
        stack_node[top] = child; stack_depth[top] = depth + 1; stack_odd[top] = !odd;
        stack_clo[top] = lclo; stack_chi[top++] = lchi;
    }
    subtree_size[k] = used - 1;  // descendants of the small node
}

/* Exclusive scan of the subtree sizes (one work-item, in small-list order): the subtrees
 * follow the level nodes. level[5] gets the final node count. */
__kernel void place_subtrees(__global int *level, int n_small, int n_level_nodes,
                             __global const int *subtree_size, __global int *subtree_offset) {
    int offset = n_level_nodes;
    for (int k = 0; k < n_small; ++k) {
        subtree_offset[k] = offset;
        offset += subtree_size[k];
    }
    level[5] = offset;
}

/* Move each subtree's descendants from scratch to their final slots (local l >= 1 goes to
 * offset + l - 1); the small node itself keeps its index and gets its child link and count.
 * node_depth: every descendant's depth (the small node's is small_depth[k]; the host fills
 * in the level nodes'), so the statistics need no walk over the tree. */
__kernel void relocate_subtrees(__global const int *small_nodes,
                                __global const int *small_depth, int n_small,
                                __global const int *subtree_size,
                                __global const int *subtree_offset,
                                __global const float4 *t_lo, __global const float4 *t_hi,
                                __global const int *t_first, __global const int *t_count,
                                __global const int *t_left,
                                __global float4 *node_lo, __global float4 *node_hi,
                                __global int *node_first, __global int *node_count,
                                __global int *node_left, __global int *node_depth) {
    int k = get_global_id(0);
    if (k >= n_small) return;
    int root = small_nodes[k];
    int base = 2 * node_first[root];
    int shift = subtree_offset[k] - 1;
    int root_left = t_left[base];
    node_left[root] = root_left >= 0 ? shift + root_left : -1;
    node_count[root] = t_count[base];
    if (root_left >= 0) {
        node_depth[shift + root_left] = node_depth[shift + root_left + 1] = small_depth[k] + 1;
    }
    // Children get later local slots than their parent, so this pass in slot order has
    // every parent's depth before it gives its children theirs.
    for (int l = 1; l <= subtree_size[k]; ++l) {
        int slot = base + l, dst = shift + l;
        node_lo[dst] = t_lo[slot]; node_hi[dst] = t_hi[slot];
        node_first[dst] = t_first[slot]; node_count[dst] = t_count[slot];
        int child = t_left[slot];
        node_left[dst] = child >= 0 ? shift + child : -1;
        if (child >= 0) node_depth[shift + child] = node_depth[shift + child + 1] = node_depth[dst] + 1;
    }
}
