"""The optimiser after the greedy build: treelet restructuring on the device.

Karras and Aila 2013, in their own setting: the greedy tree's leaves are split into leaves of
one primitive (``pointer_tree.split_leaves``), every node carries its primitive count and
optimal cost (a subtree of at most ``max_leaf_size`` primitives may be one leaf), and every
interior node is the root of a treelet of up to 7 leaves, whose internal topology and
collapses are re-solved optimally by dynamic programming over subsets
(``kernels/optimize.cl``, one work-item per root). A pass takes the depths deepest first, one
launch each: the roots of one depth have disjoint subtrees, so there is nothing to resolve
between work-items, and the tree is the same on every run, device and device count. Passes
repeat ``options.optimize`` times, or with ``"auto"`` until one gains under
``AUTO_MIN_GAIN`` of the cost (at most ``MAX_OPTIMIZE_PASSES``). The host then collapses
every node that is cheaper as a leaf, so primitives regroup across the greedy leaves, and
lays the tree out again (``pointer_tree.collapse_and_lay_out``). Boxes are unions of the
primitives' float32 boxes, so the tree is exactly conservative.

Why treelets and not reinsertion: conflict-free by construction (reinsertion's parallel
moves need a lock-and-retry scheme whose winners depend on timing unless serialised), and the
per-root programme fits one work-item. A pass that would deepen the tree past ``MAX_DEPTH``
(the ray query's stack) is undone and ends the optimisation.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from .device import Device, cl
from .errors import DeviceError
from .geometry import area_scale, half_area32
from .options import MAX_DEPTH, MAX_OPTIMIZE_PASSES, BuildOptions
from .pointer_tree import (
    collapse_and_lay_out,
    dirty_roots,
    interior_levels,
    split_leaves,
    treelet_roots,
)
from .result import BuildResult

#: ``optimize="auto"`` stops after a pass that lowers the SAH cost by less than this share.
AUTO_MIN_GAIN = 2.5e-3

#: One pass over the pointer tree, in place: the treelet roots of each depth, deepest first,
#: and the tree (lo, hi, left, right, count, cost) -> treelets rewritten.
PassRunner = Callable[..., int]

F32 = np.float32
#: Most leaves of a treelet (optimize.cl): its programme takes ~3^n/2 steps.
TREELET_LEAVES = 7


def tree_scale(result: BuildResult) -> np.float32:
    """The build's power-of-two area scale (``geometry.area_scale`` of the root box) as
    float32."""
    return np.float32(area_scale(result.node_min[0].astype(np.float64),
                                 result.node_max[0].astype(np.float64)))


def node_cost(count: np.ndarray, area: np.ndarray, children: np.ndarray,
              options: BuildOptions) -> tuple[np.ndarray, np.ndarray]:
    """optimize.cl ``node_cost`` in float32: (cost, whether the node is best as a leaf)."""
    interior = F32(options.c_trav) * area + children
    with np.errstate(over="ignore"):
        leaf = np.where(count <= options.max_leaf_size,
                        (F32(options.c_isect) * area) * count.astype(F32), F32(np.inf))
    as_leaf = leaf <= interior
    return np.where(as_leaf, leaf, interior).astype(F32), as_leaf


def subtree_costs(lo: np.ndarray, hi: np.ndarray, left: np.ndarray, right: np.ndarray,
                  prim: np.ndarray, options: BuildOptions,
                  scale: np.float32) -> tuple[np.ndarray, np.ndarray]:
    """Bottom-up over a tree of one-primitive leaves: every node's primitive count and
    optimal cost (``node_cost``)."""
    count = (prim >= 0).astype(np.int32)
    area = half_area32(lo[:, :3], hi[:, :3], scale)
    cost = np.where(prim >= 0, F32(options.c_isect) * area, F32(0)).astype(F32)
    for level in reversed(interior_levels(left, right)):
        count[level] = count[left[level]] + count[right[level]]
        cost[level] = node_cost(count[level], area[level],
                                cost[left[level]] + cost[right[level]], options)[0]
    return count, cost


def prim_boxes(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every triangle's float32 box as float4 rows (w = 0)."""
    tri = np.asarray(triangles, dtype=np.float32)
    lo = np.zeros((tri.shape[0], 4), dtype=np.float32)
    hi = np.zeros_like(lo)
    np.minimum(np.minimum(tri[:, 0], tri[:, 1], out=lo[:, :3]), tri[:, 2], out=lo[:, :3])
    np.maximum(np.maximum(tri[:, 0], tri[:, 1], out=hi[:, :3]), tri[:, 2], out=hi[:, :3])
    return lo, hi


