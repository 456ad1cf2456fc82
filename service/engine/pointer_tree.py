"""A tree in pointer form (children anywhere) while it is restructured, and its layout back
into the node layout of ``result.py``.

The layout is canonical: breadth first, children in (left, right) order, leaves' primitives
in left-to-right order, so it depends only on the topology and never on the slots a
restructuring reused (nor on the node order of the tree it started from).
"""

from __future__ import annotations

import numpy as np

from .result import BuildResult


def interior_levels(left: np.ndarray, right: np.ndarray) -> list[np.ndarray]:
    """Interior nodes of each depth (root 0), each level in breadth-first order."""
    levels: list[np.ndarray] = []
    frontier = np.zeros(1, dtype=np.int64)
    while frontier.size:
        interior = frontier[left[frontier] >= 0]
        if interior.size == 0:
            break
        levels.append(interior)
        frontier = np.stack([left[interior], right[interior]], axis=1).reshape(-1)
    return levels


def treelet_roots(left: np.ndarray, right: np.ndarray,
                  levels: list[np.ndarray]) -> list[np.ndarray]:
    """The treelet roots of a pass, deepest level first: interior nodes with an interior
    child (a node whose two children are leaves has one topology only)."""
    roots = []
    for level in reversed(levels):
        deep = (left[left[level]] >= 0) | (left[right[level]] >= 0)
        roots.append(level[deep].astype(np.int32))
    return roots


def lay_out(node_lo: np.ndarray, node_hi: np.ndarray, left: np.ndarray, right: np.ndarray,
            first: np.ndarray, count: np.ndarray, prim_index: np.ndarray) -> BuildResult:
    """The pointer tree (leaves' ``first``/``count`` into ``prim_index``) as a BuildResult in
    the canonical layout, with its depths."""
    order_parts = [np.zeros(1, dtype=np.int64)]
    levels = interior_levels(left, right)
    for level in levels:
        order_parts.append(np.stack([left[level], right[level]], axis=1).reshape(-1))
    order = np.concatenate(order_parts)  # old index of every new slot
    n = order.shape[0]
    depth = np.repeat(np.arange(len(order_parts), dtype=np.int32),
                      [part.shape[0] for part in order_parts])
    new_of_old = np.empty(left.shape[0], dtype=np.int64)
    new_of_old[order] = np.arange(n)
    old_left = left[order]
    interior = old_left >= 0
    new_left = np.full(n, -1, dtype=np.int32)
    new_left[interior] = new_of_old[old_left[interior]]
    new_right = np.where(interior, new_left + 1, -1).astype(np.int32)

    # Primitive slots under each node, bottom-up; then each subtree's first slot, top-down.
    new_count = np.where(interior, 0, count[order]).astype(np.int32)
    size = new_count.astype(np.int64)
    starts = np.cumsum([0] + [part.shape[0] for part in order_parts])
    for d in range(len(order_parts) - 2, -1, -1):
        nodes = np.arange(starts[d], starts[d + 1])
        nodes = nodes[interior[nodes]]
        kids = new_left[nodes].astype(np.int64)
        size[nodes] = size[kids] + size[kids + 1]
    new_first = np.zeros(n, dtype=np.int64)
    for d in range(len(order_parts) - 1):
        nodes = np.arange(starts[d], starts[d + 1])
        nodes = nodes[interior[nodes]]
        kids = new_left[nodes].astype(np.int64)
        new_first[kids] = new_first[nodes]
        new_first[kids + 1] = new_first[nodes] + size[kids]

    leaves = np.flatnonzero(~interior)
    leaves = leaves[np.argsort(new_first[leaves], kind="stable")]
    old_first = first[order[leaves]].astype(np.int64)
    offsets = np.repeat(old_first - new_first[leaves], new_count[leaves])
    new_prims = prim_index[np.arange(prim_index.shape[0]) + offsets]
    return BuildResult(
        node_min=np.ascontiguousarray(node_lo[order, :3], dtype=np.float32),
        node_max=np.ascontiguousarray(node_hi[order, :3], dtype=np.float32),
        left=new_left, right=new_right, first=new_first.astype(np.int32), count=new_count,
        prim_index=np.ascontiguousarray(new_prims, dtype=np.int32), depth=depth)


def split_leaves(result: BuildResult, prim_lo: np.ndarray,
                 prim_hi: np.ndarray) -> tuple[np.ndarray, ...]:
    """The tree with every leaf split into leaves of one primitive (halves of its
    ``prim_index`` range, the first half left), in pointer form: ``(lo, hi, left, right,
    prim)`` with float4 boxes recomputed bottom-up from the primitives' boxes
    ``prim_lo``/``prim_hi`` (n, 4) and ``prim`` the primitive of each leaf (-1 elsewhere)."""
    n_old = result.node_count
    n_new = n_old + 2 * int(np.sum(np.maximum(result.count[result.left < 0] - 1, 0)))
    left = np.full(n_new, -1, dtype=np.int32)
    right = np.full(n_new, -1, dtype=np.int32)
    left[:n_old], right[:n_old] = result.left, result.right
    prim = np.full(n_new, -1, dtype=np.int32)
    slot = np.flatnonzero(result.left < 0)
    first = result.first[slot].astype(np.int64)
    count = result.count[slot].astype(np.int64)
    free = n_old
    while slot.size:
        single = count == 1
        prim[slot[single]] = result.prim_index[first[single]]
        slot, first, count = slot[~single], first[~single], count[~single]
        kids = free + 2 * np.arange(slot.size)
        free += 2 * slot.size
        left[slot], right[slot] = kids, kids + 1
        half = (count + 1) // 2
        slot = np.stack([kids, kids + 1], axis=1).reshape(-1)
        first = np.stack([first, first + half], axis=1).reshape(-1)
        count = np.stack([half, count - half], axis=1).reshape(-1)
    lo = np.zeros((n_new, 4), dtype=np.float32)
    hi = np.zeros((n_new, 4), dtype=np.float32)
    leaves = prim >= 0
    lo[leaves], hi[leaves] = prim_lo[prim[leaves]], prim_hi[prim[leaves]]
    for level in reversed(interior_levels(left, right)):
        lo[level] = np.minimum(lo[left[level]], lo[right[level]])
        hi[level] = np.maximum(hi[left[level]], hi[right[level]])
    return lo, hi, left, right, prim


def collapse_and_lay_out(lo: np.ndarray, hi: np.ndarray, left: np.ndarray, right: np.ndarray,
                         prim: np.ndarray, collapse: np.ndarray) -> BuildResult:
    """The pointer tree of one-primitive leaves (``prim``) with every ``collapse`` node made
    one leaf of the primitives under it (left to right), laid out canonically."""
    levels = interior_levels(left, right)
    size = (prim >= 0).astype(np.int64)
    for level in reversed(levels):
        size[level] = size[left[level]] + size[right[level]]
    first = np.zeros(left.shape[0], dtype=np.int64)
    for level in levels:
        first[left[level]] = first[level]
        first[right[level]] = first[level] + size[left[level]]
    leaves = prim >= 0
    order = np.empty(int(size[0]), dtype=np.int32)
    order[first[leaves]] = prim[leaves]
    cut_left = np.where(collapse, -1, left).astype(np.int32)
    cut_right = np.where(collapse, -1, right).astype(np.int32)
    return lay_out(lo, hi, cut_left, cut_right, first, size.astype(np.int32), order)
