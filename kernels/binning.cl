/* bin_chunks: for a chunk of a binned node, the count and the box of the
 * primitives in each of the BINS bins on each of the 3 axes, in private memory, written
 * out per chunk. Nodes of one chunk are binned by evaluate_splits directly, so this kernel
 * only serves nodes spread over several chunks (several work-items), and it never uses
 * atomics: the result cannot depend on the order in which work-items run.
 *
 * Layout of chunk_bins: per bin slot (chunk.w), 3*BINS records of two float4 (lo, hi); lo.w carries the
 * count as int bits.
 */
#include "common.h"
#include "bins.h"

__kernel void bin_chunks(__global const int4 *chunks, __global const int *node_count,
                         int adaptive, __global const float4 *node_clo, __global const float4 *node_chi,
                         __global const float4 *pos_lo, __global const float4 *pos_hi,
                         __global float4 *chunk_bins,
                         int n_chunks) {
    int c = get_global_id(0);
    if (c >= n_chunks) return;
    int4 chunk = chunks[c];
    int node = chunk.x;
    if (chunk.w < 0) return;  // not a chunk of a multi-chunk binned node
    float4 bin_lo[3 * BINS], bin_hi[3 * BINS];
    int bin_n[3 * BINS];
    int nb = bins_for(node_count[node], adaptive);
    clear_bins(bin_lo, bin_hi, bin_n, nb);
    float4 c_lo = node_clo[node];
    accumulate_bins(chunk.y, chunk.z, pos_lo, pos_hi, c_lo, bin_scales(node_chi[node] - c_lo, nb),
                    nb, bin_lo, bin_hi, bin_n);
    __global float4 *out = chunk_bins + (size_t)chunk.w * 6 * BINS;
    for (int k = 0; k < 3 * BINS; ++k) {  // unused bins (k % BINS >= nb) are never read
        float4 lo = bin_lo[k];
        lo.w = as_float(bin_n[k]);
        out[2 * k] = lo;
        out[2 * k + 1] = bin_hi[k];
    }
}
