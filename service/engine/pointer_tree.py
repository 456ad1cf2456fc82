"""A tree in pointer form (children anywhere) while it is restructured, and its layout back
into the node layout of ``result.py``.

The layout is canonical: breadth first, children in (left, right) order, leaves' primitives
in left-to-right order, so it depends only on the topology and never on the slots a
restructuring reused (nor on the node order of the tree it started from).
"""

from __future__ import annotations

import numpy as np

from .result import BuildResult

_ROW = np.dtype((np.void, 16))


def rows(boxes: np.ndarray) -> np.ndarray:
    """A (n, 4) float32 array as n 16-byte items: numpy gathers and scatters whole rows of
    it several times faster than through 2-D fancy indexing."""
    return boxes.view(_ROW)[:, 0]


def union_up(lo: np.ndarray, hi: np.ndarray, nodes: np.ndarray, left: np.ndarray,
             right: np.ndarray) -> None:
    """The boxes of ``nodes`` as the unions of their children's, in place."""
    kids_l, kids_r = left[nodes], right[nodes]
    rows(lo)[nodes] = rows(np.minimum(np.take(lo, kids_l, axis=0), np.take(lo, kids_r, axis=0)))
    rows(hi)[nodes] = rows(np.maximum(np.take(hi, kids_l, axis=0), np.take(hi, kids_r, axis=0)))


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


def treelet_roots(left: np.ndarray, right: np.ndarray, levels: list[np.ndarray],
                  count: np.ndarray, treelet_leaves: int) -> list[np.ndarray]:
    """The treelet roots of a pass, deepest level first: interior nodes with an interior
    child (a node whose two children are leaves has one topology only) that hold at least
    ``treelet_leaves`` primitives or are the largest subtree under one that does (Karras and
    Aila's gamma: such a treelet spans its whole subtree, so roots inside it would redo it)."""
    parent_count = np.zeros(left.shape[0], dtype=np.int64)
    parent_count[0] = treelet_leaves
    for level in levels:
        parent_count[left[level]] = count[level]
        parent_count[right[level]] = count[level]
    roots = []
    for level in reversed(levels):
        deep = (left[left[level]] >= 0) | (left[right[level]] >= 0)
        big = (count[level] >= treelet_leaves) | (parent_count[level] >= treelet_leaves)
        roots.append(level[deep & big].astype(np.int32))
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
        node_min=np.ascontiguousarray(np.take(node_lo, order, axis=0)[:, :3], dtype=np.float32),
        node_max=np.ascontiguousarray(np.take(node_hi, order, axis=0)[:, :3], dtype=np.float32),
        left=new_left, right=new_right, first=new_first.astype(np.int32), count=new_count,
        prim_index=np.ascontiguousarray(new_prims, dtype=np.int32), depth=depth)


def split_leaves(result: BuildResult, prim_lo: np.ndarray,
                 prim_hi: np.ndarray) -> tuple[np.ndarray, ...]:
    """The tree with every leaf split into leaves of one primitive (halves of its
    ``prim_index`` range, the first half left), in pointer form: ``(lo, hi, left, right,
    prim)`` with float4 boxes (the new nodes' the unions of the primitives' boxes
    ``prim_lo``/``prim_hi`` (n, 4); the build's boxes are already tight) and ``prim`` the
    primitive of each leaf (-1 elsewhere)."""
    n_old = result.node_count
    n_new = n_old + 2 * int(np.sum(np.maximum(result.count[result.left < 0] - 1, 0)))
    left = np.full(n_new, -1, dtype=np.int32)
    right = np.full(n_new, -1, dtype=np.int32)
    left[:n_old], right[:n_old] = result.left, result.right
    lo = np.zeros((n_new, 4), dtype=np.float32)
    hi = np.zeros((n_new, 4), dtype=np.float32)
    lo[:n_old, :3], hi[:n_old, :3] = result.node_min, result.node_max
    prim = np.full(n_new, -1, dtype=np.int32)
    slot = np.flatnonzero(result.left < 0)
    first = result.first[slot].astype(np.int64)
    count = result.count[slot].astype(np.int64)
    free = n_old
    split_rounds = []
    while slot.size:
        single = count == 1
        ones = result.prim_index[first[single]]
        prim[slot[single]] = ones
        rows(lo)[slot[single]] = rows(prim_lo)[ones]
        rows(hi)[slot[single]] = rows(prim_hi)[ones]
        slot, first, count = slot[~single], first[~single], count[~single]
        kids = free + 2 * np.arange(slot.size)
        free += 2 * slot.size
        left[slot], right[slot] = kids, kids + 1
        split_rounds.append(slot)
        half = (count + 1) // 2
        slot = np.stack([kids, kids + 1], axis=1).reshape(-1)
        first = np.stack([first, first + half], axis=1).reshape(-1)
        count = np.stack([half, count - half], axis=1).reshape(-1)
    for level in reversed(split_rounds):
        union_up(lo, hi, level, left, right)
    return lo, hi, left, right, prim


def dirty_roots(levels: list[np.ndarray], left: np.ndarray, right: np.ndarray,
                touched: np.ndarray) -> np.ndarray:
    """Nodes whose treelet a pass after one that rewrote ``touched`` may change: the
    ancestors of touched nodes (their subtrees changed) and the children of touched nodes
    (their parents' counts, which pick the roots, changed). Every other root would find its
    treelet as the last pass left it and keep it, so skipping it leaves the same tree."""
    dirty = touched.copy()
    for level in reversed(levels):
        dirty[level] |= dirty[left[level]] | dirty[right[level]]
    for level in levels:
        hit = level[touched[level]]
        dirty[left[hit]] = True
        dirty[right[hit]] = True
    return dirty


def collapse_and_lay_out(lo: np.ndarray, hi: np.ndarray, left: np.ndarray, right: np.ndarray,
                         prim: np.ndarray, size: np.ndarray, collapse: np.ndarray,
                         levels: list[np.ndarray]) -> BuildResult:
    """The pointer tree of one-primitive leaves (``prim``; ``size`` primitives under each
    node, ``levels`` its ``interior_levels``) with every ``collapse`` node made one leaf of
    the primitives under it (left to right), laid out canonically."""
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
