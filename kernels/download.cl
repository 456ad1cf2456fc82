/* pack_boxes: the nodes' float4 corners as packed (x, y, z) rows, so that the host downloads
 * the (N, 3) arrays it returns and nothing else (copies: the same bits). One work-item per
 * CHUNK nodes. */
#include "common.h"

__kernel void pack_boxes(int n_nodes, __global const float4 *node_lo,
                         __global const float4 *node_hi, __global float *node_min,
                         __global float *node_max) {
    int begin = get_global_id(0) * CHUNK;
    int end = min(begin + CHUNK, n_nodes);
    for (int i = begin; i < end; ++i) {
        float4 lo = node_lo[i], hi = node_hi[i];
        node_min[3 * i] = lo.x; node_min[3 * i + 1] = lo.y; node_min[3 * i + 2] = lo.z;
        node_max[3 * i] = hi.x; node_max[3 * i + 1] = hi.y; node_max[3 * i + 2] = hi.z;
    }
}
