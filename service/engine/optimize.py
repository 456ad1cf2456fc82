"""The optimiser after the greedy build: treelet restructuring on the device.

Karras and Aila 2013: every interior node is the root of a treelet of up to 7 leaves, whose
internal topology is re-solved optimally by dynamic programming over subsets
(``kernels/optimize.cl``, one work-item per root). A pass takes the depths deepest first, one
launch each: the roots of one depth have disjoint subtrees, so there is nothing to resolve
between work-items, and the tree is the same on every run, device and device count. Passes
repeat ``options.optimize`` times, or with ``"auto"`` until one gains under
``AUTO_MIN_GAIN`` of the cost (at most ``MAX_OPTIMIZE_PASSES``). The leaves keep their
primitives and boxes, so the optimised tree is tight wherever the input was; the host lays
it out again (``pointer_tree.lay_out``).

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
from .geometry import area_scale, half_area, half_area32
from .options import MAX_DEPTH, MAX_OPTIMIZE_PASSES, BuildOptions
from .pointer_tree import interior_levels, lay_out, treelet_roots
from .result import BuildResult

#: ``optimize="auto"`` stops after a pass that lowers the SAH cost by less than this share.
AUTO_MIN_GAIN = 1e-3

#: One pass over the pointer tree, in place: the treelet roots of each depth, deepest first
#: -> treelets rewritten.
PassRunner = Callable[[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray, np.ndarray], int]


def tree_scale(result: BuildResult) -> np.float32:
    """The build's power-of-two area scale (``geometry.area_scale`` of the root box) as
    float32."""
    return np.float32(area_scale(result.node_min[0].astype(np.float64),
                                 result.node_max[0].astype(np.float64)))


def _interior_area(lo: np.ndarray, hi: np.ndarray, left: np.ndarray, scale: float) -> float:
    interior = left >= 0
    return float(np.sum(half_area(lo[interior, :3], hi[interior, :3], scale)))


def optimize_tree(result: BuildResult, options: BuildOptions, run_pass: PassRunner,
                  cancel: threading.Event | None = None) -> tuple[BuildResult, dict[str, object]]:
    """Run the passes the options ask for with ``run_pass``; the laid-out tree and the
    optimiser's statistics (passes run, treelets rewritten per pass)."""
    from .builder import BuildCancelled

    passes = MAX_OPTIMIZE_PASSES if options.optimize == "auto" else int(options.optimize)
    pad = np.zeros((result.node_count, 1), dtype=np.float32)
    lo = np.hstack([result.node_min, pad])
    hi = np.hstack([result.node_max, pad])
    left = result.left.astype(np.int32, copy=True)
    right = result.right.astype(np.int32, copy=True)
    scale = float(tree_scale(result))
    is_leaf = left < 0
    leaf_term = options.c_isect * float(np.sum(
        half_area(lo[is_leaf, :3], hi[is_leaf, :3], scale) * result.count[is_leaf]))
    cost = options.c_trav * _interior_area(lo, hi, left, scale) + leaf_term
    rewritten: list[int] = []
    levels = interior_levels(left, right)
    while len(rewritten) < passes and cost > 0.0:
        if cancel is not None and cancel.is_set():
            raise BuildCancelled()
        saved = (lo.copy(), hi.copy(), left.copy(), right.copy())
        changed = run_pass(treelet_roots(left, right, levels), lo, hi, left, right)
        new_levels = interior_levels(left, right)
        if len(new_levels) > MAX_DEPTH:  # deeper than the ray stack: undo, stop
            lo, hi, left, right = saved
            break
        levels = new_levels
        rewritten.append(changed)
        new_cost = options.c_trav * _interior_area(lo, hi, left, scale) + leaf_term
        gain = (cost - new_cost) / cost
        cost = new_cost
        if changed == 0 or (options.optimize == "auto" and gain < AUTO_MIN_GAIN):
            break
    tree = lay_out(lo, hi, left, right, result.first, result.count, result.prim_index)
    return tree, {"optimize_passes": len(rewritten), "optimize_treelets": rewritten}


def device_pass(device: Device, scale: np.float32) -> PassRunner:
    """The optimiser's pass on ``device``: the tree uploaded once, one launch per depth."""
    from .builder import compile_options
    from .programs import kernels_of

    kernels = kernels_of(device, "optimize.cl", compile_options(2))  # common.h needs a BINS

    def run(roots: list[np.ndarray], lo: np.ndarray, hi: np.ndarray, left: np.ndarray,
            right: np.ndarray) -> int:
        all_roots = np.concatenate(roots) if roots else np.zeros(0, np.int32)
        if all_roots.size == 0:
            return 0
        mf, ctx, queue = cl.mem_flags, device.context, device.queue
        buffers = [cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=array)
                   for array in (lo, hi, left, right)]
        root_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=all_roots)
        changed = np.zeros(all_roots.size, dtype=np.int32)
        changed_buf = cl.Buffer(ctx, mf.WRITE_ONLY, changed.nbytes)
        try:
            offset = 0
            for level in roots:
                if level.size:
                    kernels.restructure_treelets(
                        queue, level.size, n_roots=level.size, root_offset=offset,
                        scale=scale, roots=root_buf, lo=buffers[0], hi=buffers[1],
                        left=buffers[2], right=buffers[3], changed=changed_buf)
                offset += level.size
            for host, buffer in zip((lo, hi, left, right), buffers, strict=True):
                cl.enqueue_copy(queue, host, buffer)
            cl.enqueue_copy(queue, changed, changed_buf)
            queue.finish()
        except cl.Error as exc:
            raise DeviceError(f"optimize kernel failed: {exc}", device=device.name) from exc
        return int(changed.sum())

    return run


def optimize_on_device(result: BuildResult, options: BuildOptions, device: Device,
                       cancel: threading.Event | None = None) -> BuildResult:
    """The greedy tree ``result`` optimised on ``device``, with the build's statistics, the
    optimiser's, the SAH cost before it and the device's float32 cost sums of the new tree."""
    from .builder import device_cost_sums
    from .stats import cost_statistics

    start = time.perf_counter()
    scale = tree_scale(result)
    tree, extra = optimize_tree(result, options, device_pass(device, scale), cancel)
    root_area = float(half_area32(tree.node_min[0], tree.node_max[0], scale))
    stats = {key: value for key, value in result.stats.items() if key != "device_sums"}
    stats["device_sums"] = device_cost_sums(tree, device, options, float(scale), root_area)
    stats.update(extra)
    stats["optimize_seconds"] = time.perf_counter() - start
    stats["sah_cost_before_optimize"] = cost_statistics(result, options)["sah_cost"]
    tree.stats = stats
    return tree
