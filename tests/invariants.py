"""Structural checks of a finished tree, shared by the test files (``from invariants import ...``).

``check_tree`` asserts every rule of the node layout documented in ``service/result.py`` and
the build rules of ``service/twin.py`` that a tree alone can show:

* shapes and dtypes of the seven arrays; root is node 0;
* links: ``right == left + 1`` for interior nodes, ``-1/-1`` for leaves, children after
  their parent, every node but the root the child of exactly one node (so the links form
  one tree rooted at 0, nothing unreachable);
* primitives: ``prim_index`` is a permutation of the input triangles, the leaves'
  ``[first, first + count)`` ranges tile it, interior nodes have ``count == 0`` and
  ``first`` equal to the start of their subtree (left child's ``first``; the right child
  starts where the left subtree ends);
* leaf sizes: ``1 <= count <= max_leaf_size`` (a node over ``max_leaf_size`` is always
  split, by index when no plane separates it);
* boxes, by exact float32 comparison: every vertex of a leaf's triangles inside the leaf's
  box (and, with ``tight=True``, the leaf box *equal* to the union of its triangles' vertex
  boxes), every child box inside its parent's, and every interior box equal to the union
  of its two children's;
* depth ``<= max_depth``;
* statistics: every number finite, and the float64 recomputation
  (``clbvh.service.engine.stats.tree_statistics``) equal to ``stats`` wherever ``stats``
  has the key.

Everything is vectorised (per tree level at worst), so a 1M-triangle tree checks in
about a second.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from clbvh.service.engine.options import MAX_DEPTH, BuildOptions
from clbvh.service.engine.result import ARRAY_NAMES, BuildResult
from clbvh.service.engine.stats import node_depths, tree_statistics

#: Statistics that ``tree_statistics`` recomputes from the arrays alone.
RECOMPUTED_KEYS = (
    "sah_cost", "sah_cost_unit", "interior_area_sum", "leaf_area_count_sum", "node_count",
    "leaf_count", "max_depth", "mean_leaf_depth", "leaf_size_min", "leaf_size_mean",
    "leaf_size_max", "leaf_size_histogram", "triangles",
)


def tree_arrays(result_or_arrays: Any) -> dict[str, np.ndarray]:
    """The seven arrays of a ``BuildResult``, a client ``BVH``, an npz or a mapping."""
    if isinstance(result_or_arrays, Mapping) or hasattr(result_or_arrays, "files"):
        return {name: np.asarray(result_or_arrays[name]) for name in ARRAY_NAMES}
    return {name: np.asarray(getattr(result_or_arrays, name)) for name in ARRAY_NAMES}


def tree_stats(result_or_arrays: Any) -> dict[str, object] | None:
    stats = getattr(result_or_arrays, "stats", None)
    if isinstance(result_or_arrays, Mapping):
        stats = result_or_arrays.get("stats", stats)
    return dict(stats) if isinstance(stats, Mapping) else None


def renamed_to_kept(result_or_arrays: Any, kept: np.ndarray) -> dict[str, Any]:
    """A ``drop_invalid`` tree (``prim_index`` names source triangles) with ``prim_index``
    renamed to positions among the sorted ``kept`` source indices, for ``check_tree``
    against the kept triangles alone."""
    arrays: dict[str, Any] = tree_arrays(result_or_arrays)
    prim = arrays["prim_index"]
    position = np.searchsorted(kept, prim)
    assert np.array_equal(np.asarray(kept)[position], prim), "prim_index names a dropped one"
    arrays["prim_index"] = position.astype(np.int32)
    arrays["stats"] = tree_stats(result_or_arrays)
    return arrays


def node_records(result: BuildResult) -> list[tuple[object, ...]]:
    """Every node as (first, count, is_leaf, box), sorted: the tree without its numbering.
    A node and its only-child chain cannot share all of these (children hold fewer
    primitives), so equal lists mean equal trees."""
    size = np.where(result.left < 0, result.count, 0).astype(np.int64)
    depth = node_depths(result.left)
    interior = np.flatnonzero(result.left >= 0)
    for level in range(int(depth.max()) - 1, -1, -1):
        nodes = interior[depth[interior] == level]
        kids = result.left[nodes]
        size[nodes] = size[kids] + size[kids + 1]
    return sorted(
        (int(result.first[i]), int(size[i]), bool(result.left[i] < 0),
         result.node_min[i].tobytes(), result.node_max[i].tobytes())
        for i in range(result.node_count))


def assert_same_arrays(a: Any, b: Any) -> None:
    """The seven arrays of ``a`` and ``b`` are byte-identical (same dtype, shape and bytes)."""
    arrays_a, arrays_b = tree_arrays(a), tree_arrays(b)
    for name in ARRAY_NAMES:
        x, y = arrays_a[name], arrays_b[name]
        assert x.dtype == y.dtype, f"{name}: dtype {x.dtype} != {y.dtype}"
        assert x.shape == y.shape, f"{name}: shape {x.shape} != {y.shape}"
        if x.tobytes() != y.tobytes():
            diff = np.flatnonzero((x != y).reshape(x.shape[0], -1).any(axis=1))
            raise AssertionError(f"{name}: {diff.size} rows differ, first at {diff[:5].tolist()}")


def _finite_numbers(value: object, path: str) -> None:
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return
    if isinstance(value, int | float | np.integer | np.floating):
        assert math.isfinite(float(value)), f"stats[{path}] = {value} is not finite"
    elif isinstance(value, Mapping):
        for key, item in value.items():
            _finite_numbers(item, f"{path}.{key}" if path else str(key))
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            _finite_numbers(item, f"{path}[{i}]")


def _slot_sizes(left: np.ndarray, count: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Primitive slots under each node: leaves' counts summed bottom-up, level by level."""
    size = count.astype(np.int64).copy()
    interior = np.flatnonzero(left >= 0)
    interior_depth = depth[interior]
    for level in range(int(depth.max()) - 1, -1, -1):
        nodes = interior[interior_depth == level]
        kids = left[nodes].astype(np.int64)
        size[nodes] = size[kids] + size[kids + 1]
    return size


