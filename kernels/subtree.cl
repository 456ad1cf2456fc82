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

/* In this large kernel PoCL left min and select as out-of-line calls, one per use (its
 * object code shows them), so the hot loops here use plain compares and selects instead,
 * as common.h's min4/max4/min8 do for fmin and fmax. */
inline int min_int(int a, int b) { return a < b ? a : b; }

inline int subtree_bins(int n, int adaptive) { return adaptive ? min_int(BINS, 4 + n / 16) : BINS; }

inline int subtree_bin(float c, float c_lo, float k, int nb) {
    return min_int((int)((c - c_lo) * k), nb - 1);
}

/* Boxes as (lo, -hi) in one float8, so one minimum updates both corners. */
inline float8 pack_box(float4 lo, float4 hi) { return (float8)(lo, -hi); }

inline float packed_area(float8 box, float scale) { return half_area(box.lo, -box.hi, scale); }

/* Half area of a node: the small node's from the node arrays (the level's box), a
 * descendant's from the box its own pass took. */
inline float node_area(int here, float8 box, float4 root_lo, float4 root_hi, float scale) {
    return here ? packed_area(box, scale) : half_area(root_lo, root_hi, scale);
}

/* A bin: its packed box and its count in one 64-byte record, so that one byte offset per
 * axis (computed for the three axes in one vector) addresses both. Bins of axis a are
 * records [a * BINS, (a + 1) * BINS). */
typedef struct { float8 box; int n; int pad[7]; } Bin;
#define BIN_BYTES 64
#define BIN_AT(bins, off) ((Bin *)((char *)(bins) + (off)))

inline void clear_packed_bins(Bin *bins, int count) {
    for (int k = 0; k < count; ++k) { bins[k].box = (float8)(INFINITY); bins[k].n = 0; }
}

inline void add_to_bin(Bin *bins, uint off, float8 box) {
    Bin *bin = BIN_AT(bins, off);
    bin->box = min8(bin->box, box);
    bin->n += 1;
}

/* bins.h accumulate_bins with packed boxes (a min/max union: order-independent), two
 * primitives per step: their centroids and bin offsets as the halves of one float8/int8.
 * Returns the node's packed box: the minimum over its primitives in position order, the
 * one the parent's partition pass would have accumulated (same operands, same order). */
inline float8 accumulate_packed_bins(int begin, int end, __global const float4 *pos_lo,
                                   __global const float4 *pos_hi, float4 c_lo, float4 scale,
                                   int nb, Bin *bins) {
    float8 c_lo2 = (float8)(c_lo, c_lo), scale2 = (float8)(scale, scale);
    int8 top = (int8)(nb - 1);
    int8 axis_at = (int8)(0, BINS, 2 * BINS, 0, 0, BINS, 2 * BINS, 0) * BIN_BYTES;
    float8 node_box = (float8)(INFINITY);
    int j = begin;
    for (; j + 1 < end; j += 2) {
        float8 lo = (float8)(pos_lo[j], pos_lo[j + 1]), hi = (float8)(pos_hi[j], pos_hi[j + 1]);
        float8 c = 0.5f * lo + 0.5f * hi;  // box_centroid of both
        int8 k = convert_int8((c - c_lo2) * scale2);
        k = k < top ? k : top;
        uint8 off = as_uint8(k * BIN_BYTES + axis_at);
        float8 neg_hi = -hi;
        float8 box0 = (float8)(lo.lo, neg_hi.lo), box1 = (float8)(lo.hi, neg_hi.hi);
        add_to_bin(bins, off.s0, box0);
        add_to_bin(bins, off.s1, box0);
        add_to_bin(bins, off.s2, box0);
        add_to_bin(bins, off.s4, box1);
        add_to_bin(bins, off.s5, box1);
        add_to_bin(bins, off.s6, box1);
        node_box = min8(min8(node_box, box0), box1);
    }
    if (j < end) {
        float4 lo = pos_lo[j], hi = pos_hi[j];
        int4 k = convert_int4((box_centroid(lo, hi) - c_lo) * scale);
        k = k < top.lo ? k : top.lo;
        uint4 off = as_uint4(k * BIN_BYTES + axis_at.lo);
        float8 box = pack_box(lo, hi);
        add_to_bin(bins, off.s0, box);
        add_to_bin(bins, off.s1, box);
        add_to_bin(bins, off.s2, box);
        node_box = min8(node_box, box);
    }
    return node_box;
}

