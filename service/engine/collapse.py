"""Wide layouts: a binary BVH collapsed into a W-wide tree (W = 4 or 8) by SAH.

The optimal collapse of Ylitie, Karras and Laine 2017 ("Efficient incoherent ray traversal
on GPUs through compressed wide BVHs", section 3.1), as a dynamic programme over the binary
tree's levels, bottom-up, vectorised over each level. ``C(n, i)`` is the least cost of the
binary subtree ``n`` given as at most ``i`` children of a wide node (slots):

* ``C(n, 1)``: ``n`` itself is one slot: a leaf (binary leaf ``n``: ``c_isect * A(n) *
  count(n)``) or a wide interior node (``c_trav * A(n) + D(n, W)``);
* ``C(n, i) = min(C(n, i - 1), D(n, i))`` for ``i > 1``, with the distribution
  ``D(n, j) = min over 0 < k < j of C(left, k) + C(right, j - k)``.

Wide leaves are the binary tree's leaves (the same ``first``/``count`` ranges of the same
``prim_index``); every wide node is a binary node, with its exact box. ``C(root, 1)`` divided
by the root's area is the wide tree's SAH cost: ``c_trav`` per wide interior node visited
(its W child boxes are tested together) plus ``c_isect`` per triangle, areas relative to
the root's (``wide_sah_cost``; with W = 2 it is the binary tree's ``sah_cost``).

Layout: breadth-first, root 0; a node's children are its slots in the binary tree's left to
right order, ``-1`` after the last one. Ties in the programme take the fewer slots.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import area_scale, half_area
from .options import BuildOptions
from .result import BuildResult

#: Layout option -> the tree's width.
LAYOUT_WIDTHS = {"bvh2": 2, "bvh4": 4, "bvh8": 8}

#: Decisions of ``C(n, i)`` for ``i > 1``: fewer slots, or distribute over the children.
_FEWER, _DISTRIBUTE = 0, 1


@dataclass
class WideTree:
    """A W-wide BVH: per node its box, its children (``-1`` for none) and its leaf range."""

    width: int
    node_min: np.ndarray  # (N, 3) float32
    node_max: np.ndarray  # (N, 3) float32
    children: np.ndarray  # (N, W) int32, -1 for none; all -1 for a leaf
    first: np.ndarray  # (N,) int32: leaf's first slot; interior: its subtree's first slot
    count: np.ndarray  # (N,) int32: leaf's primitive count; 0 for an interior node
    prim_index: np.ndarray  # (M,) int32, the binary tree's
    #: ``wide_sah_cost``, ``wide_node_count``, ``wide_leaf_count``, ``wide_depth``, ``layout``.
    stats: dict[str, object] = field(default_factory=dict)

    def arrays(self) -> dict[str, np.ndarray]:
        return {"node_min": self.node_min, "node_max": self.node_max,
                "children": self.children, "first": self.first, "count": self.count,
                "prim_index": self.prim_index}

    @property
    def node_count(self) -> int:
        return int(self.children.shape[0])


def _levels(left: np.ndarray, right: np.ndarray) -> list[np.ndarray]:
    """The binary tree's nodes level by level from the root."""
    levels = [np.zeros(1, dtype=np.int64)]
    while True:
        nodes = levels[-1]
        inner = nodes[left[nodes] >= 0]
        if not inner.size:
            return levels
        levels.append(np.stack([left[inner], right[inner]], axis=1).ravel())


def node_areas(node_min: np.ndarray, node_max: np.ndarray) -> np.ndarray:
    """Half areas relative to the root's in float64 (all 1 for a root of zero area, as the
    statistics count it, ``stats.py``)."""
    scale = area_scale(node_min[0].astype(np.float64), node_max[0].astype(np.float64))
    area = half_area(node_min, node_max, scale)
    if area[0] == 0.0:
        return np.ones_like(area)
    return area / area[0]


