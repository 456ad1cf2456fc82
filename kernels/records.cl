/* The finished tree's nodes as the wire format's 32-byte "bvh2" records (docs/FORMAT.md,
 * client/wire.py NODE_DTYPE), written on the device so the host downloads the records the
 * blob carries instead of interleaving the node arrays itself (60 MB for 1M triangles).
 *
 *   bytes  0-11  min x, y, z      f32   the node's lower corner (node_lo.xyz)
 *   bytes 12-23  max x, y, z      f32   upper corner (node_hi.xyz)
 *   bytes 24-27  right_or_first   i32   interior: second child (left + 1); leaf: first
 *   bytes 28-31  count            i32   interior: 0; leaf: primitives
 *
 * One work-item per node; the numpy twin is twin.node_records. */

__kernel void write_records(const int n_nodes, __global const float4 *node_lo,
                            __global const float4 *node_hi, __global const int *node_left,
                            __global const int *node_first, __global const int *node_count,
                            __global uint8 *records) {
    const int i = get_global_id(0);
    if (i >= n_nodes) return;
    const float4 lo = node_lo[i];
    const float4 hi = node_hi[i];
    const int left = node_left[i];
    const int link = left < 0 ? node_first[i] : left + 1;  // siblings are adjacent
    records[i] = (uint8)(as_uint(lo.x), as_uint(lo.y), as_uint(lo.z), as_uint(hi.x),
                         as_uint(hi.y), as_uint(hi.z), (uint)link, (uint)node_count[i]);
}
