/* bin_chunks: the bins of the binned nodes whose parent's partition could not bin them (the
 * roots, and children of index splits): one work-item per chunk with a fresh slot
 * (chunk.w >= 0, see plan_binned_level), the count and the (box, centroid box) of its
 * primitives in each bin on each of the 3 axes, in private memory, written to the slot with
 * the run's count. Every other level's bins come out of the partition (partition.cl). No
 * atomics: the result cannot depend on the order in which work-items run.
 *
 * Layout of run_bins: per slot, BIN_RECORDS float16 records (bins.h); runs[slot]: the
 * number of primitives the slot's bins hold.
 */
#include "common.h"
#include "bins.h"

__kernel void bin_chunks(__global const int4 *chunks, __global const int *node_count,
                         int adaptive, __global const float4 *node_clo,
                         __global const float4 *node_chi, __global const float4 *pos_lo,
                         __global const float4 *pos_hi, __global float16 *run_bins,
                         __global int *runs, int n_chunks) {
    int c = get_global_id(0);
    if (c >= n_chunks) return;
    int4 chunk = chunks[c];
    int node = chunk.x, slot = chunk.w;
    if (slot < 0) return;  // binned by its parent's partition, or not binned
    float16 bins[BIN_RECORDS];
    int bin_n[BIN_RECORDS];
    int nb = bins_for(node_count[node], adaptive);
    clear_level_bins(bins, bin_n, nb);
    float4 c_lo = node_clo[node];
    accumulate_level_bins(chunk.y, chunk.z, pos_lo, pos_hi, c_lo,
                          bin_scales(node_chi[node] - c_lo, nb), nb, bins, bin_n);
    store_level_bins(run_bins + (size_t)slot * BIN_RECORDS, bins, bin_n, nb);
    runs[slot] = chunk.z - chunk.y;
}