def _programme(result: BuildResult, width: int, c_trav: float, c_isect: float,
               area: np.ndarray, levels: list[np.ndarray]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``cost[n, i - 1] = C(n, i)``, the decision of each ``C(n, i)`` and the best ``k``
    of each ``D(n, i)`` (columns 0 and 1 unused)."""
    n_nodes = result.left.shape[0]
    cost = np.empty((n_nodes, width), dtype=np.float64)
    choice = np.full((n_nodes, width), _FEWER, dtype=np.int8)
    split = np.zeros((n_nodes, width), dtype=np.int8)
    left, right, count = result.left, result.right, result.count
    for nodes in reversed(levels):
        leaves = nodes[left[nodes] < 0]
        cost[leaves] = (c_isect * area[leaves] * count[leaves])[:, None]
        inner = nodes[left[nodes] >= 0]
        if not inner.size:
            continue
        cl, cr = cost[left[inner]], cost[right[inner]]
        dist = np.empty((inner.size, width + 1))
        for j in range(2, width + 1):
            # candidates k = 1 .. j-1: C(left, k) + C(right, j - k)
            candidates = cl[:, : j - 1] + cr[:, j - 2:: -1][:, : j - 1]
            best = np.argmin(candidates, axis=1)
            dist[:, j] = candidates[np.arange(inner.size), best]
            split[inner, j - 1] = best + 1
        cost[inner, 0] = c_trav * area[inner] + dist[:, width]
        for j in range(2, width + 1):
            fewer = cost[inner, j - 2]
            take = dist[:, j] < fewer  # ties: fewer slots
            cost[inner, j - 1] = np.where(take, dist[:, j], fewer)
            choice[inner, j - 1] = np.where(take, _DISTRIBUTE, _FEWER)
    return cost, choice, split


def _slots(nodes: np.ndarray, result: BuildResult, width: int, choice: np.ndarray,
           split: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The wide children of the binary interior ``nodes`` (each one a wide interior
    node): ``(owner, slot)`` pairs, owners' positions in ``nodes``, slots in left to
    right order within each owner."""
    left, right = result.left.astype(np.int64), result.right.astype(np.int64)
    k = split[nodes, width - 1].astype(np.int64)
    owner = np.repeat(np.arange(nodes.size), 2)
    node = np.stack([left[nodes], right[nodes]], axis=1).ravel()
    budget = np.stack([k, width - k], axis=1).ravel()
    while True:
        open_ = (budget > 1) & (left[node] >= 0)
        fewer = open_ & (choice[node, budget - 1] == _FEWER)
        while fewer.any():  # C(n, i) = C(n, i - 1): follow down to the decision that holds
            budget = np.where(fewer, budget - 1, budget)
            open_ = (budget > 1) & (left[node] >= 0)
            fewer = open_ & (choice[node, budget - 1] == _FEWER)
        if not open_.any():
            return owner, node
        reps = np.where(open_, 2, 1)
        k = split[node, budget - 1].astype(np.int64)
        owner2, node2, budget2 = (np.repeat(a, reps) for a in (owner, node, budget))
        start = np.cumsum(reps) - reps
        first, second = start[open_], start[open_] + 1
        opened = node[open_]
        node2[first], node2[second] = left[opened], right[opened]
        budget2[first], budget2[second] = k[open_], budget[open_] - k[open_]
        owner, node, budget = owner2, node2, budget2


def collapse(result: BuildResult, width: int, c_trav: float = 0.5,
             c_isect: float = 1.0) -> WideTree:
    """The SAH-optimal W-wide collapse of ``result`` (see the module docstring)."""
    if width not in (2, 4, 8):
        raise ValueError(f"width must be 2, 4 or 8, got {width}")
    area = node_areas(result.node_min, result.node_max)
    levels = _levels(result.left, result.right)
    cost, choice, split = _programme(result, width, c_trav, c_isect, area, levels)

    order = [np.zeros(1, dtype=np.int64)]  # binary node of every wide node, level by level
    child_rows: list[np.ndarray] = []
    level = order[0]
    next_index = 1
    while True:
        inner = level[result.left[level] >= 0]
        rows = np.full((level.size, width), -1, dtype=np.int64)
        if not inner.size:
            child_rows.append(rows)
            break
        owner, slot = _slots(inner, result, width, choice, split)
        position = np.arange(owner.size) - np.searchsorted(owner, owner)  # rank in owner
        inner_rows = np.flatnonzero(result.left[level] >= 0)
        rows[inner_rows[owner], position] = next_index + np.arange(owner.size)
        child_rows.append(rows)
        next_index += owner.size
        order.append(slot)
        level = slot
    binary = np.concatenate(order)
    children = np.concatenate(child_rows).astype(np.int32)
    leaf = result.left[binary] < 0
    tree = WideTree(
        width=width,
        node_min=np.ascontiguousarray(result.node_min[binary]),
        node_max=np.ascontiguousarray(result.node_max[binary]),
        children=children,
        first=np.ascontiguousarray(result.first[binary]),
        count=np.ascontiguousarray(result.count[binary]),
        prim_index=result.prim_index,
    )
    wide_area = area[binary]
    sah = float(c_trav * wide_area[~leaf].sum()
                + c_isect * (wide_area[leaf] * tree.count[leaf]).sum())
    tree.stats = {
        "layout": f"bvh{width}",
        "wide_sah_cost": sah,
        "wide_sah_cost_programme": float(cost[0, 0]),
        "wide_node_count": tree.node_count,
        "wide_leaf_count": int(np.count_nonzero(leaf)),
        "wide_depth": len(order) - 1,
    }
    return tree


def collapse_result(result: BuildResult, options: BuildOptions) -> None:
    """``result.wide``: the collapse ``options.layout`` asks for, its statistics (and
    ``collapse_seconds``) added to ``result.stats``."""
    import time

    start = time.perf_counter()
    result.wide = collapse(result, LAYOUT_WIDTHS[options.layout], options.c_trav,
                           options.c_isect)
    result.wide.stats["collapse_seconds"] = time.perf_counter() - start
    result.stats.update(result.wide.stats)
