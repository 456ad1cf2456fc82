/* Shared definitions of the clbvh build kernels.
 *
 * Build options (-D), fixed per compiled program: BINS (bins per axis, sizes private
 * arrays), CHUNK (primitives per chunk work-item), SAH_DEPTH_LIMIT, MAX_DEPTH. The SAH
 * constants and the leaf size are kernel arguments, so changing them compiles nothing.
 *
 * Arithmetic contract: FP_CONTRACT is off and divisions are correctly rounded (the host
 * passes -cl-fp32-correctly-rounded-divide-sqrt), so a float32 numpy port can reproduce
 * every decision bit for bit. Boxes are only ever combined with min/max, which is exact:
 * a node's box is the exact union of its triangles' vertices, so bounds are conservative
 * without any outward rounding.
 */
#ifndef CLBVH_COMMON_H
#define CLBVH_COMMON_H
#pragma OPENCL FP_CONTRACT OFF

/* Node decisions, written by the plan and split kernels. */
#define MODE_LEAF 0      /* finished: a leaf */
#define MODE_BIN 1       /* binned SAH split (decided by evaluate_splits) */
#define MODE_MEDIAN 2    /* split by index: first n/2 of the current order go left */
#define MODE_SMALL 3     /* finished later by the subtree kernel */
#define MODE_SPLIT_BIN 4 /* evaluate_splits chose a bin plane */

/* Whether a decided node splits into two children. */
inline int is_split(int mode) { return mode == MODE_SPLIT_BIN || mode == MODE_MEDIAN; }

/* Centroid of a primitive box: the box centre, halves first so 1e38 never overflows. */
inline float4 box_centroid(float4 lo, float4 hi) { return 0.5f * lo + 0.5f * hi; }

/* a < b ? a : b and a > b ? a : b per lane: PoCL's fmin and fmax bit for bit on non-NaN
 * operands (zero signs included; the device refuses NaN), but always inlined, where PoCL
 * leaves its builtins as out-of-line calls in all but the smallest kernels. */
inline float4 min4(float4 a, float4 b) { return a < b ? a : b; }
inline float4 max4(float4 a, float4 b) { return a > b ? a : b; }
/* For boxes packed as (lo, -hi): one minimum updates both corners. */
inline float8 min8(float8 a, float8 b) { return a < b ? a : b; }

/* Half surface area of a box after scaling by the power of two `scale`; empty boxes give 0. */
inline float half_area(float4 lo, float4 hi, float scale) {
    float4 d = max4((hi - lo) * scale, (float4)(0.0f));
    return d.x * d.y + d.y * d.z + d.z * d.x;
}

inline float axis_of(float4 v, int axis) { return axis == 0 ? v.x : (axis == 1 ? v.y : v.z); }

/* Bins of a node of n primitives: BINS, or with adaptive bins min(BINS, 4 + n/16), since a
 * small node cannot use many bins (Embree's rule is min(32, 4 + 0.05 n)) and every bin costs
 * a clear and two scan steps. Kept in sync with twin.bins_for. */
inline int bins_for(int n, int adaptive) { return adaptive ? min(BINS, 4 + n / 16) : BINS; }

/* Bin scale of an axis: nb / extent, or 0 for an axis that cannot be binned (no extent, or
 * an extent so small that nb / extent overflows). Every kernel derives a node's bins from
 * the same float32 operations, so binning and partition always agree. */
inline float bin_scale(float extent, int nb) {
    float k = (float)nb / extent;
    return (extent > 0.0f && k < INFINITY) ? k : 0.0f;
}

inline float4 bin_scales(float4 extent, int nb) {
    return (float4)(bin_scale(extent.x, nb), bin_scale(extent.y, nb), bin_scale(extent.z, nb), 0.0f);
}

/* Bin of a centroid coordinate. c >= c_lo holds exactly (c_lo is the min of the same
 * values), so the index is never negative; clamp: rounding, or a centroid on the upper
 * bound, can give nb. */
inline int bin_of(float c, float c_lo, float k, int nb) {
    return min((int)((c - c_lo) * k), nb - 1);
}

inline float4 empty_lo(void) { return (float4)(INFINITY); }
inline float4 empty_hi(void) { return (float4)(-INFINITY); }

#endif /* CLBVH_COMMON_H */
