"""The exact sweep on the device: every plane between primitives sorted by centroid.

Three index lists, one per axis, are sorted once by (centroid, triangle index) and kept
sorted within every node by stable partitions, so each level costs O(n) like the binned
build: no per-node sort (see kernels/sweep.cl for the scans).

The initial sort runs on the host, of the float32 centroids computed with the device's own
formula so the order is the device's: one 64-bit key per triangle (the centroid's bits made
order-preserving as an unsigned integer, then the triangle index), sorted by numpy's
vectorised sort, 5x its stable argsort; the axes in two threads.
"""

from __future__ import annotations

import numpy as np
import pyopencl as cl

from .builder import DeviceBuild, Forest, LevelMethod
from .threads import run_pieces

_F32 = np.float32
_I32 = np.int32


def sorted_lists(triangles: np.ndarray, forest: Forest | None = None) -> np.ndarray:
    """(3, n) int32 position lists sorted by centroid on x, y, z (ties by triangle index),
    each tree's range of a forest sorted on its own. The boxes are indexed by position."""
    tri = np.asarray(triangles, dtype=_F32)
    lo = np.minimum(np.minimum(tri[:, 0], tri[:, 1]), tri[:, 2])
    hi = np.maximum(np.maximum(tri[:, 0], tri[:, 1]), tri[:, 2])
    centroids = _F32(0.5) * lo + _F32(0.5) * hi  # float32, as box_centroid on the device
    if forest is None:
        lists = np.empty((3, tri.shape[0]), dtype=_I32)
        run_pieces(3, lambda axis: _sort_axis(centroids[:, axis], lists[axis]))
        return lists
    order = forest.order
    tree = np.repeat(np.arange(len(forest.roots)), forest.roots[:, 1])
    cen = centroids[order]
    return np.stack([np.lexsort((order, cen[:, a], tree)) for a in range(3)]).astype(_I32)


def _sort_axis(centroids: np.ndarray, out: np.ndarray) -> None:
    """``out`` = the indices of ``centroids`` in (value, index) order, as a stable argsort
    gives them: keys (order-preserving bits << 32 | index) sorted, their low halves."""
    # + 0: -0.0 becomes +0.0, which the argsort counts equal to it.
    bits = np.ascontiguousarray(centroids + _F32(0)).view(np.uint32)
    # Order-preserving: negative floats have all bits flipped, others their sign bit set.
    key = np.where(bits >> np.uint32(31) != 0, ~bits, bits | np.uint32(0x80000000))
    keys = key.astype(np.uint64)
    keys <<= np.uint64(32)
    keys |= np.arange(keys.shape[0], dtype=np.uint64)
    keys.sort()
    np.copyto(out, keys & np.uint64(0xFFFFFFFF), casting="unsafe")  # the indices


