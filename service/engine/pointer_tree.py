"""A tree in pointer form (children anywhere) while it is restructured, and its layout back
into the node layout of ``result.py``.

The layout is canonical: breadth first, children in (left, right) order, leaves' primitives
in left-to-right order, so it depends only on the topology and never on the slots a
restructuring reused (nor on the node order of the tree it started from).

``split_leaves``, ``primitive_slots`` and ``gather_layout`` are the numpy twins of device
steps (``optimize.DeviceSteps``); the twin optimiser (``optimize_twin``) runs them.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .result import BuildResult
from .threads import side_by_side

_ROW = np.dtype((np.void, 16))
#: The x, y, z of a float4 row or of a triangle corner.
XYZ_ITEM = np.dtype((np.void, 12))


def rows(boxes: np.ndarray) -> np.ndarray:
    """A (n, 4) float32 array as n 16-byte items: numpy gathers and scatters whole rows of
    it several times faster than through 2-D fancy indexing."""
    return boxes.view(_ROW)[:, 0]


def xyz_rows(boxes: np.ndarray) -> np.ndarray:
    """The x, y, z of a C-contiguous (n, 4) or (n, 3) float32 array as n 12-byte items (a
    view): numpy copies them as one strided run, not as n rows of 3 floats."""
    return np.ndarray((boxes.shape[0],), dtype=XYZ_ITEM, buffer=boxes,
                      strides=(boxes.strides[0],))


def xyz(boxes: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Rows ``nodes`` of (n, 4) float4 ``boxes`` as a contiguous (m, 3): gathered as whole
    16-byte rows, which numpy does several times faster than 12-byte items."""
    picked = rows(boxes)[nodes].view(np.float32).reshape(-1, 4)
    return xyz_rows(picked).copy().view(np.float32).reshape(-1, 3)


def union_up(boxes: np.ndarray, nodes: np.ndarray, left: np.ndarray, right: np.ndarray,
             union: np.ufunc) -> None:
    """The boxes' corners of ``nodes`` as ``union`` (np.minimum for the low corners,
    np.maximum for the high) of their children's, in place."""
    items = rows(boxes)
    items[nodes] = rows(union(items[left[nodes]].view(np.float32),
                              items[right[nodes]].view(np.float32)).reshape(-1, 4))


