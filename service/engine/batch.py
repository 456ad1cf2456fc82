"""Several small builds as one device build: a batch.

Why: a build of a 1k-triangle mesh is some 25 launches and a few blocking reads in which the
device has almost nothing to do, so the host's launch overhead is the build time. Builds
waiting for the same device with the same options (``scheduler.py`` collects them) run as one
*forest* with a root per mesh (``builder.Forest``, the machinery of shared builds), and the
forest is split back into its trees.

Every tree is byte for byte the tree its own build gives, statistics included:

* **Decisions.** A forest has one power-of-two area scale. A batch only holds meshes whose own
  scale is that one (``area_scale_of``; ``engine.build_batch`` groups by it), so every tree's
  float32 areas are the values its own build computes.
* **Node order.** A forest numbers each level's nodes in order of their parents, so one tree's
  level nodes keep their own level order, and its small subtrees follow in its own plan order:
  its nodes in forest order *are* its own build's order (the property ``multidevice.py``'s
  stitch relies on too). Splitting is a stable gather and a renumbering.
* **Device sums.** ``tree_node_sums``/``tree_fold_sums`` sum each tree in its own order,
  chunked as ``node_sums``/``fold_sums`` chunk a single build, so the float32 sums are the
  same bits.
* **Per-tree counts.** ``levels`` (the tree's deepest level node + 1) and ``small_subtrees``
  (its deferred nodes) are what its own level loop would count. Only the timings and the
  peak bytes differ: ``build_seconds``, ``phase_seconds`` and ``peak_device_bytes``/
  ``peak_host_bytes`` are the batch's, and ``phase_seconds["batched_trees"]`` says how many
  trees shared them.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pyopencl as cl

from .builder import (
    CHUNK,
    DeviceBuild,
    Forest,
    forest_trees,
    level_method,
)
from .device import Device
from .errors import DeviceError
from .geometry import area_scale, half_area32
from .options import BuildOptions
from .programs import rounded_count
from .result import BuildResult

_F32 = np.float32
_I32 = np.int32


def root_box(triangles: np.ndarray) -> np.ndarray:
    """The mesh's box as a (2, 3) float32 array (min, max; exact, so the device's root box
    is the same)."""
    # One contiguous row per axis: numpy's reductions over a 3-wide axis are 25x slower.
    coords = np.ascontiguousarray(triangles.reshape(-1, 3).T)
    return np.stack([coords.min(axis=1), coords.max(axis=1)])


def area_scale_of(box: np.ndarray) -> float:
    """The power-of-two area scale the own build of a mesh of root ``box`` uses."""
    return float(_F32(area_scale(box[0], box[1])))


def build_batch_on_device(meshes: list[np.ndarray], options: BuildOptions, device: Device,
                          cancel: threading.Event | None = None,
                          boxes: list[np.ndarray] | None = None) -> list[BuildResult]:
    """The trees of ``meshes`` (validated (T,3,3) float32 arrays of one area scale), built
    as one forest on ``device``; statistics as ``DeviceBuild.finish`` gives them (the host's
    float64 statistics are the engine's to add). ``boxes``: their ``root_box``es, if known."""
    t_start = time.perf_counter()
    boxes = boxes if boxes is not None else [root_box(mesh) for mesh in meshes]
    scales = {area_scale_of(box) for box in boxes}
    if len(scales) != 1:
        raise ValueError(f"a batch needs meshes of one area scale, got {sorted(scales)}")
    scale = _F32(scales.pop())
    counts = np.array([mesh.shape[0] for mesh in meshes], dtype=np.int64)
    offsets = np.cumsum(counts) - counts
    roots = np.stack([offsets, counts], axis=1).astype(_I32)
    root_areas = [float(half_area32(box[0][:3], box[1][:3], _F32(scale))) for box in boxes]
    triangles = np.concatenate(meshes)
    forest = Forest(order=np.arange(triangles.shape[0], dtype=_I32), roots=roots,
                    scale=float(scale), root_area=root_areas[0])
    try:
        with DeviceBuild(triangles, options, device, forest) as build:
            build.run_levels(level_method(build, triangles), cancel)
            whole = build.finish(sums=False)
            t_split = time.perf_counter()
            trees = _split(whole, build, offsets, counts)
            sums = _tree_sums(build, trees.order, trees.bounds, root_areas)
    except cl.Error as exc:
        raise DeviceError(f"OpenCL error during a batched build: {exc}",
                          device=device.name) from exc
    t_end = time.perf_counter()
    phases = {**whole.stats["phase_seconds"], "batch_split": t_end - t_split,
              "batched_trees": len(meshes)}
    results = []
    for k, result in enumerate(trees.results):
        area = root_areas[k] or 1.0  # unit areas: the root counts 1
        result.stats = {
            "build_seconds": t_end - t_start,
            "phase_seconds": phases,
            "levels": int(trees.levels[k]),
            "small_subtrees": int(trees.small[k]),
            "device": device.name,
            "peak_device_bytes": whole.stats["peak_device_bytes"],  # the batch's, like timings
            "peak_host_bytes": whole.stats["peak_host_bytes"],
            "device_sums": {"interior_area_sum": float(sums[k, 0]) / area,
                            "leaf_area_count_sum": float(sums[k, 1]) / area},
        }
        results.append(result)
    return results


class _Trees:
    """A forest split into its trees (``results``), with what the split found out:
    ``order`` (forest node ids, tree after tree, each in its own order), ``bounds`` (tree
    k's nodes are ``order[bounds[k]:bounds[k + 1]]``), ``levels`` and ``small`` per tree."""

    def __init__(self, results: list[BuildResult], order: np.ndarray, bounds: np.ndarray,
                 levels: np.ndarray, small: np.ndarray) -> None:
        self.results, self.order, self.bounds = results, order, bounds
        self.levels, self.small = levels, small


def _split(whole: BuildResult, build: DeviceBuild, offsets: np.ndarray,
           counts: np.ndarray) -> _Trees:
    """Each tree's nodes in forest order, renumbered from its root (0) on, with positions
    and triangle indices made relative to its mesh."""
    n_trees = offsets.shape[0]
    tree, depth = forest_trees(whole.left, n_trees)
    order = np.argsort(tree, kind="stable")  # stable: forest order within each tree
    tree_sorted = tree[order]
    bounds = np.searchsorted(tree_sorted, np.arange(n_trees + 1))
    local = np.empty(order.shape[0], dtype=np.int64)
    local[order] = np.arange(order.shape[0]) - bounds[tree_sorted]  # forest id -> tree id

    kids = whole.left[order]
    left = np.where(kids >= 0, local[np.maximum(kids, 0)], -1).astype(np.int32)
    first = (whole.first[order] - offsets[tree_sorted]).astype(np.int32)
    count = whole.count[order]
    node_min, node_max = whole.node_min[order], whole.node_max[order]
    right = np.where(left >= 0, left + 1, -1).astype(np.int32)
    # Depths below each tree's root, from the walk above: the statistics need not walk again.
    tree_depth = depth[order].astype(np.int32)

    # What each tree's own level loop would count: levels it planned, nodes it deferred.
    level_depth = np.where(np.arange(tree.shape[0]) < build.n_level_nodes, depth, -1)
    levels = np.full(n_trees, -1, dtype=np.int64)
    np.maximum.at(levels, tree, level_depth)
    small = np.bincount(tree[build.deferred], minlength=n_trees)

    results = []
    for k in range(n_trees):
        nodes = slice(int(bounds[k]), int(bounds[k + 1]))
        begin, n = int(offsets[k]), int(counts[k])
        results.append(BuildResult(
            node_min=node_min[nodes], node_max=node_max[nodes], left=left[nodes],
            right=right[nodes], first=first[nodes], count=count[nodes],
            prim_index=(whole.prim_index[begin:begin + n] - begin).astype(np.int32),
            depth=tree_depth[nodes]))
    return _Trees(results, order, bounds, levels + 1, small)


def _tree_sums(build: DeviceBuild, order: np.ndarray, bounds: np.ndarray,
               root_areas: list[float]) -> np.ndarray:
    """Every tree's float32 cost sums on the device, over the forest's resident nodes:
    (n_trees, 2) = (interior half areas, leaf half area × count), scaled, not normalised."""
    n_trees = bounds.shape[0] - 1
    sizes = np.diff(bounds)
    chunks = (sizes + CHUNK - 1) // CHUNK
    tree_items = np.concatenate([[0], np.cumsum(chunks)]).astype(_I32)
    n_items = int(tree_items[-1])
    item_tree = np.repeat(np.arange(n_trees), chunks).astype(_I32)
    item_begin = (bounds[item_tree] + CHUNK * (np.arange(n_items) - tree_items[item_tree])
                  ).astype(_I32)
    unit = np.array([area == 0 for area in root_areas], dtype=_I32)
    up = build.upload
    nodes = build.outputs.buffers  # the forest's downloaded nodes (still resident)
    partial = build.buffer(8 * rounded_count(n_items))
    totals_buffer = build.buffer(8 * rounded_count(n_trees))
    tree_begin = up(bounds.astype(_I32))
    build.kern.tree_node_sums(build.queue, n_items, n_items=n_items, area_scale=build.scale,
                              item_tree=up(item_tree), item_begin=up(item_begin),
                              tree_begin=tree_begin, tree_unit_areas=up(unit),
                              node_order=up(order.astype(_I32)),
                              node_min=nodes["out_min"], node_max=nodes["out_max"],
                              node_left=nodes["out_left"], node_count=nodes["out_count"],
                              partial=partial)
    build.kern.tree_fold_sums(build.queue, n_trees, n_trees=n_trees, tree_items=up(tree_items),
                              partial=partial, totals=totals_buffer)
    totals = np.empty((n_trees, 2), dtype=_F32)
    cl.enqueue_copy(build.queue, totals, totals_buffer, is_blocking=True)
    return totals