/* Half areas of six packed boxes (three axes' left sides a*, right sides b*), one per lane
 * (left of axis 0..2, -, right of axis 0..2, -): per lane, half_area's float32 operations. */
inline float8 packed_areas6(float8 a0, float8 a1, float8 a2, float8 b0, float8 b1, float8 b2,
                            float scale) {
    float8 d0 = (-(float8)(a0.hi, b0.hi) - (float8)(a0.lo, b0.lo)) * scale;
    float8 d1 = (-(float8)(a1.hi, b1.hi) - (float8)(a1.lo, b1.lo)) * scale;
    float8 d2 = (-(float8)(a2.hi, b2.hi) - (float8)(a2.lo, b2.lo)) * scale;
    d0 = d0 > 0.0f ? d0 : (float8)(0.0f);
    d1 = d1 > 0.0f ? d1 : (float8)(0.0f);
    d2 = d2 > 0.0f ? d2 : (float8)(0.0f);
    // x = (d0.s0, d1.s0, d2.s0, 0, d0.s4, d1.s4, d2.s4, 0), y and z alike: a transpose
    // within each 128-bit half, written as the seven shuffles it takes (clang's builtin;
    // element-wise construction compiled to about thirty).
    float8 zero = (float8)(0.0f);
    float8 t0 = __builtin_shufflevector(d0, d1, 0, 8, 1, 9, 4, 12, 5, 13);
    float8 t1 = __builtin_shufflevector(d0, d1, 2, 10, 3, 11, 6, 14, 7, 15);
    float8 t2 = __builtin_shufflevector(d2, zero, 0, 8, 1, 9, 4, 12, 5, 13);
    float8 t3 = __builtin_shufflevector(d2, zero, 2, 10, 3, 11, 6, 14, 7, 15);
    float8 x = __builtin_shufflevector(t0, t2, 0, 1, 8, 9, 4, 5, 12, 13);
    float8 y = __builtin_shufflevector(t0, t2, 2, 3, 10, 11, 6, 7, 14, 15);
    float8 z = __builtin_shufflevector(t1, t3, 0, 1, 8, 9, 4, 5, 12, 13);
    return x * y + y * z + z * x;
}

/* bins.h best_bin_plane with the three axes as the lanes of one vector: per lane, the same
 * float32 operations in the same order, the same ties (lowest plane, then lowest axis).
 * The forward scan keeps the left sides' boxes, the backward scan takes both sides' areas
 * at once, and leaves every bin it read empty again for the next node (the kernel clears
 * them once). *n_left: the best plane's left count. */
