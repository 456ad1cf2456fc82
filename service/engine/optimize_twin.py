"""Numpy twin of ``kernels/optimize.cl`` ``restructure_treelets``: the same float32
operations in the same order, vectorised over the treelet roots of one level, so that the
optimised trees are byte-identical to the device's (``tests/test_optimize.py``)."""

from __future__ import annotations

from functools import cache

import numpy as np

from .geometry import half_area32 as geometry_half_area32
from .optimize import TREELET_LEAVES, PassRunner, node_cost, optimize_tree, tree_scale
from .options import BuildOptions
from .result import BuildResult

F32 = np.float32
#: optimize.cl ACCEPT: 1 - 2^-16, exact in float32.
ACCEPT = F32(1.0 - 2.0 ** -16)


def half_area32(lo: np.ndarray, hi: np.ndarray, scale: np.float32) -> np.ndarray:
    """common.h ``half_area`` on (..., >=3) float32 corners (float4 rows welcome)."""
    return geometry_half_area32(lo[..., :3], hi[..., :3], scale)


@cache
def partitions(s: int) -> np.ndarray:
    """The kernel's partitions of subset ``s``: P (holding its lowest leaf), in its order."""
    low = s & -s
    rest = s ^ low
    parts, sub = [], rest
    while True:
        sub = (sub - 1) & rest
        parts.append(sub | low)
        if sub == 0:
            return np.array(parts, dtype=np.int64)


def restructure_level(roots: np.ndarray, lo: np.ndarray, hi: np.ndarray, left: np.ndarray,
                      right: np.ndarray, count: np.ndarray, cost_of: np.ndarray,
                      scale: np.float32, options: BuildOptions) -> int:
    """Restructure the treelets of ``roots`` (one depth) in place; return how many changed."""
    n = roots.shape[0]
    if n == 0:
        return 0
    rows = np.arange(n)
    leaf = np.zeros((n, TREELET_LEAVES), dtype=np.int64)
    internal = np.zeros((n, TREELET_LEAVES - 1), dtype=np.int64)
    leaf[:, 0], leaf[:, 1], internal[:, 0] = left[roots], right[roots], roots
    k = np.full(n, 2)
    columns = np.arange(TREELET_LEAVES)
    # Step 1: grow every treelet by its first largest expandable leaf (k - 1 internals).
    for _ in range(TREELET_LEAVES - 2):
        expandable = (columns < k[:, None]) & (left[leaf] >= 0)
        area = np.where(expandable, half_area32(lo[leaf], hi[leaf], scale), F32(-1))
        grow = expandable.any(axis=1) & (k < TREELET_LEAVES)
        g = rows[grow]
        best = np.argmax(area[g], axis=1)
        node = leaf[g, best]
        internal[g, k[g] - 1] = node
        leaf[g, best] = left[node]
        leaf[g, k[g]] = right[node]
        k[g] += 1
    changed = 0
    for size in range(2, TREELET_LEAVES + 1):
        g = rows[k == size]
        if g.size:
            changed += _solve(leaf[g, :size], internal[g, :size - 1], lo, hi, left, right,
                              count, cost_of, scale, options)
    return changed


