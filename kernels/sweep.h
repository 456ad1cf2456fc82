/* The exact sweep's plane evaluation, shared by its level kernel (sweep_chunk_eval, one
 * chunk of a node at a time) and its subtree kernel (sweep_subtrees, a whole node). */
#ifndef CLBVH_SWEEP_H
#define CLBVH_SWEEP_H

#include "common.h"

/* The planes after positions [begin, end) of one axis list, in a node whose primitives are
 * positions [first, first + n) of it. Forward scan from the box of the positions before
 * begin: the left area at every position. Backward scan from the box of those after end:
 * the metric SA(L)·N(L) + SA(R)·N(R) of every plane but the node's last position's, the
 * lowest kept (the lowest position on ties). *best_k: the primitives left of that plane,
 * -1 when none was evaluated. */
inline float sweep_planes(__global const int *list, int begin, int end, int first, int n,
                          float4 before_lo, float4 before_hi, float4 after_lo,
                          float4 after_hi, float area_scale, __global const float4 *prim_lo,
                          __global const float4 *prim_hi, __global float *left_area,
                          int *best_k) {
    // Forward scan: left side of the plane after position j holds [first, j].
    float4 lo = before_lo, hi = before_hi;
    for (int j = begin; j < end; ++j) {
        int p = list[j];
        lo = min4(lo, prim_lo[p]); hi = max4(hi, prim_hi[p]);
        left_area[j] = half_area(lo, hi, area_scale);
    }
    // Backward scan: right side holds (j, first + n).
    lo = after_lo; hi = after_hi;
    float best = INFINITY;
    int k_best = -1;
    for (int j = end - 1; j >= begin; --j) {
        int k = j - first + 1;  // primitives on the left
        if (k < n) {
            float metric = left_area[j] * (float)k + half_area(lo, hi, area_scale) * (float)(n - k);
            if (metric <= best) { best = metric; k_best = k; }  // <=: lowest position
        }
        int p = list[j];
        lo = min4(lo, prim_lo[p]); hi = max4(hi, prim_hi[p]);
    }
    *best_k = k_best;
    return best;
}

#endif /* CLBVH_SWEEP_H */
