/* Small subtrees in one launch: every node the plan deferred (MODE_SMALL: at most
 * subtree_threshold primitives) is finished by one work-item, all of them in a single launch,
 * instead of one level-by-level round trip per remaining depth. The rules are those of the
 * level kernels (bins.h), applied depth first with an explicit stack, with the bins and
 * the split scans in vector form (same decisions, bit for bit: hostbuild.py ports them).
 *
 * Nodes are written straight into the node arrays (t_* are those arrays): the small node
 * itself is local 0 and keeps its index, its descendants (local l >= 1) go to
 * subtree_slot[k] + l - 1, where allot_subtrees gave every small node room for the 2n - 2
 * descendants a node of n primitives can have. The level nodes and these bounds fit the
 * capacity 2T - roots (a forest of L level nodes has (L + roots) / 2 leaves, each with >= 1
 * primitive; a small one of n takes 2n - 2 more slots, any other at most 2 x its count), so
 * no allocation is shared and nothing is copied: the download (download.cl) compacts.
 */
#include "common.h"
#include "bins.h"

#define STACK_SIZE (MAX_DEPTH + 2)

/* In this large kernel PoCL left fmin, fmax, min and select as out-of-line calls, one per
 * use (its object code shows them; the small level kernels inline them), so the hot loops
 * here use plain compares and selects instead. min8 equals PoCL's fmin bit for bit on non-NaN operands
 * (it computes a < b ? a : b, zero signs included), and -min8(-a, -b) its fmax(a, b); the
 * device refuses NaN. */
inline float8 min8(float8 a, float8 b) { return a < b ? a : b; }
inline int min_int(int a, int b) { return a < b ? a : b; }

/* common.h half_area, bins_for and bin_of without builtin calls (same operations). */
inline float area_of(float4 lo, float4 hi, float scale) {
    float4 d = (hi - lo) * scale;
    d = d > 0.0f ? d : (float4)(0.0f);
    return d.x * d.y + d.y * d.z + d.z * d.x;
}

inline int subtree_bins(int n, int adaptive) { return adaptive ? min_int(BINS, 4 + n / 16) : BINS; }

inline int subtree_bin(float c, float c_lo, float k, int nb) {
    return min_int((int)((c - c_lo) * k), nb - 1);
}

/* Boxes as (lo, -hi) in one float8, so one minimum updates both corners. */
inline float8 pack_box(float4 lo, float4 hi) { return (float8)(lo, -hi); }

inline float packed_area(float8 box, float scale) { return area_of(box.lo, -box.hi, scale); }

inline void clear_packed_bins(float8 *bin_box, int *bin_n, int nb) {
    for (int axis = 0; axis < 3; ++axis)
        for (int k = axis * BINS; k < axis * BINS + nb; ++k) {
            bin_box[k] = (float8)(INFINITY); bin_n[k] = 0;
        }
}

/* bins.h accumulate_bins with packed boxes (a min/max union: order-independent). */
inline void accumulate_packed_bins(int begin, int end, __global const float4 *pos_lo,
                                   __global const float4 *pos_hi, float4 c_lo, float4 scale,
                                   int nb, float8 *bin_box, int *bin_n) {
    for (int j = begin; j < end; ++j) {
        float4 lo = pos_lo[j], hi = pos_hi[j];
        float4 c = box_centroid(lo, hi);
        int4 k = convert_int4((c - c_lo) * scale), top = (int4)(nb - 1);
        k = k < top ? k : top;
        float8 box = pack_box(lo, hi);
        int kx = k.x, ky = BINS + k.y, kz = 2 * BINS + k.z;
        bin_box[kx] = min8(bin_box[kx], box); bin_n[kx] += 1;
        bin_box[ky] = min8(bin_box[ky], box); bin_n[ky] += 1;
        bin_box[kz] = min8(bin_box[kz], box); bin_n[kz] += 1;
    }
}

/* Half areas of three packed boxes, one per lane: per lane, half_area's float32 operations. */
inline float4 packed_areas3(float8 b0, float8 b1, float8 b2, float scale) {
    float4 d0 = (-b0.hi - b0.lo) * scale, d1 = (-b1.hi - b1.lo) * scale;
    float4 d2 = (-b2.hi - b2.lo) * scale;
    d0 = d0 > 0.0f ? d0 : (float4)(0.0f);
    d1 = d1 > 0.0f ? d1 : (float4)(0.0f);
    d2 = d2 > 0.0f ? d2 : (float4)(0.0f);
    float4 x = (float4)(d0.x, d1.x, d2.x, 0.0f);
    float4 y = (float4)(d0.y, d1.y, d2.y, 0.0f);
    float4 z = (float4)(d0.z, d1.z, d2.z, 0.0f);
    return x * y + y * z + z * x;
}

