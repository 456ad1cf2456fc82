"""The device builder: greedy top-down SAH, breadth-first, every node of a level per launch.

The host only sequences launches and reads one small ``level`` record per level
(``{begin, end, n_chunks, n_small, next_end, n_nodes}``, ``kernels/plan.cl``); all primitive
and node data stay on the device from the upload to the single download at the end.

A build, by kernel (``kernels/``, one concern per file; the kernels' comments use the same
names):

* ``primitive_bounds``, then ``root_bounds`` (or ``forest_roots``): every primitive's box,
  and the root(s).
* Per level (binned; one pass over the primitives: the partition bins the children):
  ``plan_binned_level``  what each node needs: leaf, deferred small subtree, index split,
                         bins; the level's chunks, grouped from the runs (per parent chunk
                         and child, the bins the parent's partition filled)
  ``bin_chunks``         the bins of nodes no partition binned (roots, children of index
                         splits)
  ``evaluate_splits``    merge of a node's runs, forward/backward prefix scans, arg-min,
                         leaf decision, the children's centroid boxes off the bins
  ``allocate_children``  children numbered in level order (deterministic)
  ``emit_offsets``       per-node scan of the chunks' left counts, read off the runs; child
                         ranges, centroid boxes and runs
  ``partition_scatter``  the stable partition, with per-chunk child boxes, filling the
                         children's bins
  ``finish_children``    child boxes from those chunk boxes; the next level reads the
                         scatter's target (two position buffers alternate by level parity)
* ``allot_subtrees`` gives every deferred small node room in the node arrays,
  ``build_subtrees`` finishes them all in one launch, writing there, and ``place_subtrees``
  numbers them after the level nodes.
* ``pack_nodes``/``pack_subtrees`` compact the nodes into the returned arrays (on a CPU
  device: into the host's arrays themselves, ``download.py``), and
  ``node_sums``/``fold_sums`` reduce the cost statistics over them.

Kernels are called with their arguments by name (``programs.py``).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
import pyopencl as cl
from clbvh.client.memory import host_array as new_array

from .buffers import MIN_POOLED_BYTES, pool_for
from .device import Device
from .download import NodeOutputs
from .errors import DeviceError
from .geometry import area_scale, half_area32
from .options import MAX_DEPTH, SAH_DEPTH_LIMIT, BuildOptions
from .programs import BUILD_SOURCES, Kernels, kernels_of, rounded_count
from .result import BuildResult

#: Primitives per chunk work-item. Big enough that a chunk's private bins are amortised,
#: small enough that the root level of a 70k-triangle mesh still fills both cores.
CHUNK = 1024

_I32 = np.int32
_F32 = np.float32


class BuildCancelled(Exception):
    """The caller set the cancellation event; the build stopped between levels."""


def compile_options(bins: int) -> str:
    return (f"-DBINS={bins} -DCHUNK={CHUNK} -DSAH_DEPTH_LIMIT={SAH_DEPTH_LIMIT} "
            f"-DMAX_DEPTH={MAX_DEPTH} -cl-fp32-correctly-rounded-divide-sqrt")


def kernels_for(device: Device, bins: int) -> Kernels:
    """The build's kernels for ``device`` and ``bins`` (one program, built once)."""
    return kernels_of(device, BUILD_SOURCES, compile_options(bins))


def build_on_device(triangles: np.ndarray, options: BuildOptions, device: Device,
                    cancel: threading.Event | None = None) -> BuildResult:
    """Build the BVH of validated (T,3,3) float32 triangles on ``device``."""
    try:
        with DeviceBuild(triangles, options, device) as build:
            build.run_levels(level_method(build, triangles), cancel)
            return build.finish()
    except cl.Error as exc:
        raise DeviceError(f"OpenCL error during the build: {exc}", device=device.name) from exc


def level_method(build: DeviceBuild, triangles: np.ndarray) -> LevelMethod:
    """The per-level split of the build's method."""
    if build.options.method == "sweep":
        from .sweep import SweepLevels

        return SweepLevels(build, triangles, build.forest)
    return BinnedLevels(build)


