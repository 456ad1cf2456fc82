/* Private bin arrays shared by bin_chunks, evaluate_splits and the subtree kernel.
 * Bins of axis a are entries [a*BINS, (a+1)*BINS). */
#ifndef CLBVH_BINS_H
#define CLBVH_BINS_H

inline void clear_bins(float4 *bin_lo, float4 *bin_hi, int *bin_n, int nb) {
    for (int axis = 0; axis < 3; ++axis)
        for (int k = axis * BINS; k < axis * BINS + nb; ++k) {
            bin_lo[k] = empty_lo(); bin_hi[k] = empty_hi(); bin_n[k] = 0;
        }
}

/* Add the primitives at positions [begin, end) to the bins (box arrays in position order:
 * they move with the partition, so every read here is sequential). All three axes are
 * updated without a branch; an axis that cannot be binned (scale 0) collects everything in
 * its bin 0 and is skipped by best_bin_plane. */
inline void accumulate_bins(int begin, int end,
                            __global const float4 *pos_lo, __global const float4 *pos_hi,
                            float4 c_lo, float4 scale, int nb, float4 *bin_lo,
                            float4 *bin_hi, int *bin_n) {
    for (int j = begin; j < end; ++j) {
        float4 lo = pos_lo[j], hi = pos_hi[j];
        float4 c = box_centroid(lo, hi);
        // bin_of on all three axes at once: the vector conversion is the same truncation,
        // and measured 2x faster than three scalar ones on PoCL.
        int4 k = min(convert_int4((c - c_lo) * scale), (int4)(nb - 1));
        int kx = k.x, ky = BINS + k.y, kz = 2 * BINS + k.z;
        bin_lo[kx] = fmin(bin_lo[kx], lo); bin_hi[kx] = fmax(bin_hi[kx], hi); bin_n[kx] += 1;
        bin_lo[ky] = fmin(bin_lo[ky], lo); bin_hi[ky] = fmax(bin_hi[ky], hi); bin_n[ky] += 1;
        bin_lo[kz] = fmin(bin_lo[kz], lo); bin_hi[kz] = fmax(bin_hi[kz], hi); bin_n[kz] += 1;
    }
}

/* Split heuristic over the bins. For each binnable axis: a forward scan
 * accumulates the left side's (count, box) for every plane, a backward scan the right
 * side's; the SAH metric of plane p is SA(L_p)·N(L_p) + SA(R_p)·N(R_p). Returns the cheapest
 * metric (ties: lowest axis, then lowest plane), or INFINITY with axis -1 when no plane
 * has primitives on both sides. */
inline float best_bin_plane(const float4 *bin_lo, const float4 *bin_hi, const int *bin_n,
                            int nb, float4 scale, float area_scale, int *best_axis,
                            int *best_plane) {
    float best = INFINITY;
    *best_axis = -1;
    *best_plane = -1;
    for (int axis = 0; axis < 3; ++axis) {
        if (!(axis_of(scale, axis) > 0.0f)) continue;  // not binnable
        int base = axis * BINS;
        // Forward scan: the left side of plane p holds bins 0..p.
        float left_area[BINS];
        int left_n[BINS];
        float4 lo = empty_lo(), hi = empty_hi();
        int n = 0;
        for (int p = 0; p < nb - 1; ++p) {
            lo = fmin(lo, bin_lo[base + p]); hi = fmax(hi, bin_hi[base + p]);
            n += bin_n[base + p];
            left_area[p] = half_area(lo, hi, area_scale);
            left_n[p] = n;
        }
        // Backward scan: the right side of plane p holds bins p+1..nb-1.
        lo = empty_lo(); hi = empty_hi(); n = 0;
        float axis_best = INFINITY;
        int axis_plane = -1;
        for (int p = nb - 2; p >= 0; --p) {
            lo = fmin(lo, bin_lo[base + p + 1]); hi = fmax(hi, bin_hi[base + p + 1]);
            n += bin_n[base + p + 1];
            if (n == 0 || left_n[p] == 0) continue;
            float metric = left_area[p] * (float)left_n[p] + half_area(lo, hi, area_scale) * (float)n;
            if (metric <= axis_best) { axis_best = metric; axis_plane = p; }  // <=: lowest plane
        }
        if (axis_plane >= 0 && axis_best < best) {
            best = axis_best; *best_axis = axis; *best_plane = axis_plane;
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

#endif /* CLBVH_BINS_H */