inline float best_plane_3axes(Bin *bins, int nb, float4 scale, float area_scale,
                              int *best_axis, int *best_plane, int *n_left) {
    float8 left_box[3 * BINS];
    int4 left_n[BINS];
    float8 b0 = (float8)(INFINITY), b1 = b0, b2 = b0;
    int4 n = (int4)(0);
    for (int p = 0; p < nb - 1; ++p) {
        b0 = min8(b0, bins[p].box);
        b1 = min8(b1, bins[BINS + p].box);
        b2 = min8(b2, bins[2 * BINS + p].box);
        n += (int4)(bins[p].n, bins[BINS + p].n, bins[2 * BINS + p].n, 0);
        left_box[3 * p] = b0; left_box[3 * p + 1] = b1; left_box[3 * p + 2] = b2;
        left_n[p] = n;
    }
    b0 = b1 = b2 = (float8)(INFINITY);
    n = (int4)(0);
    float4 axis_best = (float4)(INFINITY);
    int4 axis_plane = (int4)(-1);
    for (int p = nb - 2; p >= 0; --p) {
        Bin *r0 = &bins[p + 1], *r1 = &bins[BINS + p + 1], *r2 = &bins[2 * BINS + p + 1];
        b0 = min8(b0, r0->box);
        b1 = min8(b1, r1->box);
        b2 = min8(b2, r2->box);
        n += (int4)(r0->n, r1->n, r2->n, 0);
        r0->box = r1->box = r2->box = (float8)(INFINITY);
        r0->n = r1->n = r2->n = 0;
        float8 area = packed_areas6(left_box[3 * p], left_box[3 * p + 1], left_box[3 * p + 2],
                                    b0, b1, b2, area_scale);
        float4 metric = area.lo * convert_float4(left_n[p]) + area.hi * convert_float4(n);
        int4 take = (n != 0) & (left_n[p] != 0) & (metric <= axis_best);  // <=: lowest plane
        axis_best = take ? metric : axis_best;
        axis_plane = take ? (int4)(p) : axis_plane;
    }
    bins[0].box = bins[BINS].box = bins[2 * BINS].box = (float8)(INFINITY);
    bins[0].n = bins[BINS].n = bins[2 * BINS].n = 0;
    float best = INFINITY;
    int axis = -1, plane = -1;
    // Not binnable axes (scale 0) are skipped; strict <: the lowest axis on ties.
    if (scale.x > 0.0f && axis_plane.x >= 0) { best = axis_best.x; axis = 0; plane = axis_plane.x; }
    if (scale.y > 0.0f && axis_plane.y >= 0 && axis_best.y < best) {
        best = axis_best.y; axis = 1; plane = axis_plane.y;
    }
    if (scale.z > 0.0f && axis_plane.z >= 0 && axis_best.z < best) {
        best = axis_best.z; axis = 2; plane = axis_plane.z;
    }
    *best_axis = axis;
    *best_plane = plane;
    if (axis >= 0) {
        int4 counts = left_n[plane];
        *n_left = axis == 0 ? counts.x : (axis == 1 ? counts.y : counts.z);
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
    Bin bins[3 * BINS];  // empty between nodes: best_plane_3axes empties what it read
    clear_packed_bins(bins, 3 * BINS);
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
        // The node's box (packed) is taken here, from the pass that reads its primitives
        // anyway, not by the parent's partition; the small node's own box is the level's.
        float8 box = (float8)(INFINITY);
        if (n == 1) {
            mode = MODE_LEAF;
            box = pack_box(pos_lo[first], pos_hi[first]);
        } else if (depth >= SAH_DEPTH_LIMIT ||
                   !(extent.x > 0.0f || extent.y > 0.0f || extent.z > 0.0f)) {
            mode = n <= max_leaf ? MODE_LEAF : MODE_MEDIAN;
            for (int j = first; j < first + n; ++j)
                box = min8(box, pack_box(pos_lo[j], pos_hi[j]));
        } else if (n == 2) {
            // Two primitives: every plane between them splits {a} | {b}, so the bins' answer
            // is known without binning (same float32 operations, same result): the first
            // binnable axis, plane 0, metric SA(left) * 1 + SA(right) * 1, where the left
            // one is in bin 0 (its centroid is the node's minimum on that axis).
            nb = subtree_bins(n, adaptive);
            scale = bin_scales(extent, nb);
            axis = scale.x > 0.0f ? 0 : (scale.y > 0.0f ? 1 : (scale.z > 0.0f ? 2 : -1));
            box = min8(pack_box(pos_lo[first], pos_hi[first]),
                       pack_box(pos_lo[first + 1], pos_hi[first + 1]));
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
            mode = split_decision(n, axis, best, node_area(here, box, t_lo[slot], t_hi[slot],
                                                           area_scale),
                                  c_trav, c_isect, max_leaf);
            n_left = 1;
        } else {
            nb = subtree_bins(n, adaptive);
            scale = bin_scales(extent, nb);
            box = accumulate_packed_bins(first, first + n, pos_lo, pos_hi, c_lo, scale, nb, bins);
            int bin_left = n / 2;
            float best = best_plane_3axes(bins, nb, scale, area_scale, &axis, &plane, &bin_left);
            mode = split_decision(n, axis, best, node_area(here, box, t_lo[slot], t_hi[slot],
                                                           area_scale),
                                  c_trav, c_isect, max_leaf);
            if (mode == MODE_SPLIT_BIN) n_left = bin_left;  // read off the bins
        }
        if (here) { t_lo[slot] = box.lo; t_hi[slot] = -box.hi; }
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
        // No branch on the side: per side (0 left, 1 right) the packed centroid box and the
        // next output position (the children's boxes are taken when they are). The bin
        // test runs on all lanes (subtree_bin's operations) and keeps the split axis's.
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
            side_cen[side] = min8(side_cen[side], pack_box(cen, cen));
        }
        float4 lclo = side_cen[0].lo, lchi = -side_cen[0].hi;
        float4 rclo = side_cen[1].lo, rchi = -side_cen[1].hi;
        // Children: adjacent local slots; push the right one first so the left is next.
        int child = used;
        used += 2;
        t_left[slot] = base + child;
        t_count[slot] = 0;
        int ls = base + child, rs = ls + 1;
        t_first[ls] = first; t_count[ls] = n_left;  // boxes: when the children are taken
        t_first[rs] = first + n_left; t_count[rs] = n - n_left;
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
