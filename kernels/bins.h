/* Bins of the breadth-first levels (bin_chunks, evaluate_splits, emit_offsets,
 * partition_scatter) and the leaf-or-split rule the subtree kernel shares.
 *
 * A level bin is one float16: the (lo, -hi) of its primitives' boxes and the (lo, -hi) of
 * their centroids, so one minimum updates all four corners; its count is a separate int in
 * private memory and travels in lane 3 (the box's lo.w, unused) as int bits when stored.
 * Keeping the centroid bounds beside the box lets evaluate_splits read each child's
 * centroid box off the bins, so the partition can bin the children as it moves them.
 * Bins of axis a are entries [a*BINS, (a+1)*BINS) of a slot (3*BINS records).
 */
#ifndef CLBVH_BINS_H
#define CLBVH_BINS_H

#define BIN_RECORDS (3 * BINS) /* records per bin slot */

/* common.h min8 for a whole bin record (lo, -hi, cen, -cen). */
inline float16 level_min16(float16 a, float16 b) { return a < b ? a : b; }

inline float16 bin_record(float4 lo, float4 hi, float4 cen) {
    return (float16)(lo, -hi, cen, -cen);
}

inline void clear_level_bins(float16 *bins, int *bin_n, int nb) {
    for (int axis = 0; axis < 3; ++axis)
        for (int k = axis * BINS; k < axis * BINS + nb; ++k) {
            bins[k] = (float16)(INFINITY); bin_n[k] = 0;
        }
}

/* Bin of a centroid on all three axes at once (bin_of per lane: the vector conversion is the
 * same truncation). An axis that cannot be binned (scale 0) puts everything in bin 0. */
inline int4 bins_of(float4 c, float4 c_lo, float4 scale, int4 top) {
    int4 k = convert_int4((c - c_lo) * scale);
    return k < top ? k : top;  // min(), without the call PoCL leaves in larger kernels
}

/* Add the primitives at positions [begin, end) to one set of bins, all three axes without a
 * branch (box arrays in position order: the reads are sequential). */
inline void accumulate_level_bins(int begin, int end, __global const float4 *pos_lo,
                                  __global const float4 *pos_hi, float4 c_lo, float4 scale,
                                  int nb, float16 *bins, int *bin_n) {
    int4 top = (int4)(nb - 1);
    for (int j = begin; j < end; ++j) {
        float4 lo = pos_lo[j], hi = pos_hi[j], c = box_centroid(lo, hi);
        int4 k = bins_of(c, c_lo, scale, top);
        float16 rec = bin_record(lo, hi, c);
        int kx = k.x, ky = BINS + k.y, kz = 2 * BINS + k.z;
        bins[kx] = level_min16(bins[kx], rec); bin_n[kx] += 1;
        bins[ky] = level_min16(bins[ky], rec); bin_n[ky] += 1;
        bins[kz] = level_min16(bins[kz], rec); bin_n[kz] += 1;
    }
}

/* One slot out: records of bins k < nb on each axis, the count in lane 3 (k >= nb: never
 * read). */
inline void store_level_bins(__global float16 *out, const float16 *bins, const int *bin_n,
                             int nb) {
    for (int axis = 0; axis < 3; ++axis)
        for (int k = axis * BINS; k < axis * BINS + nb; ++k) {
            float16 rec = bins[k];
            rec.s3 = as_float(bin_n[k]);
            out[k] = rec;
        }
}

/* Fold a stored slot into private bins (min/max unions and integer sums: exact, in any
 * order). */
inline void merge_level_bins(__global const float16 *in, int nb, float16 *bins, int *bin_n) {
    for (int axis = 0; axis < 3; ++axis)
        for (int k = axis * BINS; k < axis * BINS + nb; ++k) {
            float16 rec = in[k];
            bin_n[k] += as_int(rec.s3);
            bins[k] = level_min16(bins[k], rec);
        }
}

/* Half areas of three packed (lo, -hi) boxes, one per lane; per lane half_area's float32
 * operations (hi - lo as -(-hi) - lo is exact). */