def optimize_tree(result: BuildResult, triangles: np.ndarray, options: BuildOptions,
                  run_pass: PassRunner,
                  cancel: threading.Event | None = None) -> tuple[BuildResult, dict[str, object]]:
    """Run the passes the options ask for with ``run_pass``; the collapsed, laid-out tree
    and the optimiser's statistics (passes run, treelets rewritten per pass)."""
    from .builder import BuildCancelled

    passes = MAX_OPTIMIZE_PASSES if options.optimize == "auto" else int(options.optimize)
    scale = tree_scale(result)
    lo, hi, left, right, prim = split_leaves(result, *prim_boxes(triangles))
    count, node_costs = subtree_costs(lo, hi, left, right, prim, options, scale)
    cost = float(node_costs[0])
    rewritten: list[int] = []
    levels = interior_levels(left, right)
    selected: np.ndarray | None = None  # every root on the first pass
    while len(rewritten) < passes and cost > 0.0:
        if cancel is not None and cancel.is_set():
            raise BuildCancelled()
        saved = (lo.copy(), hi.copy(), left.copy(), right.copy(), count.copy(),
                 node_costs.copy())
        roots = treelet_roots(left, right, levels, count, TREELET_LEAVES)
        if selected is not None:
            roots = [level[selected[level]] for level in roots]
        changed = run_pass(roots, lo, hi, left, right, count, node_costs)
        new_levels = interior_levels(left, right)
        if len(new_levels) > MAX_DEPTH:  # deeper than the ray stack: undo, stop
            lo, hi, left, right, count, node_costs = saved
            break
        levels = new_levels
        rewritten.append(changed)
        new_cost = float(node_costs[0])
        gain = (cost - new_cost) / cost
        cost = new_cost
        if changed == 0 or (options.optimize == "auto" and gain < AUTO_MIN_GAIN):
            break
        selected = dirty_roots(levels, left, right,
                               (left != saved[2]) | (right != saved[3]))
    leaves = collapsed(lo, hi, left, right, count, node_costs, options, scale)
    tree = collapse_and_lay_out(lo, hi, left, right, prim, count, leaves, levels)
    return tree, {"optimize_passes": len(rewritten), "optimize_treelets": rewritten}


def collapsed(lo: np.ndarray, hi: np.ndarray, left: np.ndarray, right: np.ndarray,
              count: np.ndarray, node_costs: np.ndarray, options: BuildOptions,
              scale: np.float32) -> np.ndarray:
    """Nodes that are cheaper as one leaf, by ``node_cost`` on the costs the passes keep
    (every node's is ``node_cost`` of its children's; tests check it against
    ``subtree_costs``)."""
    interior = np.flatnonzero(left >= 0)
    area = half_area32(np.take(lo, interior, axis=0)[:, :3],
                       np.take(hi, interior, axis=0)[:, :3], scale)
    children = node_costs[left[interior]] + node_costs[right[interior]]
    leaf = left < 0
    leaf[interior] = node_cost(count[interior], area, children, options)[1]
    return leaf


def device_pass(device: Device, scale: np.float32, options: BuildOptions) -> PassRunner:
    """The optimiser's pass on ``device``: the tree uploaded once, one launch per depth."""
    from .builder import compile_options
    from .programs import kernels_of

    kernels = kernels_of(device, "optimize.cl",  # common.h needs a BINS
                         f"{compile_options(2)} -DTREELET_LEAVES={TREELET_LEAVES}")

    def run(roots: list[np.ndarray], *tree: np.ndarray) -> int:
        all_roots = np.concatenate(roots) if roots else np.zeros(0, np.int32)
        if all_roots.size == 0:
            return 0
        mf, ctx, queue = cl.mem_flags, device.context, device.queue
        buffers = [cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=array)
                   for array in tree]
        root_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=all_roots)
        changed = np.zeros(all_roots.size, dtype=np.int32)
        changed_buf = cl.Buffer(ctx, mf.WRITE_ONLY, changed.nbytes)
        try:
            offset = 0
            for level in roots:
                if level.size:
                    kernels.restructure_treelets(
                        queue, level.size, n_roots=level.size, root_offset=offset,
                        scale=scale, c_trav=F32(options.c_trav), c_isect=F32(options.c_isect),
                        max_leaf=np.int32(options.max_leaf_size), roots=root_buf,
                        lo=buffers[0], hi=buffers[1], left=buffers[2], right=buffers[3],
                        count=buffers[4], cost_of=buffers[5], changed=changed_buf)
                offset += level.size
            for host, buffer in zip(tree, buffers, strict=True):
                cl.enqueue_copy(queue, host, buffer)
            cl.enqueue_copy(queue, changed, changed_buf)
            queue.finish()
        except cl.Error as exc:
            raise DeviceError(f"optimize kernel failed: {exc}", device=device.name) from exc
        return int(changed.sum())

    return run


def optimize_on_device(result: BuildResult, triangles: np.ndarray, options: BuildOptions,
                       device: Device, cancel: threading.Event | None = None) -> BuildResult:
    """The greedy tree ``result`` optimised on ``device``, with the build's statistics, the
    optimiser's, the SAH cost before it and the device's float32 cost sums of the new tree."""
    from .builder import device_cost_sums
    from .stats import cost_statistics

    start = time.perf_counter()
    scale = tree_scale(result)
    tree, extra = optimize_tree(result, triangles, options, device_pass(device, scale, options),
                                cancel)
    root_area = float(half_area32(tree.node_min[0], tree.node_max[0], scale))
    stats = {key: value for key, value in result.stats.items() if key != "device_sums"}
    stats["device_sums"] = device_cost_sums(tree, device, options, float(scale), root_area)
    stats.update(extra)
    stats["optimize_seconds"] = time.perf_counter() - start
    stats["sah_cost_before_optimize"] = cost_statistics(result, options)["sah_cost"]
    tree.stats = stats
    return tree