def check_tree(result_or_arrays: Any, triangles: np.ndarray,
               options: BuildOptions | None = None, max_depth: int = MAX_DEPTH, *,
               tight: bool = True) -> dict[str, np.ndarray]:
    """Assert every invariant of the tree (module docstring); return the arrays and depths.

    ``options`` defaults to ``stats["options"]`` when the result carries them, else to
    ``BuildOptions()``; it sets ``max_leaf_size`` and the cost constants of the statistics.
    """
    arrays = tree_arrays(result_or_arrays)
    stats = tree_stats(result_or_arrays)
    if options is None:
        recorded = (stats or {}).get("options")
        options = BuildOptions(**recorded) if isinstance(recorded, Mapping) else BuildOptions()
    tri = np.asarray(triangles, dtype=np.float32)
    assert tri.ndim == 3 and tri.shape[1:] == (3, 3), tri.shape
    n_tri = tri.shape[0]

    node_min, node_max = arrays["node_min"], arrays["node_max"]
    left, right = arrays["left"], arrays["right"]
    first, count, prim_index = arrays["first"], arrays["count"], arrays["prim_index"]

    # Shapes and dtypes.
    n_nodes = left.shape[0]
    assert n_nodes >= 1, "empty tree"
    assert node_min.dtype == np.float32 and node_max.dtype == np.float32
    assert node_min.shape == (n_nodes, 3) and node_max.shape == (n_nodes, 3)
    for name in ("left", "right", "first", "count", "prim_index"):
        assert arrays[name].dtype == np.int32, f"{name} dtype {arrays[name].dtype}"
        assert arrays[name].ndim == 1, f"{name} shape {arrays[name].shape}"
    for name in ("right", "first", "count"):
        assert arrays[name].shape[0] == n_nodes, f"{name} has {arrays[name].shape[0]} rows"
    assert prim_index.shape[0] == n_tri, f"prim_index has {prim_index.shape[0]} of {n_tri}"
    assert n_nodes <= max(2 * n_tri - 1, 1), f"{n_nodes} nodes for {n_tri} triangles"

    # Links: one tree rooted at 0, siblings adjacent, children after their parent.
    is_leaf = left < 0
    interior = np.flatnonzero(~is_leaf)
    leaves = np.flatnonzero(is_leaf)
    assert np.all(left[is_leaf] == -1) and np.all(right[is_leaf] == -1), "leaf links not -1"
    kids = left[interior].astype(np.int64)
    assert np.all(right[interior] == left[interior] + 1), "siblings not adjacent"
    assert np.all(kids > interior), "a child precedes its parent"
    assert np.all(kids + 1 < n_nodes), "child index out of range"
    parents = np.zeros(n_nodes, dtype=np.int64)
    np.add.at(parents, kids, 1)
    np.add.at(parents, kids + 1, 1)
    assert parents[0] == 0, "the root is somebody's child"
    orphans = np.flatnonzero(parents[1:] != 1) + 1
    assert orphans.size == 0, f"nodes with != 1 parent: {orphans[:10].tolist()}"
    assert leaves.size == interior.size + 1, "not a full binary tree"

    # Depth (children follow parents, so the level walk reaches every node exactly once).
    depth = node_depths(left)
    assert int(depth.max()) <= max_depth, f"depth {int(depth.max())} > {max_depth}"

    # Primitives: permutation, leaves tile prim_index, interior first = subtree start.
    assert np.array_equal(np.sort(prim_index), np.arange(n_tri, dtype=np.int32)), \
        "prim_index is not a permutation of the triangles"
    leaf_count = count[leaves].astype(np.int64)
    assert np.all(leaf_count >= 1), f"empty leaves: {leaves[leaf_count < 1][:10].tolist()}"
    too_big = leaves[leaf_count > options.max_leaf_size]
    assert too_big.size == 0, (f"leaves over max_leaf_size={options.max_leaf_size}: "
                               f"{too_big[:10].tolist()} sizes {count[too_big[:10]].tolist()}")
    assert np.all(count[interior] == 0), "interior node with count != 0"
    order = leaves[np.argsort(first[leaves], kind="stable")]
    starts = first[order].astype(np.int64)
    ends = starts + count[order]
    assert starts[0] == 0 and ends[-1] == n_tri, "leaf ranges do not cover prim_index"
    assert np.array_equal(starts[1:], ends[:-1]), "leaf ranges overlap or leave gaps"
    size = _slot_sizes(left, count, depth)
    assert size[0] == n_tri, f"root holds {size[0]} of {n_tri} primitives"
    assert np.array_equal(first[interior], first[kids]), "interior first != left child's first"
    assert np.array_equal(first[kids + 1], first[kids] + size[kids]), \
        "right child does not start where the left subtree ends"

    # Boxes, exact float32.
    assert np.all(np.isfinite(node_min)) and np.all(np.isfinite(node_max)), "non-finite box"
    assert np.all(node_min <= node_max), "inverted box"
    for kid in (kids, kids + 1):
        assert np.all(node_min[kid] >= node_min[interior]), "child box below its parent's"
        assert np.all(node_max[kid] <= node_max[interior]), "child box above its parent's"
    union_min = np.minimum(node_min[kids], node_min[kids + 1])
    union_max = np.maximum(node_max[kids], node_max[kids + 1])
    bad = interior[np.any((union_min != node_min[interior])
                          | (union_max != node_max[interior]), axis=1)]
    assert bad.size == 0, f"interior box != union of children at nodes {bad[:10].tolist()}"
    slot_leaf = np.repeat(order, count[order])  # leaf of every prim_index slot
    tri_sorted = tri[prim_index]  # (T, 3, 3) in slot order
    vmin, vmax = tri_sorted.min(axis=1), tri_sorted.max(axis=1)
    outside = np.any((vmin < node_min[slot_leaf]) | (vmax > node_max[slot_leaf]), axis=1)
    assert not outside.any(), (f"triangle {prim_index[np.flatnonzero(outside)[:5]].tolist()} "
                               f"outside leaves {slot_leaf[np.flatnonzero(outside)[:5]].tolist()}")
    if tight:
        leaf_min = np.minimum.reduceat(vmin, starts, axis=0)
        leaf_max = np.maximum.reduceat(vmax, starts, axis=0)
        loose = order[np.any((leaf_min != node_min[order]) | (leaf_max != node_max[order]),
                             axis=1)]
        assert loose.size == 0, f"leaf box != union of its triangles at {loose[:10].tolist()}"
    assert np.array_equal(node_min[0], tri.min(axis=(0, 1))), "root min != mesh min"
    assert np.array_equal(node_max[0], tri.max(axis=(0, 1))), "root max != mesh max"

    # Statistics.
    if stats is not None:
        _finite_numbers(stats, "")
        host = tree_statistics(BuildResult(**arrays), options)
        for key in RECOMPUTED_KEYS:
            if key in stats:
                assert stats[key] == host[key], f"stats[{key!r}] = {stats[key]} != {host[key]}"
    return {**arrays, "depth": depth}