def _solve(leaf: np.ndarray, internal: np.ndarray, lo: np.ndarray, hi: np.ndarray,
           left: np.ndarray, right: np.ndarray, count: np.ndarray, cost_of: np.ndarray,
           scale: np.float32, options: BuildOptions) -> int:
    """Steps 2-4 of the kernel for treelets of one leaf count."""
    g, k = leaf.shape
    rows = np.arange(g)
    full = (1 << k) - 1
    box_lo = np.zeros((g, full + 1, lo.shape[1]), dtype=F32)
    box_hi = np.zeros_like(box_lo)
    area = np.zeros((g, full + 1), dtype=F32)
    cost = np.zeros((g, full + 1), dtype=F32)
    part = np.zeros((g, full + 1), dtype=np.int64)
    prims = np.zeros((g, full + 1), dtype=np.int32)
    # Step 2: subsets in increasing order (every proper subset comes first).
    for s in range(1, full + 1):
        low = s & -s
        if s == low:
            i = low.bit_length() - 1
            box_lo[:, s], box_hi[:, s] = lo[leaf[:, i]], hi[leaf[:, i]]
            cost[:, s], prims[:, s] = cost_of[leaf[:, i]], count[leaf[:, i]]
            continue
        box_lo[:, s] = np.minimum(box_lo[:, s ^ low], box_lo[:, low])
        box_hi[:, s] = np.maximum(box_hi[:, s ^ low], box_hi[:, low])
        area[:, s] = half_area32(box_lo[:, s], box_hi[:, s], scale)
        prims[:, s] = prims[:, s ^ low] + prims[:, low]
        ps = partitions(s)
        sums = cost[:, ps] + cost[:, s ^ ps]
        pick = np.argmin(sums, axis=1)  # the first minimum: the kernel's strict <
        cost[:, s] = node_cost(prims[:, s], area[:, s], sums[rows, pick], options)[0]
        part[:, s] = ps[pick]

    # Step 3: the current topology's cost, internals from the last formed.
    mask = np.zeros((g, k - 1), dtype=np.int64)
    current = np.zeros((g, k - 1), dtype=F32)
    bits = 1 << np.arange(k)
    for j in range(k - 2, -1, -1):
        node = internal[:, j]
        c = []
        m_sides = []
        for kids in (left[node], right[node]):
            is_leaf = leaf == kids[:, None]
            m = np.where(is_leaf, bits, 0).sum(axis=1)
            later = internal[:, j + 1:] == kids[:, None]
            m = m + np.where(later, mask[:, j + 1:], 0).sum(axis=1)
            # One of the two matches: the other term adds an exact 0.
            c.append(np.where(is_leaf, cost[:, bits], F32(0)).sum(axis=1, dtype=F32)
                     + np.where(later, current[:, j + 1:], F32(0)).sum(axis=1, dtype=F32))
            m_sides.append(m)
        mask[:, j] = m_sides[0] | m_sides[1]
        current[:, j] = node_cost(prims[rows, mask[:, j]], area[rows, mask[:, j]],
                                  c[0] + c[1], options)[0]
    accept = cost[:, full] < current[:, 0] * ACCEPT
    cost_of[internal[~accept, 0]] = current[~accept, 0]
    a = rows[accept]
    if a.size == 0:
        return 0

    # Step 4: rewrite breadth-first, reusing the internals' slots in order.
    leaf, internal, part = leaf[a], internal[a], part[a]
    box_lo, box_hi, prims, cost = box_lo[a], box_hi[a], prims[a], cost[a]
    cost_of[internal[:, 0]] = cost[:, full]
    rows = np.arange(a.size)
    queue_node = np.zeros((a.size, k - 1), dtype=np.int64)
    queue_mask = np.zeros((a.size, k - 1), dtype=np.int64)
    queue_node[:, 0], queue_mask[:, 0] = internal[:, 0], full
    tail = np.ones(a.size, dtype=np.int64)  # equals the next free internal slot
    for head in range(k - 1):
        node, s = queue_node[:, head], queue_mask[:, head]
        p = part[rows, s]
        kid = []
        for m in (p, s ^ p):
            single = (m & (m - 1)) == 0
            position = np.log2(np.where(single, m, 1)).astype(np.int64)
            child = np.where(single, leaf[rows, position], internal[rows, np.minimum(tail, k - 2)])
            grown = rows[~single]
            lo[child[grown]] = box_lo[grown, m[grown]]
            hi[child[grown]] = box_hi[grown, m[grown]]
            count[child[grown]] = prims[grown, m[grown]]
            cost_of[child[grown]] = cost[grown, m[grown]]
            queue_node[grown, tail[grown]] = child[grown]
            queue_mask[grown, tail[grown]] = m[grown]
            tail[grown] += 1
            kid.append(child)
        left[node], right[node] = kid[0], kid[1]
    return int(a.size)


def numpy_pass(scale: np.float32, options: BuildOptions) -> PassRunner:
    """The optimiser's pass in numpy (``optimize_twin``): the device's bytes."""
    def run(roots: list[np.ndarray], *tree: np.ndarray) -> int:
        return sum(restructure_level(level, *tree, scale, options) for level in roots)

    return run


def optimize_numpy(result: BuildResult, triangles: np.ndarray,
                   options: BuildOptions) -> BuildResult:
    """The optimised tree computed by the numpy twin (tests compare it with the device's)."""
    tree, extra = optimize_tree(result, triangles, options,
                                numpy_pass(tree_scale(result), options))
    tree.stats = extra
    return tree