/* bins.h best_bin_plane with the three axes as the lanes of one vector: per lane, the same
 * float32 operations in the same order, the same ties (lowest plane, then lowest axis). */
inline float best_plane_3axes(const float8 *bin_box, const int *bin_n, int nb, float4 scale,
                              float area_scale, int *best_axis, int *best_plane) {
    float4 left_area[BINS];
    int4 left_n[BINS];
    float8 b0 = (float8)(INFINITY), b1 = b0, b2 = b0;
    int4 n = (int4)(0);
    for (int p = 0; p < nb - 1; ++p) {
        b0 = min8(b0, bin_box[p]);
        b1 = min8(b1, bin_box[BINS + p]);
        b2 = min8(b2, bin_box[2 * BINS + p]);
        n += (int4)(bin_n[p], bin_n[BINS + p], bin_n[2 * BINS + p], 0);
        left_area[p] = packed_areas3(b0, b1, b2, area_scale);
        left_n[p] = n;
    }
    b0 = b1 = b2 = (float8)(INFINITY);
    n = (int4)(0);
    float4 axis_best = (float4)(INFINITY);
    int4 axis_plane = (int4)(-1);
    for (int p = nb - 2; p >= 0; --p) {
        b0 = min8(b0, bin_box[p + 1]);
        b1 = min8(b1, bin_box[BINS + p + 1]);
        b2 = min8(b2, bin_box[2 * BINS + p + 1]);
        n += (int4)(bin_n[p + 1], bin_n[BINS + p + 1], bin_n[2 * BINS + p + 1], 0);
        float4 metric = left_area[p] * convert_float4(left_n[p])
                        + packed_areas3(b0, b1, b2, area_scale) * convert_float4(n);
        int4 take = (n != 0) & (left_n[p] != 0) & (metric <= axis_best);  // <=: lowest plane
        axis_best = take ? metric : axis_best;
        axis_plane = take ? (int4)(p) : axis_plane;
    }
    float best = INFINITY;
    *best_axis = -1;
    *best_plane = -1;
    float lane_best[3] = {axis_best.x, axis_best.y, axis_best.z};
    int lane_plane[3] = {axis_plane.x, axis_plane.y, axis_plane.z};
    for (int axis = 0; axis < 3; ++axis) {
        if (!(axis_of(scale, axis) > 0.0f)) continue;  // not binnable
        if (lane_plane[axis] >= 0 && lane_best[axis] < best) {
            best = lane_best[axis]; *best_axis = axis; *best_plane = lane_plane[axis];
        }
    }
    return best;
}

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
                             __global const int *subtree_slot, __global int *subtree_size) {
    int k = get_global_id(0);
    if (k >= n_small) return;
    int root = small_nodes[k];
    int root_first = node_first[root];
    // Two position buffers, as in the level loop: a node's data is in buffer `odd`, its
    // partition writes the children into the other one, so nothing is copied back. The
    // small node's data is where its level left it (node_odd).
    __global int *idx_of[2] = {idx_even, idx_odd};
    __global float4 *lo_of[2] = {lo_even, lo_odd}, *hi_of[2] = {hi_even, hi_odd};
    int base = subtree_slot[k] - 1;  // local l >= 1 is node base + l; local 0 is root
    // Stack entries: local node, depth, buffer, and the node's centroid bounds (computed by
    // the parent's partition pass, so no node reads its primitives an extra time for them).
    int stack_node[STACK_SIZE], stack_depth[STACK_SIZE];
    uchar stack_odd[STACK_SIZE];
    float4 stack_clo[STACK_SIZE], stack_chi[STACK_SIZE];
    int top = 0, used = 1;
    stack_node[top] = 0; stack_depth[top] = small_depth[k]; stack_odd[top] = node_odd[root];
    stack_clo[top] = node_clo[root]; stack_chi[top++] = node_chi[root];
    float8 bin_box[3 * BINS];
    int bin_n[3 * BINS];
    while (top > 0) {
        --top;
        int here = stack_node[top], depth = stack_depth[top], odd = stack_odd[top];
        float4 c_lo = stack_clo[top], c_hi = stack_chi[top];
        __global int *idx = idx_of[odd];
        __global const float4 *pos_lo = lo_of[odd], *pos_hi = hi_of[odd];
        int slot = here ? base + here : root;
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
            nb = subtree_bins(n, adaptive);
            scale = bin_scales(extent, nb);
            axis = scale.x > 0.0f ? 0 : (scale.y > 0.0f ? 1 : (scale.z > 0.0f ? 2 : -1));
            float best = INFINITY;
            if (axis >= 0) {
                plane = 0;
                float4 lo_a = pos_lo[first], hi_a = pos_hi[first];
                float4 lo_b = pos_lo[first + 1], hi_b = pos_hi[first + 1];
                int a_left = axis_of(box_centroid(lo_a, hi_a), axis) == axis_of(c_lo, axis);
                float area_a = area_of(lo_a, hi_a, area_scale);
                float area_b = area_of(lo_b, hi_b, area_scale);
                best = a_left ? area_a * 1.0f + area_b * 1.0f : area_b * 1.0f + area_a * 1.0f;
            }
            mode = split_decision(n, axis, best, area_of(t_lo[slot], t_hi[slot], area_scale),
                                  c_trav, c_isect, max_leaf);
            n_left = 1;
        } else {
            nb = subtree_bins(n, adaptive);
            scale = bin_scales(extent, nb);
            clear_packed_bins(bin_box, bin_n, nb);
            accumulate_packed_bins(first, first + n, pos_lo, pos_hi, c_lo, scale, nb, bin_box,
                                   bin_n);
            float best = best_plane_3axes(bin_box, bin_n, nb, scale, area_scale, &axis, &plane);
            mode = split_decision(n, axis, best, area_of(t_lo[slot], t_hi[slot], area_scale),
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
        // No branch on the side: per side (0 left, 1 right) the packed box, the packed
        // centroid box and the next output position. The bin test runs on all lanes
        // (subtree_bin's operations) and keeps the split axis's.
        float8 side_box[2] = {(float8)(INFINITY), (float8)(INFINITY)};
        float8 side_cen[2] = {(float8)(INFINITY), (float8)(INFINITY)};
        int side_at[2] = {first, first + n_left};
        int median = mode == MODE_MEDIAN;
        int4 on_axis = (int4)(axis == 0, axis == 1, axis == 2, 0) * -1;
        int4 last_bin = (int4)(nb - 1), planes = (int4)(plane);
        for (int j = first; j < first + n; ++j) {
            float4 lo = pos_lo[j], hi = pos_hi[j], cen = box_centroid(lo, hi);
            int4 b = convert_int4((cen - c_lo) * scale);  // subtree_bin on every lane
            b = b < last_bin ? b : last_bin;
            int4 below = (b <= planes) & on_axis;  // any() would be a call too
            int left = median ? (j - first < n_left) : (below.x | below.y | below.z) != 0;
            int side = !left;
            int out = side_at[side]++;
            to_idx[out] = idx[j]; to_lo[out] = lo; to_hi[out] = hi;
            side_box[side] = min8(side_box[side], pack_box(lo, hi));
            side_cen[side] = min8(side_cen[side], pack_box(cen, cen));
        }
        float4 llo = side_box[0].lo, lhi = -side_box[0].hi, lclo = side_cen[0].lo, lchi = -side_cen[0].hi;
        float4 rlo = side_box[1].lo, rhi = -side_box[1].hi, rclo = side_cen[1].lo, rchi = -side_cen[1].hi;
        // Children: adjacent local slots; push the right one first so the left is next.
        int child = used;
        used += 2;
        t_left[slot] = base + child;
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

/* Room for every small node's descendants (one work-item, in small-list order): at most
 * 2n - 2 for n primitives, after the level nodes (see build_subtrees). */
__kernel void allot_subtrees(__global const int *small_nodes, int n_small, int n_level_nodes,
                             __global const int *node_count, __global int *subtree_slot) {
    int slot = n_level_nodes;
    for (int k = 0; k < n_small; ++k) {
        subtree_slot[k] = slot;
        slot += max(2 * node_count[small_nodes[k]] - 2, 0);
    }
}

/* Exclusive scan of the subtree sizes (one work-item, in small-list order): where each
 * subtree's descendants go in the compacted tree, after the level nodes. level[5] gets the
 * final node count. */
__kernel void place_subtrees(__global int *level, int n_small, int n_level_nodes,
                             __global const int *subtree_size, __global int *subtree_offset) {
    int offset = n_level_nodes;
    for (int k = 0; k < n_small; ++k) {
        subtree_offset[k] = offset;
        offset += subtree_size[k];
    }
    level[5] = offset;
}
