"""The optimiser's host steps (``optimize.py``, ``pointer_tree.py``) against plain numpy
references written the direct way: the fast versions (whole-row copies, in-place loops, the
layout read off the uncollapsed tree, two threads) must give the same bytes."""

from __future__ import annotations

import numpy as np
import pytest
from clbvh.service.engine import build, optimize, pointer_tree
from clbvh.service.engine.geometry import half_area32
from clbvh.service.engine.optimize_twin import numpy_pass
from clbvh.service.engine.options import BuildOptions
from clbvh.service.engine.result import BuildResult
from conftest import random_soup, sphere_triangles
from invariants import assert_same_arrays

pytest.importorskip("pyopencl")

F32 = np.float32


# ------------------------------------------------------------------ the plain references
def plain_prim_boxes(tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo = np.zeros((tri.shape[0], 4), dtype=np.float32)
    hi = np.zeros_like(lo)
    lo[:, :3] = np.minimum(np.minimum(tri[:, 0], tri[:, 1]), tri[:, 2])
    hi[:, :3] = np.maximum(np.maximum(tri[:, 0], tri[:, 1]), tri[:, 2])
    return lo, hi


def plain_levels(left: np.ndarray, right: np.ndarray) -> list[np.ndarray]:
    levels, frontier = [], np.zeros(1, dtype=np.int64)
    while True:
        interior = frontier[left[frontier] >= 0]
        if interior.size == 0:
            return levels
        levels.append(interior)
        frontier = np.stack([left[interior], right[interior]], axis=1).reshape(-1)


def plain_split_leaves(result: BuildResult, prim_lo: np.ndarray,
                       prim_hi: np.ndarray) -> tuple[np.ndarray, ...]:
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
    free, rounds = n_old, []
    while slot.size:
        single = count == 1
        ones = result.prim_index[first[single]]
        prim[slot[single]] = ones
        lo[slot[single]], hi[slot[single]] = prim_lo[ones], prim_hi[ones]
        slot, first, count = slot[~single], first[~single], count[~single]
        kids = free + 2 * np.arange(slot.size)
        free += 2 * slot.size
        left[slot], right[slot] = kids, kids + 1
        rounds.append(slot)
        half = (count + 1) // 2
        slot = np.stack([kids, kids + 1], axis=1).reshape(-1)
        first = np.stack([first, first + half], axis=1).reshape(-1)
        count = np.stack([half, count - half], axis=1).reshape(-1)
    for level in reversed(rounds):
        lo[level] = np.minimum(lo[left[level]], lo[right[level]])
        hi[level] = np.maximum(hi[left[level]], hi[right[level]])
    return lo, hi, left, right, prim


def plain_subtree_costs(lo: np.ndarray, hi: np.ndarray, left: np.ndarray, right: np.ndarray,
                        prim: np.ndarray, options: BuildOptions,
                        scale: np.float32) -> tuple[np.ndarray, np.ndarray]:
    count = (prim >= 0).astype(np.int32)
    area = half_area32(lo[:, :3], hi[:, :3], scale)
    cost = np.where(prim >= 0, F32(options.c_isect) * area, F32(0)).astype(F32)
    for level in reversed(plain_levels(left, right)):
        count[level] = count[left[level]] + count[right[level]]
        cost[level] = optimize.node_cost(count[level], area[level],
                                         cost[left[level]] + cost[right[level]], options)[0]
    return count, cost


def plain_treelet_roots(left: np.ndarray, right: np.ndarray, levels: list[np.ndarray],
                        count: np.ndarray, treelet_leaves: int) -> list[np.ndarray]:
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


def plain_collapse_and_lay_out(lo: np.ndarray, hi: np.ndarray, left: np.ndarray,
                               right: np.ndarray, prim: np.ndarray, size: np.ndarray,
                               collapse: np.ndarray) -> BuildResult:
    """Collapse, then lay out breadth first with each subtree's primitive slots found
    bottom-up and top-down over the collapsed tree and the leaves' primitives moved there."""
    first = np.zeros(left.shape[0], dtype=np.int64)
    for level in plain_levels(left, right):
        first[left[level]] = first[level]
        first[right[level]] = first[level] + size[left[level]]
    order_prims = np.empty(int(size[0]), dtype=np.int32)
    order_prims[first[prim >= 0]] = prim[prim >= 0]
    cut_left = np.where(collapse, -1, left)
    cut_right = np.where(collapse, -1, right)
    parts = [np.zeros(1, dtype=np.int64)]
    for level in plain_levels(cut_left, cut_right):
        parts.append(np.stack([cut_left[level], cut_right[level]], axis=1).reshape(-1))
    order = np.concatenate(parts)
    n = order.shape[0]
    new_of_old = np.empty(left.shape[0], dtype=np.int64)
    new_of_old[order] = np.arange(n)
    interior = cut_left[order] >= 0
    new_left = np.full(n, -1, dtype=np.int32)
    new_left[interior] = new_of_old[cut_left[order][interior]]
    new_count = np.where(interior, 0, size[order]).astype(np.int32)
    sizes = new_count.astype(np.int64)
    for nodes in reversed(np.split(np.arange(n), np.cumsum([p.size for p in parts])[:-1])):
        nodes = nodes[interior[nodes]]
        sizes[nodes] = sizes[new_left[nodes]] + sizes[new_left[nodes] + 1]
    new_first = np.zeros(n, dtype=np.int64)
    for nodes in np.split(np.arange(n), np.cumsum([p.size for p in parts])[:-1]):
        nodes = nodes[interior[nodes]]
        new_first[new_left[nodes]] = new_first[nodes]
        new_first[new_left[nodes] + 1] = new_first[nodes] + sizes[new_left[nodes]]
    leaves = np.flatnonzero(~interior)
    leaves = leaves[np.argsort(new_first[leaves], kind="stable")]
    moved = np.repeat(first[order[leaves]] - new_first[leaves], new_count[leaves])
    return BuildResult(
        node_min=np.ascontiguousarray(lo[order, :3]), node_max=np.ascontiguousarray(hi[order, :3]),
        left=new_left, right=np.where(interior, new_left + 1, -1).astype(np.int32),
        first=new_first.astype(np.int32), count=new_count,
        prim_index=order_prims[np.arange(order_prims.shape[0]) + moved],
        depth=np.repeat(np.arange(len(parts), dtype=np.int32), [p.size for p in parts]))


# ------------------------------------------------------------------------------ the tests
def _signed_zeros(triangles: np.ndarray) -> np.ndarray:
    """``triangles`` with some coordinates -0.0 and +0.0, whose min/max must stay put."""
    tri = triangles.copy()
    tri[::7, 0, 0], tri[::7, 1, 0], tri[::11, 2, 1] = -0.0, 0.0, -0.0
    return tri


SCENES = {"sphere": _signed_zeros(sphere_triangles(3)), "soup": random_soup(3000, seed=5)}
OPTIONS = [BuildOptions(method="sweep", optimize=3, c_trav=1.0),
           BuildOptions(optimize=2, max_leaf_size=3)]


def _same(a: np.ndarray, b: np.ndarray) -> None:
    assert a.dtype == b.dtype and a.shape == b.shape
    assert a.tobytes() == b.tobytes()


@pytest.mark.parametrize("scene", sorted(SCENES))
def test_prim_boxes_and_areas_are_the_plain_ones(scene: str) -> None:
    tri = SCENES[scene]
    for fast, plain in zip(optimize.prim_boxes(tri), plain_prim_boxes(tri), strict=True):
        _same(fast, plain)
    lo, hi = plain_prim_boxes(tri)
    scale = F32(2.0 ** 3)
    # float4 rows give the (..., 3) boxes' bits, which are the kernel's formula's
    d = np.maximum((hi[:, :3] - lo[:, :3]) * scale, F32(0))
    plain = d[:, 0] * d[:, 1] + d[:, 1] * d[:, 2] + d[:, 2] * d[:, 0]
    _same(half_area32(lo, hi, scale), plain)
    _same(half_area32(lo[:, :3], hi[:, :3], scale), plain)
    assert optimize.prim_boxes(tri[:0])[0].shape == (0, 4)


@pytest.mark.parametrize("scene", sorted(SCENES))
@pytest.mark.parametrize("options", OPTIONS, ids=["sweep-3", "binned-2-leaf3"])
def test_host_steps_are_the_plain_ones(scene: str, options: BuildOptions,
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """Every step on the greedy tree, and the final collapse and layout of the optimised
    tree and of random collapses of it."""
    tri = SCENES[scene]
    greedy = build(tri, options.replace(optimize=0), statistics=False)
    scale = optimize.tree_scale(greedy)
    boxes = plain_prim_boxes(tri)
    split = pointer_tree.split_leaves(greedy, *boxes)
    for fast, plain in zip(split, plain_split_leaves(greedy, *boxes), strict=True):
        _same(fast, plain)
    lo, hi, left, right, prim = split
    levels = pointer_tree.interior_levels(left, right)
    for fast, plain in zip(levels, plain_levels(left, right), strict=True):
        np.testing.assert_array_equal(fast, plain)
    count, cost = optimize.subtree_costs(lo, hi, left, right, prim, options, scale, levels)
    for fast, plain in zip((count, cost), plain_subtree_costs(lo, hi, left, right, prim,
                                                              options, scale), strict=True):
        _same(fast, plain)
    for fast, plain in zip(pointer_tree.treelet_roots(left, right, levels, count, 7),
                           plain_treelet_roots(left, right, levels, count, 7), strict=True):
        _same(fast, plain)

    final: list[tuple[np.ndarray, ...]] = []
    real = pointer_tree.collapse_and_lay_out

    def keep(*args: np.ndarray) -> BuildResult:
        final.append(args)
        return real(*args)

    monkeypatch.setattr(optimize, "collapse_and_lay_out", keep)
    optimize.optimize_tree(greedy, tri, options, numpy_pass(scale, options))
    lo, hi, left, right, prim, size, collapse, levels = final[0][:8]
    rng = np.random.default_rng(3)
    for cut in (collapse, rng.random(left.shape[0]) < 0.3, np.ones_like(collapse),
                np.zeros_like(collapse)):
        assert_same_arrays(real(lo, hi, left, right, prim, size, cut, levels),
                           plain_collapse_and_lay_out(lo, hi, left, right, prim, size, cut))
        np.testing.assert_array_equal(
            real(lo, hi, left, right, prim, size, cut, levels).depth,
            plain_collapse_and_lay_out(lo, hi, left, right, prim, size, cut).depth)


def test_a_pass_past_max_depth_leaves_the_passes_before_it(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """With the depth bound set just under what a pass reaches, the optimiser ends with the
    tree of the passes before that one (run again), as if told to stop there."""
    tri = sphere_triangles(2)  # its second pass deepens the tree by one
    options = BuildOptions(optimize=6, max_leaf_size=2)
    greedy = build(tri, options.replace(optimize=0), statistics=False)
    scale = optimize.tree_scale(greedy)
    plain = numpy_pass(scale, options)
    depths: list[int] = []

    def measuring(roots: list[np.ndarray], *tree: np.ndarray) -> int:
        changed = plain(roots, *tree)
        depths.append(len(plain_levels(tree[2], tree[3])))
        return changed

    optimize.optimize_tree(greedy, tri, options, measuring)
    deeper = [k for k in range(1, len(depths)) if depths[k] > max(depths[:k])]
    assert deeper, depths  # some pass deepens the tree past all the passes before it
    k = deeper[0]
    monkeypatch.setattr(optimize, "MAX_DEPTH", max(depths[:k]))
    capped, stats = optimize.optimize_tree(greedy, tri, options, plain)
    assert stats["optimize_passes"] == k
    reference, expected = optimize.optimize_tree(greedy, tri, options.replace(optimize=k),
                                                 plain)
    assert stats == expected
    assert_same_arrays(capped, reference)


@pytest.mark.parametrize("scene", sorted(SCENES))
@pytest.mark.parametrize("options", OPTIONS, ids=["sweep-3", "binned-2-leaf3"])
def test_device_steps_are_the_twins(scene: str, options: BuildOptions) -> None:
    """optimize.cl greedy_boxes/split_greedy_leaves, leaf_costs/interior_costs, leaf_choices,
    pass_slots_down/place_primitives and gather_layout against ``split_leaves``,
    ``subtree_costs``, ``collapsed``, ``primitive_slots`` and ``gather_layout``, on the split
    greedy tree and on it after a restructuring pass."""
    from clbvh.service.engine.device import default_device

    tri = SCENES[scene]
    greedy = build(tri, options.replace(optimize=0), statistics=False)
    scale = optimize.tree_scale(greedy)
    steps = optimize.DeviceSteps(default_device(), scale, options)
    split = pointer_tree.split_leaves(greedy, *optimize.prim_boxes(tri))
    for fast, twin in zip(steps.split_leaves(greedy, tri), split, strict=True):
        _same(fast, twin)
    lo, hi, left, right, prim = split
    plain = numpy_pass(scale, options)
    for restructured in (False, True):
        levels = pointer_tree.interior_levels(left, right)
        count, cost = optimize.subtree_costs(lo, hi, left, right, prim, options, scale, levels)
        on_device = steps.subtree_costs(lo, hi, left, right, prim, options, scale, levels)
        for fast, twin in zip(on_device, (count, cost), strict=True):
            _same(fast, twin)
        twin_leaves = optimize.collapsed(lo, hi, left, right, count, cost, options, scale)
        assert 0 < np.count_nonzero(twin_leaves & (left >= 0)) < np.count_nonzero(left >= 0)
        _same(steps.collapsed(lo, hi, left, right, count, cost, options, scale), twin_leaves)
        for fast, twin in zip(steps.primitive_slots(left, right, prim, count, levels),
                              pointer_tree.primitive_slots(left, right, prim, count, levels),
                              strict=True):
            _same(fast, twin)
        args = (lo, hi, left, right, prim, count, twin_leaves, levels)
        laid_out = pointer_tree.collapse_and_lay_out(*args, steps.primitive_slots,
                                                     steps.gather_layout)
        assert_same_arrays(laid_out, pointer_tree.collapse_and_lay_out(*args))
        if not restructured:
            roots = pointer_tree.treelet_roots(left, right, levels, count, 7)
            assert plain(roots, lo, hi, left, right, count, cost) > 0


@pytest.mark.parametrize("leaf_size", [1, 2, 13, 255])
def test_device_split_of_large_and_small_leaves_is_the_twin(leaf_size: int) -> None:
    """Greedy leaves of up to 255 primitives (the most ``max_leaf_size`` allows) split on
    the device slot for slot as ``split_leaves`` splits them."""
    from clbvh.service.engine.device import default_device

    tri = SCENES["sphere"]
    options = BuildOptions(max_leaf_size=leaf_size, c_trav=100.0)  # dear steps: big leaves
    greedy = build(tri, options, statistics=False)
    assert int(greedy.count.max()) >= min(leaf_size, 150)
    steps = optimize.DeviceSteps(default_device(), optimize.tree_scale(greedy), options)
    twin = pointer_tree.split_leaves(greedy, *optimize.prim_boxes(tri))
    for fast, plain in zip(steps.split_leaves(greedy, tri), twin, strict=True):
        _same(fast, plain)


def test_device_steps_through_copies_give_the_same_tree(monkeypatch: pytest.MonkeyPatch) -> None:
    """A device that does not compute on the host's memory gets the arrays uploaded and
    downloaded by every step (``DeviceSteps.in_place`` False): the same optimised tree."""
    from clbvh.service.engine.device import default_device

    tri = SCENES["soup"]
    options = BuildOptions(method="sweep", optimize="auto", c_trav=1.0)
    greedy = build(tri, options.replace(optimize=0), statistics=False)
    in_place = optimize.optimize_on_device(greedy, tri, options, default_device())
    real = optimize.DeviceSteps.__init__

    def copying(self: optimize.DeviceSteps, *args: object) -> None:
        real(self, *args)
        self.in_place = False

    monkeypatch.setattr(optimize.DeviceSteps, "__init__", copying)
    copied = optimize.optimize_on_device(greedy, tri, options, default_device())
    assert copied.stats["optimize_treelets"] == in_place.stats["optimize_treelets"]
    assert_same_arrays(copied, in_place)
