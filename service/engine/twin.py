"""The float64 twin of the device builder: the same greedy top-down SAH, in numpy.

Tests compare every device build with this one (SAH cost within 1e-4 relative on the same
options). It is written for clarity, one node at a time, in the order the device emits
nodes (breadth-first, siblings adjacent), and it follows the device's decisions rule for
rule:

1. Primitive boxes are the exact float32 min/max of each triangle's vertices; centroids are
   the box centres. Surface areas are taken from extents scaled by a power of two chosen
   from the root box (``area_scale``), so 1e-18 and 1e18 scenes cost the same as unit ones.
2. A node with one primitive is a leaf. Otherwise the candidate planes are evaluated:
   ``binned``: equal bins of the centroid range on each axis with non-zero extent (``bins``,
   or ``bins_for(n)`` fewer for small nodes with ``adaptive_bins``);
   ``sweep``: all n-1 boundaries between primitives sorted by centroid (ties by index).
   The cost of a plane is the split metric ``SA(L)·N(L) + SA(R)·N(R)``; the cheapest wins,
   ties to the lowest axis, then the lowest plane.
3. Leaf when ``n <= max_leaf_size`` and the leaf cost ``c_isect·n·SA(node)`` is not above
   the split cost ``c_trav·SA(node) + c_isect·metric`` (both sides times SA(node), so a
   zero-area node needs no division).
4. All centroids coincide, or depth >= SAH_DEPTH_LIMIT: split by index (``median_split``),
   or make a leaf when ``n <= max_leaf_size``.
5. The partition is stable: each side keeps the node's current order.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np

from .geometry import area_scale, bin_scale, bins_for, half_area
from .options import SAH_DEPTH_LIMIT, BuildOptions
from .result import BuildResult
from .stats import tree_statistics


def primitive_bounds(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact per-triangle boxes (min/max needs no rounding), in float64."""
    tri = np.asarray(triangles, dtype=np.float64)
    return tri.min(axis=1), tri.max(axis=1)


def bin_indices(centroids: np.ndarray, c_lo: float, k: float, bins: int) -> np.ndarray:
    """Bin of each centroid on one axis. Clamp: rounding, or a centroid on the upper bound,
    can give ``bins``."""
    idx = np.floor((centroids - c_lo) * k).astype(np.int64)
    return np.clip(idx, 0, bins - 1)