inline float4 level_areas3(float8 b0, float8 b1, float8 b2, float scale) {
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

/* Split heuristic over the bins, the three axes as the lanes of one vector. Per axis a
 * forward scan accumulates the left side's (count, box) for every plane, a backward scan the
 * right side's; the SAH metric of plane p is SA(L_p)·N(L_p) + SA(R_p)·N(R_p). Returns the
 * cheapest metric (ties: lowest axis, then lowest plane), or INFINITY with axis -1 when no
 * plane of a binnable axis has primitives on both sides. */
inline float level_best_plane(const float16 *bins, const int *bin_n, int nb, float4 scale,
                              float area_scale, int *best_axis, int *best_plane) {
    float4 left_area[BINS];
    int4 left_n[BINS];
    float8 b0 = (float8)(INFINITY), b1 = b0, b2 = b0;
    int4 n = (int4)(0);
    for (int p = 0; p < nb - 1; ++p) {
        b0 = min8(b0, bins[p].lo);
        b1 = min8(b1, bins[BINS + p].lo);
        b2 = min8(b2, bins[2 * BINS + p].lo);
        n += (int4)(bin_n[p], bin_n[BINS + p], bin_n[2 * BINS + p], 0);
        left_area[p] = level_areas3(b0, b1, b2, area_scale);
        left_n[p] = n;
    }
    b0 = b1 = b2 = (float8)(INFINITY);
    n = (int4)(0);
    float4 axis_best = (float4)(INFINITY);
    int4 axis_plane = (int4)(-1);
    for (int p = nb - 2; p >= 0; --p) {
        b0 = min8(b0, bins[p + 1].lo);
        b1 = min8(b1, bins[BINS + p + 1].lo);
        b2 = min8(b2, bins[2 * BINS + p + 1].lo);
        n += (int4)(bin_n[p + 1], bin_n[BINS + p + 1], bin_n[2 * BINS + p + 1], 0);
        float4 metric = left_area[p] * convert_float4(left_n[p])
                        + level_areas3(b0, b1, b2, area_scale) * convert_float4(n);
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

/* Leaf or split: a node may be a leaf when n <= max_leaf, and is one when no plane beats
 * intersecting all its primitives: c_isect·n·SA <= c_trav·SA + c_isect·metric (both sides
 * times SA(node), so a zero-area node needs no division). No plane and too many primitives:
 * split by index. */
inline int split_decision(int n, int best_axis, float best_metric, float node_area,
                          float c_trav, float c_isect, int max_leaf) {
    if (best_axis < 0) return n <= max_leaf ? MODE_LEAF : MODE_MEDIAN;
    if (n <= max_leaf && c_isect * (float)n * node_area <= c_trav * node_area + c_isect * best_metric)
        return MODE_LEAF;
    return MODE_SPLIT_BIN;
}

/* Binned level nodes of at most this many primitives are binned from their primitives by
 * evaluate_splits (chunk_runs = DIRECT_RUNS), not from runs their parent's partition wrote:
 * a run's bins cost more than reading so few primitives again. Above every default
 * subtree_threshold, so the default build never takes this path. */
#define DIRECT_BIN_MAX 256
#define DIRECT_RUNS (-2)

/* What the plan gives a node of n primitives with centroid extent `extent` at `depth`:
 * one primitive: a leaf; at most subtree_threshold: deferred; no extent or too deep: split
 * by index (or a leaf); otherwise binned. The partition asks it of the children it is about
 * to bin, so both always agree. */
inline int plan_mode(int n, float4 extent, int depth, int subtree_threshold, int max_leaf) {
    if (n == 1) return MODE_LEAF;
    if (n <= subtree_threshold) return MODE_SMALL;
    if (depth >= SAH_DEPTH_LIMIT || !(extent.x > 0.0f || extent.y > 0.0f || extent.z > 0.0f))
        return n <= max_leaf ? MODE_LEAF : MODE_MEDIAN;
    return MODE_BIN;
}

#endif /* CLBVH_BINS_H */