def children_of(nodes: np.ndarray, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """The children of ``nodes`` in (left, right) order, node by node."""
    kids = np.empty(2 * nodes.shape[0], dtype=left.dtype)
    np.take(left, nodes, out=kids[0::2])
    np.take(right, nodes, out=kids[1::2])
    return kids


def interior_levels(left: np.ndarray, right: np.ndarray) -> list[np.ndarray]:
    """Interior nodes of each depth (root 0), each level in breadth-first order."""
    interior = left >= 0
    levels: list[np.ndarray] = []
    frontier = np.zeros(1, dtype=left.dtype)
    while True:
        inner = frontier[interior[frontier]]
        if inner.size == 0:
            return levels
        levels.append(inner)
        frontier = children_of(inner, left, right)


def treelet_roots(left: np.ndarray, right: np.ndarray, levels: list[np.ndarray],
                  count: np.ndarray, treelet_leaves: int) -> list[np.ndarray]:
    """The treelet roots of a pass, deepest level first: interior nodes with an interior
    child (a node whose two children are leaves has one topology only) that hold at least
    ``treelet_leaves`` primitives or are the largest subtree under one that does (Karras and
    Aila's gamma: such a treelet spans its whole subtree, so roots inside it would redo it)."""
    big_parent = np.zeros(left.shape[0], dtype=bool)
    big_parent[0] = True
    interior = left >= 0
    roots = []
    for level in reversed(levels):
        kids_l, kids_r = left[level], right[level]
        deep = interior[kids_l] | interior[kids_r]
        big = count[level] >= treelet_leaves
        big_parent[kids_l] = big
        big_parent[kids_r] = big
        roots.append((level, deep, big))
    return [level[deep & (big | big_parent[level])].astype(np.int32)
            for level, deep, big in roots]


def grown_links(result: BuildResult, n_new: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``left``, ``right`` of ``result`` widened to ``n_new`` nodes (the new ones leaves),
    and ``prim`` = -1 for all of them: the arrays a leaf split fills."""
    n_old = result.node_count
    left = np.empty(n_new, dtype=np.int32)
    right = np.empty(n_new, dtype=np.int32)
    left[:n_old], right[:n_old] = result.left, result.right
    left[n_old:] = -1
    right[n_old:] = -1
    return left, right, np.full(n_new, -1, dtype=np.int32)


def split_leaves(result: BuildResult, prim_lo: np.ndarray,
                 prim_hi: np.ndarray) -> tuple[np.ndarray, ...]:
    """The tree with every leaf split into leaves of one primitive (halves of its
    ``prim_index`` range, the first half left), in pointer form: ``(lo, hi, left, right,
    prim)`` with float4 boxes (the new nodes' the unions of the primitives' boxes
    ``prim_lo``/``prim_hi`` (n, 4); the build's boxes are already tight) and ``prim`` the
    primitive of each leaf (-1 elsewhere). The low and the high corners are filled side by
    side."""
    n_old = result.node_count
    slot = np.flatnonzero(result.left < 0).astype(np.int32)
    count = result.count[slot]
    n_new = n_old + 2 * int(np.sum(np.maximum(count.astype(np.int64) - 1, 0)))
    left, right, prim = grown_links(result, n_new)
    first = result.first[slot]
    free = n_old
    split_rounds, singles = [], []
    while slot.size:
        single = count == 1
        if single.any():
            leaves = slot[single]
            ones = result.prim_index[first[single]]
            prim[leaves] = ones
            singles.append((leaves, ones))
            keep = ~single
            slot, first, count = slot[keep], first[keep], count[keep]
        start, free = free, free + 2 * slot.size
        kids = np.arange(start, free, 2, dtype=np.int32)
        left[slot] = kids
        right[slot] = kids + 1
        split_rounds.append(slot)
        half = (count + 1) // 2
        slot = np.arange(start, free, dtype=np.int32)  # the kids, left and right in turn
        first = np.stack([first, first + half], axis=1).reshape(-1)
        count = np.stack([half, count - half], axis=1).reshape(-1)

    def corners(node_box: np.ndarray, prim_box: np.ndarray, union: np.ufunc) -> np.ndarray:
        boxes = np.zeros((n_new, 4), dtype=np.float32)
        xyz_rows(boxes[:n_old])[:] = xyz_rows(np.ascontiguousarray(node_box, np.float32))
        for leaves, ones in singles:
            rows(boxes)[leaves] = rows(prim_box)[ones]
        for level in reversed(split_rounds):
            union_up(boxes, level, left, right, union)
        return boxes

    lo, hi = side_by_side(lambda: corners(result.node_min, prim_lo, np.minimum),
                          lambda: corners(result.node_max, prim_hi, np.maximum))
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


def primitive_slots(left: np.ndarray, right: np.ndarray, prim: np.ndarray, size: np.ndarray,
                    levels: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Every node's first primitive slot in left-to-right order (top-down over ``levels``,
    ``size`` primitives under each node) and the one-primitive leaves' ``prim`` in that
    order."""
    first = np.zeros(left.shape[0], dtype=np.int32)
    for level in levels:
        kids_l = left[level]
        starts = first[level]
        first[kids_l] = starts
        first[right[level]] = starts + size[kids_l]
    leaves = prim >= 0
    prim_index = np.empty(int(size[0]), dtype=np.int32)
    prim_index[first[leaves]] = prim[leaves]
    return first, prim_index


def collapsed_layout(left: np.ndarray, right: np.ndarray,
                     collapse: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The canonical layout of the tree with every ``collapse`` node made a leaf: the old
    node of every new slot (breadth first, children in (left, right) order), the new left
    children (-1 for leaves; the right child follows the left) and the depths."""
    interior = (left >= 0) & ~collapse
    depths: list[np.ndarray] = []
    links: list[tuple[np.ndarray, np.ndarray]] = []  # (new slots, their left children's)
    frontier, start = np.zeros(1, dtype=left.dtype), 0
    while True:
        depths.append(frontier)
        inner = np.flatnonzero(interior[frontier])
        if inner.size == 0:
            break
        below = start + frontier.shape[0]  # the next depth's first slot
        links.append((start + inner, np.arange(below, below + 2 * inner.size, 2)))
        frontier, start = children_of(frontier[inner], left, right), below
    order = np.concatenate(depths)
    new_left = np.full(order.shape[0], -1, dtype=np.int32)
    for at, kids in links:
        new_left[at] = kids
    depth = np.repeat(np.arange(len(depths), dtype=np.int32), [d.shape[0] for d in depths])
    return order, new_left, depth


def collapse_and_lay_out(lo: np.ndarray, hi: np.ndarray, left: np.ndarray, right: np.ndarray,
                         prim: np.ndarray, size: np.ndarray, collapse: np.ndarray,
                         levels: list[np.ndarray],
                         slots: Callable[..., tuple[np.ndarray, np.ndarray]] | None = None,
                         gather: Callable[..., tuple[np.ndarray, ...]] | None = None,
                         layout: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                         ) -> BuildResult:
    """The pointer tree of one-primitive leaves (``prim``; ``size`` primitives under each
    node, ``levels`` its ``interior_levels``) with every ``collapse`` node made one leaf of
    the primitives under it (left to right), laid out canonically with its depths.

    Collapsing keeps the primitives' left-to-right order, so every node's first primitive
    slot is the one it has in the uncollapsed tree and ``prim_index`` is that order. The
    slots (top-down over ``levels``) and the layout (``collapsed_layout``, unless given)
    are found side by side, then the nodes' boxes, slots and counts gathered; ``slots`` and
    ``gather`` stand in for ``primitive_slots`` and ``gather_layout`` (the device's)."""
    find_slots = slots or primitive_slots
    if layout is None:
        (first, prim_index), layout = side_by_side(
            lambda: find_slots(left, right, prim, size, levels),
            lambda: collapsed_layout(left, right, collapse))
    else:
        first, prim_index = find_slots(left, right, prim, size, levels)
    order, new_left, depth = layout
    new_right = np.where(new_left >= 0, new_left + 1, -1).astype(np.int32)
    node_min, node_max, new_first, new_count = (gather or gather_layout)(
        order, new_left, lo, hi, first, size)
    return BuildResult(node_min=node_min, node_max=node_max, left=new_left, right=new_right,
                       first=new_first, count=new_count, prim_index=prim_index, depth=depth)


def gather_layout(order: np.ndarray, new_left: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                  first: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, ...]:
    """The laid-out nodes' (new slot i holds node ``order[i]``) boxes as (n, 3), first
    slots and counts (0 for interior nodes, ``new_left >= 0``); the boxes' two corners side
    by side."""
    node_min, node_max = side_by_side(lambda: xyz(lo, order), lambda: xyz(hi, order))
    new_count = size[order].astype(np.int32)
    new_count[new_left >= 0] = 0
    return node_min, node_max, first[order].astype(np.int32), new_count
