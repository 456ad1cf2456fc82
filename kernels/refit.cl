/* Refit: new bounds for an existing tree whose triangles moved (same topology), bottom-up.
 *
 * refit_leaves    one work-item per CHUNK leaves (the list `leaves`): a leaf's box is the
 *                 union of the vertices of its triangles prim_index[first .. first+count).
 * refit_interior  one launch per tree level, deepest first; one work-item per CHUNK nodes
 *                 of the level (`order[begin .. end)`): a node's box is the union of its two
 *                 children's (left, left + 1), which the previous launch (or the leaf
 *                 launch) finished.
 *
 * Exactness: boxes are combined with min/max only, on order keys (below) rather than on
 * floats, so every box is the exact float32 union of its vertices whatever the order of
 * the reduction, and the numpy twin (service/refit.py, refit_numpy) matches bit for bit.
 * Bounds are therefore conservative by exact comparison: every vertex of a leaf's
 * triangles lies in the leaf's box, every child box in its parent's.
 *
 * Order key of a float32 (its bits b as int): b for b >= 0, b ^ 0x7fffffff for b < 0. It is
 * a strictly increasing map from the floats (without NaN; refit input is validated finite)
 * onto the ints with -0.0 just below +0.0, and it is its own inverse. Integer min/max of
 * keys is min/max of the floats with a total order, hence independent of evaluation order
 * even for signed zeros (fmin(-0.0, +0.0) may return either). The host turns the keys of
 * node_lo/node_hi back into floats after the download.
 *
 * Boxes are stored as 3 ints per node (node_lo, node_hi: (N, 3) int32 keys), the layout of
 * the (N, 3) float32 node_min/node_max arrays.
 */

#ifndef CHUNK
#define CHUNK 64
#endif

inline int3 order_key(int3 bits) { return bits ^ ((bits >> 31) & (int3)(0x7fffffff)); }

__kernel void refit_leaves(int n_leaves, __global const int *leaves,
                           __global const int *first, __global const int *count,
                           __global const int *prim_index,
                           __global const int *tri /* (T, 9) float32 bits */,
                           __global int *node_lo, __global int *node_hi) {
    int begin = get_global_id(0) * CHUNK;
    int end = min(begin + CHUNK, n_leaves);
    for (int j = begin; j < end; ++j) {
        int node = leaves[j];
        int slot = first[node], stop = slot + count[node];
        int3 lo = (int3)(INT_MAX), hi = (int3)(INT_MIN);
        for (; slot < stop; ++slot) {
            size_t t = (size_t)prim_index[slot];
            __global const int *v = tri + 9 * t;
            int3 a = order_key(vload3(0, v));
            int3 b = order_key(vload3(1, v));
            int3 c = order_key(vload3(2, v));
            lo = min(lo, min(min(a, b), c));
            hi = max(hi, max(max(a, b), c));
        }
        vstore3(lo, node, node_lo);
        vstore3(hi, node, node_hi);
    }
}

__kernel void refit_interior(int begin, int end, __global const int *order,
                             __global const int *left,
                             __global int *node_lo, __global int *node_hi) {
    int j = begin + get_global_id(0) * CHUNK;
    int stop = min(j + CHUNK, end);
    for (; j < stop; ++j) {
        int node = order[j];
        int kid = left[node];
        vstore3(min(vload3(kid, node_lo), vload3(kid + 1, node_lo)), node, node_lo);
        vstore3(max(vload3(kid, node_hi), vload3(kid + 1, node_hi)), node, node_hi);
    }
}
