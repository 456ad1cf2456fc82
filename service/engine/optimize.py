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
``AUTO_MIN_GAIN`` of the cost (at most ``MAX_OPTIMIZE_PASSES``). Every node that is cheaper
as a leaf is then collapsed, so primitives regroup across the greedy leaves, and the host
lays the tree out again (``pointer_tree.collapse_and_lay_out``). Boxes are unions of the
primitives' float32 boxes, so the tree is exactly conservative. The split of the greedy
leaves, the first counts and costs (bottom-up, one launch per depth), the final choice of
leaves, the layout's primitive slots and its gather of the nodes are device kernels too
(``DeviceSteps``), with ``pointer_tree.split_leaves`` of ``prim_boxes``, ``subtree_costs``,
``collapsed``, ``pointer_tree.primitive_slots`` and ``pointer_tree.gather_layout`` their
numpy twins.

Why treelets and not reinsertion: conflict-free by construction (reinsertion's parallel
moves need a lock-and-retry scheme whose winners depend on timing unless serialised), and the
per-root programme fits one work-item. A pass that would deepen the tree past ``MAX_DEPTH``
(the ray query's stack) ends the optimisation with the tree of the passes before it.

On a device that computes on the host's memory the device steps work on the host's arrays
in place (no copies in or out); the host steps run their independent halves (the low and
the high box corners, the primitive slots and the layout) on two threads.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from functools import cache, partial

import numpy as np

from .device import Device, cl
from .errors import DeviceError
from .geometry import area_scale, half_area32
from .options import MAX_DEPTH, MAX_OPTIMIZE_PASSES, BuildOptions
from .pointer_tree import (
    XYZ_ITEM,
    collapse_and_lay_out,
    collapsed_layout,
    dirty_roots,
    grown_links,
    interior_levels,
    rows,
    split_leaves,
    treelet_roots,
    xyz_rows,
)
from .result import BuildResult
from .threads import side_by_side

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
                  prim: np.ndarray, options: BuildOptions, scale: np.float32,
                  levels: list[np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Bottom-up over a tree of one-primitive leaves (``levels`` its ``interior_levels``):
    every node's primitive count and optimal cost (``node_cost``). The counts and the
    areas are found side by side, then the costs."""
    levels = interior_levels(left, right) if levels is None else levels
    leaf = prim >= 0

    def counts() -> np.ndarray:
        count = leaf.astype(np.int32)
        for level in reversed(levels):
            count[level] = count[left[level]] + count[right[level]]
        return count

    count, area = side_by_side(counts, lambda: half_area32(lo, hi, scale))
    cost = np.where(leaf, F32(options.c_isect) * area, F32(0)).astype(F32)
    for level in reversed(levels):
        cost[level] = node_cost(count[level], area[level],
                                cost[left[level]] + cost[right[level]], options)[0]
    return count, cost


def prim_boxes(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every triangle's float32 box as float4 rows (w = 0): min(min(v0, v1), v2), and max
    alike, on each corner's coordinates copied out as one contiguous run (the low and the
    high corners side by side)."""
    tri = np.ascontiguousarray(triangles, dtype=np.float32)
    n = tri.shape[0]
    if n == 0:
        return np.zeros((0, 4), dtype=np.float32), np.zeros((0, 4), dtype=np.float32)
    v0, v1, v2 = (np.ndarray((n,), dtype=XYZ_ITEM, buffer=tri, offset=12 * k, strides=(36,))
                  .copy().view(F32) for k in range(3))

    def corner(union: np.ufunc) -> np.ndarray:
        extreme = union(v0, v1)
        union(extreme, v2, out=extreme)
        box = np.zeros((n, 4), dtype=np.float32)
        xyz_rows(box)[:] = extreme.view(XYZ_ITEM)
        return box

    lo, hi = side_by_side(lambda: corner(np.minimum), lambda: corner(np.maximum))
    return lo, hi


def optimize_tree(result: BuildResult, triangles: np.ndarray, options: BuildOptions,
                  run_pass: PassRunner, cancel: threading.Event | None = None, *,
                  costs: Callable[..., tuple[np.ndarray, np.ndarray]] | None = None,
                  leaf_choices: Callable[..., np.ndarray] | None = None,
                  slots: Callable[..., tuple[np.ndarray, np.ndarray]] | None = None,
                  split: Callable[..., tuple[np.ndarray, ...]] | None = None,
                  gather: Callable[..., tuple[np.ndarray, ...]] | None = None,
                  ) -> tuple[BuildResult, dict[str, object]]:
    """Run the passes the options ask for with ``run_pass``; the collapsed, laid-out tree
    and the optimiser's statistics (passes run, treelets rewritten per pass). ``split``,
    ``costs``, ``leaf_choices``, ``slots`` and ``gather`` stand in for ``split_leaves`` of
    ``prim_boxes``, ``subtree_costs``, ``collapsed``, ``pointer_tree.primitive_slots`` and
    ``pointer_tree.gather_layout`` (the device's).

    A pass that would deepen the tree past ``MAX_DEPTH`` ends the optimisation without it:
    rather than keep a copy of the whole tree before every pass, the passes before it are
    run again (the same passes, the same tree), which is rare."""
    passes = MAX_OPTIMIZE_PASSES if options.optimize == "auto" else int(options.optimize)
    steps = (run_pass, costs or subtree_costs, leaf_choices or collapsed, slots,
             split or (lambda tree, tri: split_leaves(tree, *prim_boxes(tri))), gather)
    tree, rewritten = _run_passes(result, triangles, options, steps, cancel, passes)
    if tree is None:
        tree, rewritten = _run_passes(result, triangles, options, steps, cancel,
                                      len(rewritten))
        assert tree is not None  # these passes stayed within MAX_DEPTH the first time
    return tree, {"optimize_passes": len(rewritten), "optimize_treelets": rewritten}


def _run_passes(result: BuildResult, triangles: np.ndarray, options: BuildOptions,
                steps: tuple[Callable, ...], cancel: threading.Event | None,
                passes: int) -> tuple[BuildResult | None, list[int]]:
    """``optimize_tree`` with at most ``passes`` passes: the tree and the treelets each
    pass rewrote, or None for the tree when a pass went deeper than ``MAX_DEPTH`` (the
    list then holds the passes before it)."""
    from .builder import BuildCancelled

    run_pass, find_costs, find_leaves, find_slots, split, gather = steps

    scale = tree_scale(result)
    lo, hi, left, right, prim = split(result, triangles)
    levels = interior_levels(left, right)
    count, node_costs = find_costs(lo, hi, left, right, prim, options, scale, levels)
    cost = float(node_costs[0])
    rewritten: list[int] = []
    selected: np.ndarray | None = None  # every root on the first pass
    leaves: np.ndarray | None = None
    layout: tuple[np.ndarray, ...] | None = None
    while len(rewritten) < passes and cost > 0.0:
        if cancel is not None and cancel.is_set():
            raise BuildCancelled()
        # The children before the pass (for its dirty roots) unless it is the last one.
        kept = (left.copy, right.copy) if len(rewritten) + 1 < passes else ()
        roots, *before = side_by_side(
            partial(treelet_roots, left, right, levels, count, TREELET_LEAVES), *kept)
        if selected is not None:
            roots = [level[selected[level]] for level in roots]
        changed = run_pass(roots, lo, hi, left, right, count, node_costs)
        new_cost = float(node_costs[0])
        gain = (cost - new_cost) / cost
        last = (changed == 0 or len(rewritten) + 1 == passes or new_cost <= 0.0
                or (options.optimize == "auto" and gain < AUTO_MIN_GAIN))
        if not changed:
            new_levels = levels
        elif last:  # the final collapse and its layout need no depths: find them meanwhile
            new_levels, (leaves, layout) = side_by_side(
                partial(interior_levels, left, right),
                partial(_leaves_and_layout, find_leaves, lo, hi, left, right, count,
                        node_costs, options, scale))
        else:
            new_levels = interior_levels(left, right)
        if len(new_levels) > MAX_DEPTH:  # deeper than the ray stack
            return None, rewritten
        levels = new_levels
        rewritten.append(changed)
        cost = new_cost
        if last:
            break
        selected = dirty_roots(levels, left, right, (left != before[0]) | (right != before[1]))
    if leaves is None:
        leaves = find_leaves(lo, hi, left, right, count, node_costs, options, scale)
        layout = None
    return (collapse_and_lay_out(lo, hi, left, right, prim, count, leaves, levels, find_slots,
                                 gather, layout), rewritten)


def _leaves_and_layout(find_leaves: Callable[..., np.ndarray], lo: np.ndarray,
                       hi: np.ndarray, left: np.ndarray, right: np.ndarray, count: np.ndarray,
                       node_costs: np.ndarray, options: BuildOptions,
                       scale: np.float32) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """The final leaves (``find_leaves``: ``collapsed`` or the device's) and the layout of
    the tree collapsed to them (``pointer_tree.collapsed_layout``)."""
    leaves = find_leaves(lo, hi, left, right, count, node_costs, options, scale)
    return leaves, collapsed_layout(left, right, leaves)


def collapsed(lo: np.ndarray, hi: np.ndarray, left: np.ndarray, right: np.ndarray,
              count: np.ndarray, node_costs: np.ndarray, options: BuildOptions,
              scale: np.float32) -> np.ndarray:
    """Nodes that are cheaper as one leaf, by ``node_cost`` on the costs the passes keep
    (every node's is ``node_cost`` of its children's; tests check it against
    ``subtree_costs``)."""
    interior = np.flatnonzero(left >= 0)
    area = half_area32(rows(lo)[interior].view(F32).reshape(-1, 4),
                       rows(hi)[interior].view(F32).reshape(-1, 4), scale)
    children = node_costs[left[interior]] + node_costs[right[interior]]
    leaf = left < 0
    leaf[interior] = node_cost(count[interior], area, children, options)[1]
    return leaf


class DeviceSteps:
    """The optimiser's device steps on ``device``: the pass (``restructure``, one launch per
    depth), the split of the greedy leaves (``split_leaves``), the bottom-up costs
    (``subtree_costs``), the final leaf choices (``collapsed``), the layout's primitive slots
    (``primitive_slots``) and its gather (``gather_layout``), each with the signature of its
    numpy twin (module docstring). A device
    that computes on the host's memory works on the tree's arrays in place; another gets
    them uploaded and downloaded once a step."""

    def __init__(self, device: Device, scale: np.float32, options: BuildOptions) -> None:
        from .builder import compile_options
        from .programs import kernels_of

        self.device, self.scale, self.options = device, scale, options
        self.kernels = kernels_of(device, "optimize.cl",  # common.h needs a BINS
                                  f"{compile_options(2)} -DTREELET_LEAVES={TREELET_LEAVES}")
        self.in_place = device.host_cores
        self.constants = {"scale": scale, "c_trav": F32(options.c_trav),
                          "c_isect": F32(options.c_isect),
                          "max_leaf": np.int32(options.max_leaf_size)}

    def _run(self, arrays: dict[str, np.ndarray], launch: Callable[[dict], None],
             results: tuple[str, ...]) -> None:
        """``launch(buffers)`` over buffers of ``arrays``; then ``results`` are in the
        host's arrays (a map makes them coherent by the spec, with no copy, in place)."""
        mf, queue = cl.mem_flags, self.device.queue
        where = mf.USE_HOST_PTR if self.in_place else mf.COPY_HOST_PTR
        try:
            buffers = {name: cl.Buffer(self.device.context, mf.READ_WRITE | where,
                                       hostbuf=array) for name, array in arrays.items()}
            launch(buffers)
            for name in results:
                host, buf = arrays[name], buffers[name]
                if self.in_place:
                    mapped = cl.enqueue_map_buffer(queue, buf, cl.map_flags.READ, 0,
                                                   host.shape, host.dtype, is_blocking=True)[0]
                    mapped.base.release(queue)
                else:
                    cl.enqueue_copy(queue, host, buf)
            queue.finish()
        except cl.Error as exc:
            raise DeviceError(f"optimize kernel failed: {exc}",
                              device=self.device.name) from exc

    @staticmethod
    def _tree(lo: np.ndarray, hi: np.ndarray, left: np.ndarray, right: np.ndarray,
              count: np.ndarray, cost_of: np.ndarray) -> dict[str, np.ndarray]:
        return {"lo": lo, "hi": hi, "left": left, "right": right, "count": count,
                "cost_of": cost_of}

    def restructure(self, roots: list[np.ndarray], *tree: np.ndarray) -> int:
        """A ``PassRunner``: the treelets of ``roots`` restructured, deepest depth first."""
        all_roots = np.concatenate(roots) if roots else np.zeros(0, np.int32)
        if all_roots.size == 0:
            return 0
        changed = np.zeros(all_roots.size, dtype=np.int32)
        arrays = {**self._tree(*tree), "roots": all_roots, "changed": changed}

        def launch(buffers: dict) -> None:
            offset = 0
            for level in roots:
                if level.size:
                    self.kernels.restructure_treelets(
                        self.device.queue, level.size, n_roots=level.size,
                        root_offset=offset, **self.constants, **buffers)
                offset += level.size

        self._run(arrays, launch, ("lo", "hi", "left", "right", "count", "cost_of",
                                   "changed"))
        return int(changed.sum())

    def subtree_costs(self, lo: np.ndarray, hi: np.ndarray, left: np.ndarray,
                      right: np.ndarray, prim: np.ndarray, options: BuildOptions,
                      scale: np.float32, levels: list[np.ndarray] | None = None,
                      ) -> tuple[np.ndarray, np.ndarray]:
        """``subtree_costs`` on the device (``prim`` unused: the leaves are ``left < 0``)."""
        levels = interior_levels(left, right) if levels is None else levels
        n = left.shape[0]
        count = np.empty(n, dtype=np.int32)
        cost_of = np.empty(n, dtype=F32)
        arrays = {"lo": lo, "hi": hi, "left": left, "right": right, "count": count,
                  "cost_of": cost_of, "nodes": _level_nodes(levels)}
        queue, constants = self.device.queue, self.constants

        def launch(buffers: dict) -> None:
            self.kernels.leaf_costs(queue, _chunks(n), n_nodes=n, scale=scale,
                                    c_isect=constants["c_isect"], lo=buffers["lo"],
                                    hi=buffers["hi"], left=buffers["left"],
                                    count=buffers["count"], cost_of=buffers["cost_of"])
            ends = np.cumsum([level.shape[0] for level in levels])
            for end, level in zip(ends[::-1], levels[::-1], strict=True):
                size = level.shape[0]
                self.kernels.interior_costs(
                    queue, _chunks(size), n_nodes=size, node_offset=int(end) - size,
                    **constants, nodes=buffers["nodes"], lo=buffers["lo"], hi=buffers["hi"],
                    left=buffers["left"], right=buffers["right"], count=buffers["count"],
                    cost_of=buffers["cost_of"])

        self._run(arrays, launch, ("count", "cost_of"))
        return count, cost_of

    def collapsed(self, lo: np.ndarray, hi: np.ndarray, left: np.ndarray,
                  right: np.ndarray, count: np.ndarray, node_costs: np.ndarray,
                  options: BuildOptions, scale: np.float32) -> np.ndarray:
        """``collapsed`` on the device."""
        n = left.shape[0]
        as_leaf = np.empty(n, dtype=bool)
        arrays = {**self._tree(lo, hi, left, right, count, node_costs), "as_leaf": as_leaf}

        def launch(buffers: dict) -> None:
            self.kernels.leaf_choices(self.device.queue, _chunks(n), n_nodes=n,
                                      **self.constants, **buffers)

        self._run(arrays, launch, ("as_leaf",))
        return as_leaf

    def primitive_slots(self, left: np.ndarray, right: np.ndarray, prim: np.ndarray,
                        size: np.ndarray, levels: list[np.ndarray],
                        ) -> tuple[np.ndarray, np.ndarray]:
        """``pointer_tree.primitive_slots`` on the device."""
        n = left.shape[0]
        first = np.zeros(n, dtype=np.int32)
        prim_index = np.empty(int(size[0]), dtype=np.int32)
        arrays = {"left": left, "right": right, "prim": prim, "count": size, "first": first,
                  "prim_index": prim_index, "nodes": _level_nodes(levels)}
        queue = self.device.queue

        def launch(buffers: dict) -> None:
            start = 0
            for level in levels:
                size_of = level.shape[0]
                self.kernels.pass_slots_down(
                    queue, _chunks(size_of), n_nodes=size_of, node_offset=start,
                    nodes=buffers["nodes"], left=buffers["left"], right=buffers["right"],
                    count=buffers["count"], first=buffers["first"])
                start += size_of
            self.kernels.place_primitives(queue, _chunks(n), n_nodes=n, prim=buffers["prim"],
                                          first=buffers["first"],
                                          prim_index=buffers["prim_index"])

        self._run(arrays, launch, ("first", "prim_index"))
        return first, prim_index

    def gather_layout(self, order: np.ndarray, new_left: np.ndarray, lo: np.ndarray,
                      hi: np.ndarray, first: np.ndarray,
                      size: np.ndarray) -> tuple[np.ndarray, ...]:
        """``pointer_tree.gather_layout`` on the device."""
        n = order.shape[0]
        node_min = np.empty((n, 3), dtype=np.float32)
        node_max = np.empty((n, 3), dtype=np.float32)
        new_first = np.empty(n, dtype=np.int32)
        new_count = np.empty(n, dtype=np.int32)
        arrays = {"order": order.astype(np.int32, copy=False), "new_left": new_left,
                  "lo": lo, "hi": hi, "first": first, "count": size, "node_min": node_min,
                  "node_max": node_max, "new_first": new_first, "new_count": new_count}

        def launch(buffers: dict) -> None:
            self.kernels.gather_layout(self.device.queue, _chunks(n), n_nodes=n, **buffers)

        self._run(arrays, launch, ("node_min", "node_max", "new_first", "new_count"))
        return node_min, node_max, new_first, new_count

    def split_leaves(self, result: BuildResult,
                     triangles: np.ndarray) -> tuple[np.ndarray, ...]:
        """``pointer_tree.split_leaves(result, *prim_boxes(triangles))`` on the device, slot
        for slot: the host finds where each greedy leaf's splits go (``split_rounds``)."""
        n_old = result.node_count
        slots = np.flatnonzero(result.left < 0).astype(np.int32)
        count = result.count[slots].astype(np.int32)
        table = split_rounds(int(count.max()) if count.size else 1)
        n_rounds = table.shape[1]
        split_offset = np.empty((max(n_rounds, 1), slots.shape[0]), dtype=np.int32)
        totals = np.zeros(n_rounds, dtype=np.int64)
        for r in range(n_rounds):  # each leaf's splits before it in round r
            splits = table[:, r][count]
            np.cumsum(splits, out=split_offset[r])
            totals[r] = split_offset[r, -1]
            split_offset[r] -= splits
        n_new = n_old + 2 * int(totals.sum())
        left, right, prim = grown_links(result, n_new)
        lo = np.empty((n_new, 4), dtype=np.float32)
        hi = np.empty((n_new, 4), dtype=np.float32)
        round_free = (n_old + 2 * (np.cumsum(totals) - totals)).astype(np.int32)
        arrays = {
            "node_min": np.ascontiguousarray(result.node_min, np.float32),
            "node_max": np.ascontiguousarray(result.node_max, np.float32),
            "slots": slots, "greedy_first": result.first[slots].astype(np.int32),
            "greedy_count": count, "prim_index": result.prim_index.astype(np.int32, copy=False),
            "tri": np.ascontiguousarray(triangles, np.float32),
            "round_free": round_free if n_rounds else np.zeros(1, np.int32),
            "split_offset": split_offset,
            "lo": lo, "hi": hi, "left": left, "right": right, "prim": prim}
        queue = self.device.queue

        def launch(b: dict) -> None:
            self.kernels.greedy_boxes(queue, _chunks(n_old), n_nodes=n_old,
                                      node_min=b["node_min"], node_max=b["node_max"],
                                      lo=b["lo"], hi=b["hi"])
            n_leaves = slots.shape[0]
            self.kernels.split_greedy_leaves(
                queue, _chunks(n_leaves), n_leaves=n_leaves, n_rounds=n_rounds,
                **{name: b[name] for name in (
                    "slots", "greedy_first", "greedy_count", "prim_index", "tri",
                    "round_free", "split_offset", "lo", "hi", "left", "right", "prim")})

        self._run(arrays, launch, ("lo", "hi", "left", "right", "prim"))
        return lo, hi, left, right, prim


@cache
def split_rounds(most: int) -> np.ndarray:
    """(most + 1, rounds) int32: how many nodes a greedy leaf of ``c`` primitives splits in
    each round of ``pointer_tree.split_leaves`` (halves, the first half the larger)."""
    rounds: list[list[int]] = []
    for c in range(most + 1):
        counts, row = [c], []
        while any(n > 1 for n in counts):
            row.append(sum(n > 1 for n in counts))
            counts = [h for n in counts if n > 1 for h in ((n + 1) // 2, n - (n + 1) // 2)]
        rounds.append(row)
    width = max(len(row) for row in rounds)
    return np.array([row + [0] * (width - len(row)) for row in rounds],
                    dtype=np.int32).reshape(most + 1, width)


def _level_nodes(levels: list[np.ndarray]) -> np.ndarray:
    """The interior levels' nodes as one int32 array, level after level (the kernels read
    a level at its offset; one dummy entry for a tree without interior nodes)."""
    nodes = np.concatenate(levels) if levels else np.zeros(1, np.int32)
    return nodes.astype(np.int32, copy=False)


def _chunks(n: int) -> int:
    """Work-items of a launch over ``n`` nodes, ``CHUNK`` nodes each."""
    from .builder import CHUNK

    return max(1, (n + CHUNK - 1) // CHUNK)


def optimize_on_device(result: BuildResult, triangles: np.ndarray, options: BuildOptions,
                       device: Device, cancel: threading.Event | None = None) -> BuildResult:
    """The greedy tree ``result`` optimised on ``device``, with the build's statistics, the
    optimiser's, the SAH cost before it and the device's float32 cost sums of the new tree."""
    from .builder import device_cost_sums
    from .stats import cost_statistics

    start = time.perf_counter()
    scale = tree_scale(result)
    steps = DeviceSteps(device, scale, options)
    tree, extra = optimize_tree(result, triangles, options, steps.restructure, cancel,
                                costs=steps.subtree_costs, leaf_choices=steps.collapsed,
                                slots=steps.primitive_slots, split=steps.split_leaves,
                                gather=steps.gather_layout)
    root_area = float(half_area32(tree.node_min[0], tree.node_max[0], scale))
    stats = {key: value for key, value in result.stats.items() if key != "device_sums"}
    stats["device_sums"] = device_cost_sums(tree, device, options, float(scale), root_area)
    stats.update(extra)
    stats["optimize_seconds"] = time.perf_counter() - start
    stats["sah_cost_before_optimize"] = cost_statistics(result, options)["sah_cost"]
    tree.stats = stats
    return tree
