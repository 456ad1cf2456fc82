/* Small subtrees of the exact sweep in one launch: every node the plan deferred (MODE_SMALL,
 * at most SweepLevels.subtree_threshold primitives) is finished by one work-item, depth first,
 * by the rules of the sweep's level kernels (sweep.cl), so the tree is the one the levels
 * would build, node for node; only the numbering differs (a subtree's nodes are consecutive,
 * as the binned subtree kernel writes them, subtree.cl).
 *
 * Each node: its three list segments (positions [first, first + n) of every axis list,
 * sorted by centroid), a forward scan writing the left area at every position and a backward
 * scan forming every plane's metric; the best plane (lowest metric, then lowest position,
 * then lowest axis); then the stable partition of the three lists into the other list
 * buffer, taking the children's boxes from the x list. Lists alternate between `lists` and
 * `lists_tmp` by depth, as the binned levels alternate position buffers; a leaf left in
 * `lists_tmp` copies its x segment home, since the download reads the x list of `lists`.
 */
#include "common.h"
#include "bins.h"
#include "sweep.h"

#define SWEEP_STACK (MAX_DEPTH + 2)

__kernel void sweep_subtrees(__global const int *small_nodes, __global const int *small_depth,
                             int n_small, int n_tri, float area_scale, float c_trav,
                             float c_isect, int max_leaf, __global const float4 *node_clo,
                             __global const float4 *node_chi, __global int *lists,
                             __global int *lists_tmp, __global uchar *side,
                             __global float *left_area, __global const float4 *prim_lo,
                             __global const float4 *prim_hi, __global float4 *t_lo,
                             __global float4 *t_hi, __global int *t_first,
                             __global int *t_count, __global int *t_left,
                             __global const int *subtree_slot, __global int *subtree_size) {
    int k = get_global_id(0);
    if (k >= n_small) return;
    int root = small_nodes[k];
    __global int *lists_of[2] = {lists, lists_tmp};
    int base = subtree_slot[k] - 1;  // local l >= 1 is node base + l; local 0 is root
    // Stack entries: local node, depth, list buffer, centroid bounds (from the parent's
    // partition pass).
    int stack_node[SWEEP_STACK], stack_depth[SWEEP_STACK];
    uchar stack_odd[SWEEP_STACK];
    float4 stack_clo[SWEEP_STACK], stack_chi[SWEEP_STACK];
    int top = 0, used = 1;
    stack_node[top] = 0; stack_depth[top] = small_depth[k]; stack_odd[top] = 0;
    stack_clo[top] = node_clo[root]; stack_chi[top++] = node_chi[root];
    while (top > 0) {
        --top;
        int here = stack_node[top], depth = stack_depth[top], odd = stack_odd[top];
        float4 extent = stack_chi[top] - stack_clo[top];
        int slot = here ? base + here : root;
        int first = t_first[slot], n = t_count[slot];
        __global int *in = lists_of[odd];
        t_left[slot] = -1;
        // The level plan's rule (plan_mode without deferral), then sweep_decide's.
        int mode = plan_mode(n, extent, depth, 0, max_leaf), axis = 0, plane = n / 2;
        if (mode == MODE_BIN) {
            float best = INFINITY;
            int best_axis = -1;
            for (int a = 0; a < 3; ++a) {
                int axis_k;
                float axis_best = sweep_planes(in + (size_t)a * n_tri, first, first + n,
                                               first, n, empty_lo(), empty_hi(), empty_lo(),
                                               empty_hi(), area_scale, prim_lo, prim_hi,
                                               left_area, &axis_k);
                if (axis_k >= 0 && axis_best < best) { best = axis_best; best_axis = a; plane = axis_k; }
            }
            mode = split_decision(n, best_axis, best, half_area(t_lo[slot], t_hi[slot], area_scale),
                                  c_trav, c_isect, max_leaf);
            if (mode == MODE_SPLIT_BIN) axis = best_axis;
            else plane = n / 2;  // MODE_MEDIAN: the first n / 2 of the x list
        }
        if (mode == MODE_LEAF) {
            if (odd)
                for (int j = first; j < first + n; ++j) lists[j] = lists_tmp[j];
            continue;
        }
        // Sides (sweep_mark): the first `plane` of the chosen list go left.
        __global const int *chosen = in + (size_t)axis * n_tri;
        for (int j = first; j < first + n; ++j) side[chosen[j]] = (j - first) < plane;
        // Stable partition of the three lists into the other buffer; the x list's pass also
        // takes the children's boxes and centroid boxes (sweep_count).
        __global int *out = lists_of[!odd];
        float4 box_lo[2] = {empty_lo(), empty_lo()}, box_hi[2] = {empty_hi(), empty_hi()};
        float4 cen_lo[2] = {empty_lo(), empty_lo()}, cen_hi[2] = {empty_hi(), empty_hi()};
        for (int a = 0; a < 3; ++a) {
            size_t offset = (size_t)a * n_tri;
            int at[2] = {first, first + plane};  // next position of the left, right side
            for (int j = first; j < first + n; ++j) {
                int p = in[offset + j];
                int s = !side[p];
                out[offset + at[s]++] = p;
                if (a == 0) {
                    float4 lo = prim_lo[p], hi = prim_hi[p], cen = box_centroid(lo, hi);
                    box_lo[s] = min4(box_lo[s], lo); box_hi[s] = max4(box_hi[s], hi);
                    cen_lo[s] = min4(cen_lo[s], cen); cen_hi[s] = max4(cen_hi[s], cen);
                }
            }
        }
        // Children: adjacent local slots; push the right one first so the left is next.
        int child = used;
        used += 2;
        int ls = base + child, rs = ls + 1;
        t_left[slot] = ls;
        t_count[slot] = 0;
        t_first[ls] = first; t_count[ls] = plane;
        t_first[rs] = first + plane; t_count[rs] = n - plane;
        t_lo[ls] = box_lo[0]; t_hi[ls] = box_hi[0];
        t_lo[rs] = box_lo[1]; t_hi[rs] = box_hi[1];
        stack_node[top] = child + 1; stack_depth[top] = depth + 1; stack_odd[top] = !odd;
        stack_clo[top] = cen_lo[1]; stack_chi[top++] = cen_hi[1];
        stack_node[top] = child; stack_depth[top] = depth + 1; stack_odd[top] = !odd;
        stack_clo[top] = cen_lo[0]; stack_chi[top++] = cen_hi[0];
    }
    subtree_size[k] = used - 1;  // descendants of the small node
}