def _prefix_boxes(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Running union of boxes (k, 3): forward scan."""
    return np.minimum.accumulate(lo, axis=0), np.maximum.accumulate(hi, axis=0)


def _suffix_boxes(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Running union from the back: backward scan."""
    flo, fhi = _prefix_boxes(lo[::-1], hi[::-1])
    return flo[::-1], fhi[::-1]


def best_binned_split(
    lo: np.ndarray, hi: np.ndarray, cen: np.ndarray, bins: int, scale: float
) -> tuple[float, int, int, np.ndarray] | None:
    """Cheapest bin plane of one node: (metric, axis, plane, goes_left mask), or None."""
    best: tuple[float, int, int, np.ndarray] | None = None
    c_lo, c_hi = cen.min(axis=0), cen.max(axis=0)
    for axis in range(3):
        k = bin_scale(float(c_hi[axis] - c_lo[axis]), bins)
        if k == 0.0:
            continue  # zero centroid extent: nothing to bin on this axis
        b = bin_indices(cen[:, axis], c_lo[axis], k, bins)
        # Bin counting: count and box of the primitives in each bin.
        counts = np.bincount(b, minlength=bins)
        bin_lo = np.full((bins, 3), np.inf)
        bin_hi = np.full((bins, 3), -np.inf)
        np.minimum.at(bin_lo, b, lo)
        np.maximum.at(bin_hi, b, hi)
        # Forward scan over the planes (left sides), backward scan (right sides).
        left_lo, left_hi = _prefix_boxes(bin_lo, bin_hi)
        right_lo, right_hi = _suffix_boxes(bin_lo, bin_hi)
        n_left = np.cumsum(counts)[:-1]
        n_right = counts.sum() - n_left
        metric = (half_area(left_lo[:-1], left_hi[:-1], scale) * n_left
                  + half_area(right_lo[1:], right_hi[1:], scale) * n_right)
        metric = np.where((n_left > 0) & (n_right > 0), metric, np.inf)
        plane = int(np.argmin(metric))
        if np.isfinite(metric[plane]) and (best is None or metric[plane] < best[0]):
            best = (float(metric[plane]), axis, plane, b <= plane)
    return best


def best_sweep_split(
    lo: np.ndarray, hi: np.ndarray, cen: np.ndarray, ids: np.ndarray, scale: float
) -> tuple[float, int, int, np.ndarray] | None:
    """Cheapest of all n-1 planes between primitives sorted by centroid, on each axis."""
    n = lo.shape[0]
    if n < 2:
        return None
    best: tuple[float, int, int, np.ndarray] | None = None
    for axis in range(3):
        # Ties go by triangle index, as in the device's presorted lists.
        order = np.lexsort((ids, cen[:, axis]))
        slo, shi = lo[order], hi[order]
        left_lo, left_hi = _prefix_boxes(slo, shi)
        right_lo, right_hi = _suffix_boxes(slo, shi)
        k = np.arange(1, n)  # primitives on the left of plane k-1
        metric = (half_area(left_lo[:-1], left_hi[:-1], scale) * k
                  + half_area(right_lo[1:], right_hi[1:], scale) * (n - k))
        plane = int(np.argmin(metric))
        if best is None or metric[plane] < best[0]:
            goes_left = np.zeros(n, dtype=bool)
            goes_left[order[: plane + 1]] = True
            best = (float(metric[plane]), axis, plane, goes_left)
    return best


def median_split(cen: np.ndarray, ids: np.ndarray, method: str) -> np.ndarray:
    """Split by index: the first half of the node's order (binned: triangle index order;
    sweep: the x-sorted list, ties by index) goes left."""
    n = ids.shape[0]
    if method == "binned":
        return np.arange(n) < n // 2
    goes_left = np.zeros(n, dtype=bool)
    goes_left[np.lexsort((ids, cen[:, 0]))[: n // 2]] = True
    return goes_left


def build_twin(triangles: np.ndarray, options: BuildOptions | None = None) -> BuildResult:
    """Build the BVH in float64 on the host; the reference for the device builder."""
    options = options or BuildOptions()
    start = time.perf_counter()
    prim_lo, prim_hi = primitive_bounds(triangles)
    centroids = 0.5 * prim_lo + 0.5 * prim_hi
    count_total = prim_lo.shape[0]
    scale = area_scale(prim_lo.min(axis=0), prim_hi.max(axis=0))

    capacity = max(2 * count_total - 1, 1)
    node_min = np.zeros((capacity, 3))
    node_max = np.zeros((capacity, 3))
    left = np.full(capacity, -1, dtype=np.int32)
    first = np.zeros(capacity, dtype=np.int32)
    count = np.zeros(capacity, dtype=np.int32)
    order = np.arange(count_total, dtype=np.int32)

    node_min[0], node_max[0] = prim_lo.min(axis=0), prim_hi.max(axis=0)
    first[0], count[0] = 0, count_total
    next_free = 1
    queue: deque[tuple[int, int]] = deque([(0, 0)])  # (node, depth), FIFO = breadth-first
    while queue:
        node, depth = queue.popleft()
        begin, n = int(first[node]), int(count[node])
        if n == 1:
            continue  # leaf
        ids = order[begin:begin + n]
        lo, hi, cen = prim_lo[ids], prim_hi[ids], centroids[ids]
        node_area = float(half_area(node_min[node], node_max[node], scale))
        split = None
        if depth < SAH_DEPTH_LIMIT and np.any(cen.max(axis=0) > cen.min(axis=0)):
            split = (best_binned_split(lo, hi, cen,
                                       bins_for(n, options.bins, options.adaptive_bins), scale)
                     if options.method == "binned" else best_sweep_split(lo, hi, cen, ids, scale))
        if split is not None:
            metric, _, _, goes_left = split
            split_cost = options.c_trav * node_area + options.c_isect * metric
            if n <= options.max_leaf_size and options.c_isect * n * node_area <= split_cost:
                continue  # leaf: no plane beats intersecting everything here
        elif n <= options.max_leaf_size:
            continue  # nothing to split on, and small enough to be a leaf
        else:
            goes_left = median_split(cen, ids, options.method)
        # Stable partition of the node's range.
        order[begin:begin + n] = np.concatenate([ids[goes_left], ids[~goes_left]])
        n_left = int(goes_left.sum())
        left[node] = next_free
        for child, (c_begin, c_n) in enumerate(((begin, n_left), (begin + n_left, n - n_left))):
            index = next_free + child
            child_ids = order[c_begin:c_begin + c_n]
            node_min[index], node_max[index] = prim_lo[child_ids].min(0), prim_hi[child_ids].max(0)
            first[index], count[index] = c_begin, c_n
            queue.append((index, depth + 1))
        count[node] = 0
        next_free += 2

    used = next_free
    left = left[:used]
    right = np.where(left >= 0, left + 1, -1).astype(np.int32)
    result = BuildResult(
        node_min=node_min[:used].astype(np.float32),  # exact: unions of float32 values
        node_max=node_max[:used].astype(np.float32),
        left=left, right=right, first=first[:used], count=count[:used], prim_index=order,
    )
    result.stats = tree_statistics(result, options)
    result.stats["build_seconds"] = time.perf_counter() - start
    result.stats["device"] = "host (float64 twin)"
    return result