class SweepLevels(LevelMethod):
    """Exact-sweep SAH over presorted lists: level by level, then the small nodes' subtrees
    in one launch."""

    def __init__(self, build: DeviceBuild, triangles: np.ndarray,
                 forest: Forest | None = None) -> None:
        self.b = build
        # Nodes of at most this many primitives are finished by ``sweep_subtrees``
        # (kernels/sweep_subtree.cl), one work-item each: the same tree as level by level,
        # without the deep levels' per-launch costs.
        self.subtree_threshold = build.options.subtree_threshold
        n = build.n_tri
        self.lists = build.upload(np.ascontiguousarray(sorted_lists(triangles, forest)))
        self.lists_tmp = build.ints(3 * n)
        self.side = build.buffer(n)
        self.left_area = build.buffer(4 * n)
        # The lists hold positions; the leaves' triangles are idx[x list], gathered at the end.
        build.index_buffer = self.lists

    def grow(self, chunk_capacity: int) -> None:
        b = self.b
        self.chunk_box = b.float4s(6 * chunk_capacity)
        self.chunk_before = b.float4s(6 * chunk_capacity)
        self.chunk_after = b.float4s(6 * chunk_capacity)
        self.chunk_best = b.buffer(8 * 3 * chunk_capacity)
        self.chunk_left = b.ints(3 * chunk_capacity)
        self.chunk_boxes = b.float4s(8 * chunk_capacity)

    def split_level(self, n_level: int, n_chunks: int, odd: int) -> None:
        b, kern, queue, o = self.b, self.b.kern, self.b.queue, self.b.options
        nt = b.n_tri
        if n_chunks:
            # Every plane's cost: chunk boxes, their per-node prefix scans, each chunk's best.
            kern.sweep_chunk_boxes(queue, n_chunks, chunks=b.chunks, n_chunks=n_chunks, n_tri=nt,
                                   node_mode=b.node_mode, lists=self.lists, prim_lo=b.prim_lo,
                                   prim_hi=b.prim_hi, chunk_box=self.chunk_box)
            kern.sweep_node_scan(queue, n_level, level=b.level, node_mode=b.node_mode,
                                 node_chunk_begin=b.node_chunk_begin,
                                 node_chunk_end=b.node_chunk_end, chunk_box=self.chunk_box,
                                 chunk_before=self.chunk_before, chunk_after=self.chunk_after)
            kern.sweep_chunk_eval(queue, n_chunks, chunks=b.chunks, n_chunks=n_chunks, n_tri=nt,
                                  area_scale=b.scale, node_mode=b.node_mode,
                                  node_first=b.node_first, node_count=b.node_count,
                                  lists=self.lists, prim_lo=b.prim_lo, prim_hi=b.prim_hi,
                                  chunk_before=self.chunk_before, chunk_after=self.chunk_after,
                                  left_area=self.left_area, chunk_best=self.chunk_best)
            kern.sweep_decide(queue, n_level, level=b.level, area_scale=b.scale,
                              c_trav=o.c_trav, c_isect=o.c_isect, max_leaf=o.max_leaf_size,
                              node_mode=b.node_mode, node_axis=b.node_axis,
                              node_plane=b.node_plane, node_chunk_begin=b.node_chunk_begin,
                              node_chunk_end=b.node_chunk_end, node_count=b.node_count,
                              node_lo=b.node_lo, node_hi=b.node_hi, chunk_best=self.chunk_best)
        kern.allocate_children(queue, 1, level=b.level, node_mode=b.node_mode,
                               node_left=b.node_left)
        if n_chunks:
            # The stable partition of all three lists: sides, counts, child records, scatter.
            chunked = {"chunks": b.chunks, "n_chunks": n_chunks, "n_tri": nt,
                       "node_mode": b.node_mode}
            kern.sweep_mark(queue, n_chunks, **chunked, node_axis=b.node_axis,
                            node_plane=b.node_plane, node_first=b.node_first,
                            node_count=b.node_count, lists=self.lists, side=self.side)
            kern.sweep_count(queue, n_chunks, **chunked, lists=self.lists, side=self.side,
                             prim_lo=b.prim_lo, prim_hi=b.prim_hi, chunk_left=self.chunk_left,
                             chunk_boxes=self.chunk_boxes)
            kern.sweep_emit(queue, n_level, level=b.level, node_mode=b.node_mode,
                            node_left=b.node_left, node_chunk_begin=b.node_chunk_begin,
                            node_chunk_end=b.node_chunk_end, node_first=b.node_first,
                            node_count=b.node_count, node_lo=b.node_lo, node_hi=b.node_hi,
                            node_clo=b.node_clo, node_chi=b.node_chi,
                            node_n_left=b.node_n_left, chunk_left=self.chunk_left,
                            chunk_boxes=self.chunk_boxes)
            kern.sweep_scatter(queue, n_chunks, **chunked, node_first=b.node_first,
                               node_n_left=b.node_n_left, lists=self.lists, side=self.side,
                               chunk_left=self.chunk_left, lists_tmp=self.lists_tmp)
            kern.sweep_copy_back(queue, n_chunks, **chunked, lists_tmp=self.lists_tmp,
                                 lists=self.lists)

    def build_subtrees(self, n_small: int, slot: cl.Buffer, size: cl.Buffer) -> None:
        b, o = self.b, self.b.options
        b.kern.sweep_subtrees(b.queue, n_small, small_nodes=b.small_nodes,
                              small_depth=b.small_depth, n_small=n_small, n_tri=b.n_tri,
                              area_scale=b.scale, c_trav=o.c_trav, c_isect=o.c_isect,
                              max_leaf=o.max_leaf_size, node_clo=b.node_clo,
                              node_chi=b.node_chi, lists=self.lists, lists_tmp=self.lists_tmp,
                              side=self.side, left_area=self.left_area, prim_lo=b.prim_lo,
                              prim_hi=b.prim_hi, **b.into_nodes(), subtree_slot=slot,
                              subtree_size=size)