def device_cost_sums(result: BuildResult, device: Device, options: BuildOptions, scale: float,
                     root_area: float) -> dict[str, float]:
    """The device's float32 cost sums over finished node arrays (used for stitched trees)."""
    kern = kernels_for(device, options.bins)
    queue, mf, ctx = device.queue, cl.mem_flags, device.context
    n = result.node_count

    def up(array: np.ndarray) -> cl.Buffer:
        return cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(array))

    n_chunks = (n + CHUNK - 1) // CHUNK
    partial = cl.Buffer(ctx, mf.READ_WRITE, 8 * rounded_count(n_chunks))
    kern.node_sums(queue, n_chunks, n_nodes=n, area_scale=scale, unit_areas=root_area == 0,
                   node_min=up(result.node_min), node_max=up(result.node_max),
                   node_left=up(result.left),
                   node_count=up(result.count), partial=partial)
    kern.fold_sums(queue, 1, n_partials=n_chunks, partial=partial)
    totals = np.empty(2, dtype=_F32)
    cl.enqueue_copy(queue, totals, partial, is_blocking=True)
    area = root_area or 1.0
    return {"interior_area_sum": float(totals[0]) / area,
            "leaf_area_count_sum": float(totals[1]) / area}


class DeviceBuild:
    """The buffers of one build and the steps every method shares: upload, primitive bounds,
    the level loop with its plan, the deferred subtrees, the cost sums and the download."""

    def __init__(self, triangles: np.ndarray, options: BuildOptions, device: Device,
                 forest: Forest | None = None) -> None:
        """Upload and compute the primitive boxes and the root(s).

        Without ``forest``: one tree over all triangles. With it: several independent trees
        (subtrees of a shared build, see ``multidevice.py``) over the positions
        ``forest.order``, with the area scale of the whole mesh so that every decision is the
        one the whole build would make.
        """
        self.options, self.device, self.forest = options, device, forest
        #: Pooled buffers this build holds, and host arrays its pending uploads read.
        self._pool = pool_for(device)
        self._taken: list[cl.Buffer] = []
        self._uploading: list[np.ndarray] = []
        #: Bytes of device buffers this build holds, the most it held at once, and the host
        #: bytes it allocated (``peak_device_bytes``/``peak_host_bytes`` in the statistics).
        self._held_bytes = self.peak_device_bytes = self.host_bytes = 0
        self.kern = kern = kernels_for(device, options.bins)
        self.queue = queue = device.queue
        #: Whether kernels can write the host's arrays in place (``download.py``).
        self.host_memory = device.host_cores
        self.outputs: NodeOutputs | None = None
        self.n_tri = n_tri = int(len(triangles) if forest is None else forest.order.shape[0])
        n_roots = 1 if forest is None else int(forest.roots.shape[0])
        capacity = max(2 * n_tri - n_roots, 1)
        self.phases: dict[str, object] = {}
        ints, float4s = self.ints, self.float4s

        self.t_start = time.perf_counter()
        # The triangles are read once, by primitive_bounds: a CPU device reads them where
        # they are. Then the buffers that live for the whole build.
        tri_buf = self.borrow(np.ascontiguousarray(triangles, dtype=_F32))
        # Primitive boxes in position order. The binned method moves them with idx through
        # the partitions; the sweep reads them through its lists.
        self.prim_lo, self.prim_hi = float4s(n_tri), float4s(n_tri)
        self.tmp_lo, self.tmp_hi = float4s(n_tri), float4s(n_tri)
        # idx ends as the primitive order: on the host's memory it is the returned array.
        self.prim_index = new_array((n_tri,), _I32)
        self.host_bytes = self.prim_index.nbytes
        if forest is not None and self.host_memory:
            np.copyto(self.prim_index, forest.order, casting="same_kind")
            self.idx = self.wrap(self.prim_index)
        elif forest is not None:
            self.idx = self.upload(np.ascontiguousarray(forest.order, dtype=_I32))
        else:
            self.idx = self.wrap(self.prim_index) if self.host_memory else ints(n_tri)
            kern.identity_order(queue, (n_tri + CHUNK - 1) // CHUNK, n_tri=n_tri,
                                order=self.idx)
        self.idx_tmp = ints(n_tri)
        #: Whose first n_tri ints are the final primitive order (the sweep uses its x list).
        self.index_buffer = self.idx
        self.node_lo, self.node_hi = float4s(capacity), float4s(capacity)
        self.node_clo, self.node_chi = float4s(capacity), float4s(capacity)
        self.node_first, self.node_count = ints(capacity), ints(capacity)
        self.node_left, self.node_mode = ints(capacity), ints(capacity)
        # Level-only records (only the level nodes' pages are ever touched).
        self.node_axis, self.node_plane = ints(capacity), ints(capacity)
        self.node_chunk_begin, self.node_chunk_end = ints(capacity), ints(capacity)
        self.node_n_left = ints(capacity)
        self.level_ranges: list[tuple[int, int, int]] = []
        self.n_roots = n_roots
        self.node_odd = self.buffer(capacity)
        # A deferred node has at least two primitives (plan.cl), so there are <= n_tri / 2.
        max_small = max(n_tri // 2, 1)
        self.small_nodes, self.small_depth = ints(max_small), ints(max_small)
        self.level_host = np.array([0, 0, 0, 0, n_roots, 0, 0, 0], dtype=_I32)
        self.level = self.upload(self.level_host)
        queue.finish()
        t_uploaded = time.perf_counter()
        self.phases["upload"] = t_uploaded - self.t_start

        # primitive_bounds: every primitive's box in position order; then the root(s).
        self.n_bound_chunks = n_bound = (n_tri + CHUNK - 1) // CHUNK
        part = float4s(4 * rounded_count(n_bound))
        kern.primitive_bounds(queue, n_bound, tri=tri_buf, order=self.idx, n_tri=n_tri,
                              prim_lo=self.prim_lo, prim_hi=self.prim_hi, part=part)
        root_nodes = {"node_lo": self.node_lo, "node_hi": self.node_hi,
                      "node_clo": self.node_clo, "node_chi": self.node_chi,
                      "node_first": self.node_first, "node_count": self.node_count,
                      "node_left": self.node_left}
        if forest is None:
            kern.root_bounds(queue, 1, part=part, n_chunks=n_bound, n_tri=n_tri, **root_nodes)
            root_lo, root_hi = np.empty(4, dtype=_F32), np.empty(4, dtype=_F32)
            cl.enqueue_copy(queue, root_lo, self.node_lo, is_blocking=False)
            cl.enqueue_copy(queue, root_hi, self.node_hi, is_blocking=True)
            self.scale = _F32(area_scale(root_lo[:3], root_hi[:3]))
            self.root_area = float(half_area32(root_lo[:3], root_hi[:3], self.scale))
        else:
            roots = self.upload(np.ascontiguousarray(forest.roots, dtype=_I32))
            kern.forest_roots(queue, n_roots, roots=roots, n_roots=n_roots, pos_lo=self.prim_lo,
                              pos_hi=self.prim_hi, **root_nodes)
            self.scale, self.root_area = _F32(forest.scale), forest.root_area
        self.phases["bounds"] = time.perf_counter() - t_uploaded
        self.chunk_capacity = 0
        self.chunks: cl.Buffer | None = None

    def into_nodes(self) -> dict[str, cl.Buffer]:
        """The node arrays as the subtree kernels' outputs (``t_*``)."""
        return {"t_lo": self.node_lo, "t_hi": self.node_hi, "t_first": self.node_first,
                "t_count": self.node_count, "t_left": self.node_left}

    def position_buffers(self, odd: int) -> tuple[tuple[cl.Buffer, ...], tuple[cl.Buffer, ...]]:
        """((idx, lo, hi) of position buffer ``odd``, those of the other one)."""
        even_set = (self.idx, self.prim_lo, self.prim_hi)
        odd_set = (self.idx_tmp, self.tmp_lo, self.tmp_hi)
        return (odd_set, even_set) if odd else (even_set, odd_set)

    # Buffers: large ones from the device's pool (``buffers.py``), given back by release().
    def buffer(self, nbytes: int) -> cl.Buffer:
        nbytes = max(int(nbytes), 16)
        if nbytes < MIN_POOLED_BYTES:
            buffer = cl.Buffer(self.device.context, cl.mem_flags.READ_WRITE, nbytes)
        else:
            buffer = self._pool.take(nbytes)
            self._taken.append(buffer)
        self._held_bytes += int(buffer.size)
        self.peak_device_bytes = max(self.peak_device_bytes, self._held_bytes)
        return buffer

    def borrow(self, array: np.ndarray) -> cl.Buffer:
        """A read-only buffer over ``array`` itself on a device that computes on the host's
        memory (no upload copy; the build keeps ``array`` until it ends), else a copy."""
        if not self.device.host_cores or array.nbytes < MIN_POOLED_BYTES:
            return self.upload(array)
        mf = cl.mem_flags
        self._uploading.append(array)
        return cl.Buffer(self.device.context, mf.READ_ONLY | mf.USE_HOST_PTR, hostbuf=array)

    def wrap(self, array: np.ndarray) -> cl.Buffer:
        """A read-write buffer over host ``array`` itself, for a device that computes on the
        host's memory: what kernels write there is in ``array`` when the queue is done."""
        mf = cl.mem_flags
        return cl.Buffer(self.device.context, mf.READ_WRITE | mf.USE_HOST_PTR, hostbuf=array)

    def ints(self, n: int) -> cl.Buffer:
        return self.buffer(4 * n)

    def float4s(self, n: int) -> cl.Buffer:
        return self.buffer(16 * n)

    def upload(self, array: np.ndarray) -> cl.Buffer:
        if array.nbytes < MIN_POOLED_BYTES:
            mf = cl.mem_flags
            return cl.Buffer(self.device.context, mf.READ_WRITE | mf.COPY_HOST_PTR,
                             hostbuf=array)
        buffer = self.buffer(array.nbytes)
        self._uploading.append(array)  # the copy reads it until the queue gets there
        cl.enqueue_copy(self.queue, buffer, array, is_blocking=False)
        return buffer

    def release(self) -> None:
        """Wait for the queue, then give the pooled buffers back (the build is over)."""
        self.queue.finish()
        taken, self._taken, self._uploading = self._taken, [], []
        self._pool.give(taken)
        # The buffers over returned host arrays: the arrays go back to the host pool when
        # the caller lets go of them, not when a collection finds this build's cycles.
        self.outputs = self.idx = self.index_buffer = None

    def __enter__(self) -> DeviceBuild:
        return self

    def __exit__(self, kind: object, error: object, trace: object) -> None:
        """A build that ends normally gives its buffers back; one that failed keeps them
        from the pool (commands on them may still be queued), to be freed with it."""
        if kind is None:
            self.release()
        else:
            self._pool.forget(self._taken)

    def run_levels(self, method: LevelMethod, cancel: threading.Event | None,
                   defer_threshold: int | None = None, depth_offset: int = 0) -> None:
        """The breadth-first loop: plan a level, let ``method`` split its nodes, repeat.

        Nodes of at most ``defer_threshold`` primitives (default: the method's subtree
        threshold) are deferred; ``depth_offset`` is the depth of the roots."""
        queue, options = self.queue, self.options
        self.method = method
        threshold = _I32(method.subtree_threshold if defer_threshold is None
                         else defer_threshold)
        max_leaf = _I32(options.max_leaf_size)
        level_seconds: list[float] = []
        max_next_chunks = self.n_bound_chunks + int(self.level_host[4])
        depth = depth_offset
        while True:
            t_level = time.perf_counter()
            if cancel is not None and cancel.is_set():
                raise BuildCancelled()
            if max_next_chunks > self.chunk_capacity:
                # Per-level chunk buffers, grown on demand (contents never outlive a level).
                self.chunk_capacity = max(max_next_chunks, 2 * self.chunk_capacity)
                self.chunks = self.buffer(16 * self.chunk_capacity)
                method.grow(self.chunk_capacity)
            odd = (depth - depth_offset) & 1  # levels alternate between two position buffers
            # The plan: leaf, deferred small subtree, index split or binned split, and the
            # level's chunks.
            method.plan(depth, odd, threshold, max_leaf, first_level=depth == depth_offset)
            cl.enqueue_copy(queue, self.level_host, self.level, is_blocking=True)
            begin, end = int(self.level_host[0]), int(self.level_host[1])
            n_chunks = int(self.level_host[2])
            if end == begin:
                break
            self.level_ranges.append((begin, end, depth))
            if depth >= MAX_DEPTH:  # cannot happen: index splits end every branch before this
                raise DeviceError("tree depth limit exceeded", device=self.device.name)
            method.split_level(end - begin, n_chunks, odd)
            # Next level: two children per splitting node; a node of n primitives gets at most
            # 2 ceil(n / CHUNK) - 1 chunks (plan_binned_level).
            max_next_chunks = 2 * self.n_bound_chunks + 2 * n_chunks + 1
            depth += 1
            level_seconds.append(time.perf_counter() - t_level)
        self.phases["levels"] = level_seconds

    def finish_top(self) -> tuple[BuildResult, np.ndarray, np.ndarray]:
        """Download the level nodes and the deferred nodes instead of building their
        subtrees: (top tree, deferred node ids, their depths). A deferred node looks like a
        leaf holding its whole range until its subtree replaces it."""
        n_level_nodes = int(self.level_host[1])
        n_small = int(self.level_host[3])
        self.method.finish(with_small=True)
        self.phases["subtrees"] = 0.0
        deferred = np.empty(n_small, dtype=_I32)
        depths = np.empty(n_small, dtype=_I32)
        extra = ((deferred, self.small_nodes), (depths, self.small_depth)) if n_small else ()
        self.n_level_nodes = n_level_nodes
        result = self._download(n_level_nodes, n_small, extra, sums=False, built=False)
        return result, deferred, depths

    def finish(self, sums: bool = True) -> BuildResult:
        """Deferred subtrees, the download and the cost sums on the device (unless not
        ``sums``: a batch sums per tree, ``batch.py``). ``self.deferred`` keeps the deferred
        nodes' ids (in plan order) for whoever splits a forest into its trees;
        ``self.outputs`` the downloaded arrays' buffers (``download.py``)."""
        kern, queue = self.kern, self.queue
        n_level_nodes = int(self.level_host[1])  # the last (empty) level starts at the count
        n_small = int(self.level_host[3])
        self.n_level_nodes = n_level_nodes
        t_sub = time.perf_counter()
        n_nodes = n_level_nodes
        if n_small:
            # Small subtrees: all deferred nodes in one launch, written into the node arrays
            # after the level nodes, each where allot_subtrees made room for it.
            ints = self.ints
            slot, size, offset = ints(n_small), ints(n_small), ints(n_small)
            self._subtrees = {"subtree_slot": slot, "subtree_size": size,
                              "subtree_offset": offset}
            kern.allot_subtrees(queue, 1, small_nodes=self.small_nodes, n_small=n_small,
                                n_level_nodes=n_level_nodes, node_count=self.node_count,
                                subtree_slot=slot)
            self.method.build_subtrees(n_small, slot, size)
            self.method.finish()
            kern.place_subtrees(queue, 1, level=self.level, n_small=n_small,
                                n_level_nodes=n_level_nodes, subtree_size=size,
                                subtree_offset=offset)
            cl.enqueue_copy(queue, self.level_host, self.level, is_blocking=True)
            n_nodes = int(self.level_host[5])
        else:
            self.method.finish()
        self.phases["subtrees"] = time.perf_counter() - t_sub

        self.deferred = np.empty(n_small, dtype=_I32)
        extra = ((self.deferred, self.small_nodes),) if n_small else ()
        return self._download(n_nodes, n_small, extra, sums=sums)

    def _download(self, n_nodes: int, n_small: int, extra: tuple = (), sums: bool = True,
                  built: bool = True) -> BuildResult:
        """Compact the nodes into the returned arrays (on the host's memory: the download
        itself), then the cost sums over them on the device (when ``sums``). ``built``: the
        ``n_small`` deferred nodes' subtrees were built (else they stay leaves)."""
        kern, queue, scale = self.kern, self.queue, self.scale
        t_down = time.perf_counter()
        # One whole tree: its depths for the statistics (forests split their trees first).
        with_depth = self.forest is None and self.n_roots == 1
        self.outputs = out = NodeOutputs(self, n_nodes, with_depth)
        nodes = {"node_lo": self.node_lo, "node_hi": self.node_hi,
                 "node_left": self.node_left, "node_first": self.node_first,
                 "node_count": self.node_count}
        n_dense = self.n_level_nodes
        kern.pack_nodes(queue, (n_dense + CHUNK - 1) // CHUNK, n_nodes=n_dense, **nodes,
                        **{k: v for k, v in out.buffers.items() if k != "out_depth"})
        if n_small and built:
            kern.pack_subtrees(queue, n_small, small_nodes=self.small_nodes,
                               small_depth=self.small_depth, n_small=n_small,
                               with_depth=with_depth, **self._subtrees, **nodes,
                               **out.buffers)
        totals = np.zeros(2, dtype=_F32)
        copies = list(extra)
        if sums:
            n_sum_chunks = (n_nodes + CHUNK - 1) // CHUNK
            partial = self.buffer(8 * rounded_count(n_sum_chunks))
            kern.node_sums(queue, n_sum_chunks, n_nodes=n_nodes, area_scale=scale,
                           unit_areas=self.root_area == 0, node_min=out.buffers["out_min"],
                           node_max=out.buffers["out_max"], node_left=out.buffers["out_left"],
                           node_count=out.buffers["out_count"], partial=partial)
            kern.fold_sums(queue, 1, n_partials=n_sum_chunks, partial=partial)
            copies.append((totals, partial))
        # The primitive order: idx itself on the host's memory, else copied home; the sweep's
        # x list (positions) is copied over it, idx being spent after primitive_bounds.
        prim_index = self.prim_index
        if self.index_buffer is not self.idx or not self.host_memory:
            copies.append((prim_index, self.index_buffer))
        out.copy_home(queue)
        for host, dev in copies:
            cl.enqueue_copy(queue, host, dev, is_blocking=False)
        queue.finish()
        t_end = time.perf_counter()
        self.phases["download"] = t_end - t_down

        if self.index_buffer is not self.idx and self.forest is not None:
            prim_index = self.forest.order[prim_index]  # sweep lists hold positions
        self.host_bytes += out.nbytes + sum(host.nbytes for host, _ in extra)
        if out.depth is not None:
            for begin, end, level_depth in self.level_ranges:  # the subtrees' are in place
                out.depth[begin:end] = level_depth
        result = BuildResult(node_min=out.node_min, node_max=out.node_max, left=out.left,
                             right=out.right, first=out.first, count=out.count,
                             prim_index=prim_index, depth=out.depth)
        root_area = self.root_area or 1.0  # unit areas: the root counts 1
        result.stats = {
            "build_seconds": t_end - self.t_start,
            "phase_seconds": self.phases,
            "levels": len(self.phases["levels"]),
            "small_subtrees": n_small,
            "device": self.device.name,
            "peak_device_bytes": self.peak_device_bytes,
            "peak_host_bytes": self.host_bytes,
        }
        if sums:
            result.stats["device_sums"] = {
                "interior_area_sum": float(totals[0]) / root_area,
                "leaf_area_count_sum": float(totals[1]) / root_area,
            }
        return result


@dataclass
class Forest:
    """Several independent trees built in one device build (a share of a shared build).

    ``order``: the triangle of every position, the trees' ranges one after another;
    ``roots``: (first position, count) per tree; ``scale``/``root_area``: those of the whole
    mesh, so every decision equals the one a single build makes."""

    order: np.ndarray
    roots: np.ndarray
    scale: float
    root_area: float


def forest_trees(left: np.ndarray, n_roots: int) -> np.ndarray:
    """Which root (0..n_roots-1) each node of a forest descends from, and each node's depth:
    an (2, N) int64 array. Children always follow their parents."""
    tree = np.full(left.shape[0], -1, dtype=np.int64)
    depth = np.zeros(left.shape[0], dtype=np.int64)
    frontier = np.arange(n_roots)
    tree[frontier] = frontier
    level = 0
    while frontier.size:
        kids = left[frontier]
        parents = frontier[kids >= 0]
        kids = kids[kids >= 0].astype(np.int64)
        level += 1
        for child in (kids, kids + 1):
            tree[child] = tree[parents]
            depth[child] = level
        frontier = np.concatenate([kids, kids + 1])
    return np.stack([tree, depth])


class LevelMethod:
    """How the nodes of one planned level are split (binned or sweep)."""

    subtree_threshold = 0
    b: DeviceBuild

    def grow(self, chunk_capacity: int) -> None:
        """Reallocate per-chunk buffers for ``chunk_capacity`` chunks."""

    def plan(self, depth: int, odd: int, threshold: np.int32, max_leaf: np.int32,
             first_level: bool) -> None:
        """Enqueue the plan of the next level (``kernels/plan.cl``): one chunk per CHUNK
        primitives of every partitioned node."""
        b = self.b
        b.kern.plan_level(b.queue, 1, level=b.level, depth=depth, odd=odd,
                          subtree_threshold=threshold, max_leaf=max_leaf,
                          node_first=b.node_first, node_count=b.node_count,
                          node_clo=b.node_clo, node_chi=b.node_chi, node_mode=b.node_mode,
                          node_chunk_begin=b.node_chunk_begin,
                          node_chunk_end=b.node_chunk_end, chunks=b.chunks,
                          small_nodes=b.small_nodes, small_depth=b.small_depth,
                          node_odd=b.node_odd)

    def split_level(self, n_level: int, n_chunks: int, odd: int) -> None:
        """Split the planned level; its data is in position buffer ``odd`` (0 or 1)."""
        raise NotImplementedError

    def build_subtrees(self, n_small: int, slot: cl.Buffer, size: cl.Buffer) -> None:
        """Finish every deferred node's subtree in one launch, writing the node arrays at
        ``slot`` (``allot_subtrees``), each subtree's descendant count into ``size``."""
        raise NotImplementedError

    def finish(self, with_small: bool = False) -> None:
        """Work after the last level, before the deferred subtrees are numbered."""


class BinnedLevels(LevelMethod):
    """Binned SAH, one pass over the primitives per level: the partition of a level bins
    the children it writes (per chunk and child, a "run" of bins), so the next level's split
    evaluation and left counts read those bins instead of the primitives. Only nodes whose
    parent could not bin them (the roots, children of index splits) are binned by a pass of
    their own (``bin_chunks``)."""

    def __init__(self, build: DeviceBuild) -> None:
        self.b = build
        self.subtree_threshold = build.options.subtree_threshold
        #: Bytes of one bin slot (BIN_RECORDS float16 records, ``kernels/bins.h``).
        self.slot_bytes = 3 * build.options.bins * 64
        self.slot_capacity = 0
        # Two slots per chunk; a level has at most about 2 n / CHUNK chunks until its nodes
        # get small, so this rarely grows (a grown buffer's predecessor stays held).
        self._grow_slots(2 * (2 * build.n_bound_chunks + build.n_roots), keep=0)
        self.prev_binned = 0  # the previous level's run-binned chunks (level[7])
        self.depth = 0
        self.threshold = self.max_leaf = _I32(0)

    def _grow_slots(self, slots: int, keep: int) -> None:
        """Room for ``slots`` bin slots; the first ``keep`` (runs in use) are copied over."""
        b = self.b
        old = (self.runs, self.run_bins) if self.slot_capacity else None
        self.slot_capacity = slots
        self.runs, self.run_bins = b.ints(slots), b.buffer(slots * self.slot_bytes)
        if old is not None and keep:
            cl.enqueue_copy(b.queue, self.runs, old[0], byte_count=4 * keep)
            cl.enqueue_copy(b.queue, self.run_bins, old[1], byte_count=keep * self.slot_bytes)

    def grow(self, chunk_capacity: int) -> None:
        b = self.b
        self.chunk_left = b.ints(chunk_capacity)
        self.chunk_runs = b.ints(2 * chunk_capacity)
        self.chunk_boxes = b.float4s(8 * chunk_capacity)
        self.split_cen = b.float4s(4 * chunk_capacity)

    def plan(self, depth: int, odd: int, threshold: np.int32, max_leaf: np.int32,
             first_level: bool) -> None:
        b = self.b
        self.depth, self.threshold, self.max_leaf = depth, threshold, max_leaf
        b.kern.plan_binned_level(b.queue, 1, level=b.level, depth=depth, odd=odd,
                                 subtree_threshold=threshold, max_leaf=max_leaf,
                                 first_level=first_level, node_first=b.node_first,
                                 node_count=b.node_count, node_clo=b.node_clo,
                                 node_chi=b.node_chi, node_mode=b.node_mode,
                                 node_chunk_begin=b.node_chunk_begin,
                                 node_chunk_end=b.node_chunk_end, chunks=b.chunks,
                                 chunk_runs=self.chunk_runs, runs=self.runs,
                                 small_nodes=b.small_nodes, small_depth=b.small_depth,
                                 node_odd=b.node_odd)

    def split_level(self, n_level: int, n_chunks: int, odd: int) -> None:
        b, kern, queue, o = self.b, self.b.kern, self.b.queue, self.b.options
        adaptive = o.adaptive_bins
        # This level's data is in buffer `odd`; the scatter fills the other one for the next
        # level (no copy back).
        (idx, lo, hi), (to_idx, to_lo, to_hi) = b.position_buffers(odd)
        n_fresh = int(b.level_host[6])
        runs = {"runs": self.runs, "run_bins": self.run_bins}
        if n_chunks:
            # Slots: this level's runs (below 2 * the previous level's run-binned chunk
            # count), its fresh slots after them, and the 2 per run-binned chunk its
            # partition writes (the level's first level[7] chunks, plan_binned_level).
            n_binned = int(b.level_host[7])
            need = max(2 * self.prev_binned + n_fresh, 2 * n_binned)
            if need > self.slot_capacity:
                self._grow_slots(max(need, 2 * self.slot_capacity), keep=2 * self.prev_binned)
                runs = {"runs": self.runs, "run_bins": self.run_bins}
            if n_fresh:
                # bin_chunks: the bins of the nodes no partition binned (roots and children
                # of index splits).
                kern.bin_chunks(queue, n_chunks, chunks=b.chunks, node_count=b.node_count,
                                adaptive=adaptive, node_clo=b.node_clo, node_chi=b.node_chi,
                                pos_lo=lo, pos_hi=hi, n_chunks=n_chunks, **runs)
            # evaluate_splits: merge each node's runs, prefix scans, arg-min, leaf decision.
            kern.evaluate_splits(queue, n_level, level=b.level, area_scale=b.scale,
                                 c_trav=o.c_trav, c_isect=o.c_isect, max_leaf=o.max_leaf_size,
                                 adaptive=adaptive, node_mode=b.node_mode,
                                 node_axis=b.node_axis, node_plane=b.node_plane,
                                 node_chunk_begin=b.node_chunk_begin,
                                 node_chunk_end=b.node_chunk_end, node_count=b.node_count,
                                 node_lo=b.node_lo, node_hi=b.node_hi, node_clo=b.node_clo,
                                 node_chi=b.node_chi, chunk_runs=self.chunk_runs,
                                 node_n_left=b.node_n_left, split_cen=self.split_cen,
                                 chunks=b.chunks, pos_lo=lo, pos_hi=hi, **runs)
        # allocate_children: children numbered in level order.
        kern.allocate_children(queue, 1, level=b.level, node_mode=b.node_mode,
                               node_left=b.node_left)
        if n_chunks:
            # The stable partition: emit_offsets (each chunk's first left and right position,
            # read off the runs' bins; the children's records), partition_scatter (into the
            # other position buffer, binning the children, with per-chunk child boxes),
            # finish_children (the child boxes).
            kern.emit_offsets(queue, n_level, level=b.level, node_mode=b.node_mode,
                              node_axis=b.node_axis, node_plane=b.node_plane,
                              node_left=b.node_left, node_chunk_begin=b.node_chunk_begin,
                              node_chunk_end=b.node_chunk_end, chunks=b.chunks,
                              chunk_runs=self.chunk_runs, split_cen=self.split_cen,
                              node_first=b.node_first, node_count=b.node_count,
                              node_n_left=b.node_n_left, node_clo=b.node_clo,
                              node_chi=b.node_chi, chunk_left=self.chunk_left, **runs)
            kern.partition_scatter(queue, n_chunks, chunks=b.chunks, n_chunks=n_chunks,
                                   adaptive=adaptive, depth=self.depth,
                                   subtree_threshold=self.threshold, max_leaf=self.max_leaf,
                                   node_mode=b.node_mode, node_axis=b.node_axis,
                                   node_plane=b.node_plane, node_first=b.node_first,
                                   node_left=b.node_left, node_count=b.node_count,
                                   node_n_left=b.node_n_left, node_clo=b.node_clo,
                                   node_chi=b.node_chi, idx=idx, pos_lo=lo, pos_hi=hi,
                                   chunk_left=self.chunk_left, idx_tmp=to_idx, tmp_lo=to_lo,
                                   tmp_hi=to_hi, chunk_boxes=self.chunk_boxes, **runs)
            kern.finish_children(queue, n_level, level=b.level, node_mode=b.node_mode,
                                 node_left=b.node_left, node_chunk_begin=b.node_chunk_begin,
                                 node_chunk_end=b.node_chunk_end, node_lo=b.node_lo,
                                 node_hi=b.node_hi, node_clo=b.node_clo, node_chi=b.node_chi,
                                 chunk_boxes=self.chunk_boxes)
        self.prev_binned = int(b.level_host[7])

    def build_subtrees(self, n_small: int, slot: cl.Buffer, size: cl.Buffer) -> None:
        b, o = self.b, self.b.options
        b.kern.build_subtrees(b.queue, n_small, small_nodes=b.small_nodes,
                              small_depth=b.small_depth, node_odd=b.node_odd,
                              n_small=n_small, area_scale=b.scale, c_trav=o.c_trav,
                              c_isect=o.c_isect, max_leaf=o.max_leaf_size,
                              adaptive=o.adaptive_bins, node_first=b.node_first,
                              node_count=b.node_count, node_lo=b.node_lo, node_hi=b.node_hi,
                              node_clo=b.node_clo, node_chi=b.node_chi, idx_even=b.idx,
                              idx_odd=b.idx_tmp, lo_even=b.prim_lo, hi_even=b.prim_hi,
                              lo_odd=b.tmp_lo, hi_odd=b.tmp_hi, **b.into_nodes(),
                              subtree_slot=slot, subtree_size=size)

    def finish(self, with_small: bool = False) -> None:
        """Bring the indices of leaves made at odd levels (and, ``with_small``, of deferred
        nodes left unbuilt) into buffer 0."""
        b = self.b
        n_level_nodes = int(b.level_host[1])
        b.kern.gather_index(b.queue, n_level_nodes, n_level_nodes=n_level_nodes,
                            with_small=with_small, node_left=b.node_left, node_mode=b.node_mode,
                            node_odd=b.node_odd, node_first=b.node_first,
                            node_count=b.node_count, idx_odd=b.idx_tmp, idx_even=b.idx)

