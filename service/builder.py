"""The device builder: greedy top-down SAH, breadth-first, every node of a level per launch.

The host only sequences launches and reads one small ``level`` record per level (five
ints: the level's node range, its chunk count, the deferred small nodes); all primitive and
node data stay on the device from the upload to the single download at the end.

One level (kernels in ``kernels/``, one concern per file):

1. ``plan_level``        what each node needs: leaf, deferred small subtree, index split, bins
2. ``bin_chunks``        bin counting of nodes spread over several chunks
3. ``evaluate_splits``   forward/backward prefix scans over the bins, arg-min, leaf decision
4. ``allocate_children`` children numbered in level order (deterministic)
5. ``partition_count``   per-chunk left counts and child boxes
6. ``emit_children``     per-node scan of the chunk counts, child records
7. ``partition_scatter`` + ``copy_back``: the stable partition itself

After the last level, ``build_subtrees`` finishes every deferred small node in one launch,
``place_subtrees``/``relocate_subtrees`` append them, and ``node_sums``/``fold_sums`` reduce
the cost statistics.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import pyopencl as cl

from .device import Device
from .errors import DeviceError
from .options import MAX_DEPTH, SAH_DEPTH_LIMIT, BuildOptions
from .result import BuildResult

#: Primitives per chunk work-item. Big enough that a chunk's private bins are amortised,
#: small enough that the root level of a 70k-triangle mesh still fills both cores.
CHUNK = 1024

_I32 = np.int32
_F32 = np.float32


class BuildCancelled(Exception):
    """The caller set the cancellation event; the build stopped between levels."""


def _kernel_dir() -> str:
    from importlib import resources

    return str(resources.files("clbvh.kernels"))


def compile_options(bins: int) -> str:
    return (f"-I {_kernel_dir()} -DBINS={bins} -DCHUNK={CHUNK} "
            f"-DSAH_DEPTH_LIMIT={SAH_DEPTH_LIMIT} -DMAX_DEPTH={MAX_DEPTH} "
            "-cl-fp32-correctly-rounded-divide-sqrt")


@dataclass
class _Kernels:
    """The build's kernels for one (device, bins) pair, built once and cached."""

    device: Device
    bins: int
    k: dict[str, cl.Kernel] = field(default_factory=dict)

    def __post_init__(self) -> None:
        options = compile_options(self.bins)
        for source, names in _SOURCES.items():
            program = self.device.program(source, options)
            for name in names:
                self.k[name] = getattr(program, name)

    def __getattr__(self, name: str) -> cl.Kernel:
        try:
            return self.__dict__["k"][name]
        except KeyError as exc:
            raise AttributeError(name) from exc


_SOURCES = {
    "bounds.cl": ("primitive_bounds", "root_bounds"),
    "plan.cl": ("plan_level", "allocate_children"),
    "binning.cl": ("bin_chunks",),
    "split.cl": ("evaluate_splits",),
    "partition.cl": ("partition_count", "emit_children", "partition_scatter", "copy_back"),
    "subtree.cl": ("build_subtrees", "place_subtrees", "relocate_subtrees"),
    "stats.cl": ("node_sums", "fold_sums"),
}

_kernel_cache: dict[tuple[int, int], _Kernels] = {}
_kernel_cache_lock = threading.Lock()


def kernels_for(device: Device, bins: int) -> _Kernels:
    key = (id(device), bins)
    with _kernel_cache_lock:
        kernels = _kernel_cache.get(key)
        if kernels is None or kernels.device is not device:
            kernels = _Kernels(device, bins)
            _kernel_cache[key] = kernels
        return kernels


def _area_scale(lo: np.ndarray, hi: np.ndarray) -> float:
    from .twin import area_scale

    return area_scale(lo.astype(np.float64), hi.astype(np.float64))


def build_on_device(triangles: np.ndarray, options: BuildOptions, device: Device,
                    cancel: threading.Event | None = None) -> BuildResult:
    """Build the BVH of validated (T,3,3) float32 triangles on ``device``."""
    if options.method != "binned":
        from .sweep import build_sweep_on_device

        return build_sweep_on_device(triangles, options, device, cancel)
    try:
        return _build_binned(triangles, options, device, cancel)
    except cl.Error as exc:
        raise DeviceError(f"OpenCL error during the build: {exc}", device=device.name) from exc


def _build_binned(triangles: np.ndarray, options: BuildOptions, device: Device,
                  cancel: threading.Event | None) -> BuildResult:
    kern = kernels_for(device, options.bins)
    ctx, queue = device.context, device.queue
    mf = cl.mem_flags
    n_tri = int(triangles.shape[0])
    capacity = 2 * n_tri - 1 if n_tri > 1 else 1
    phases: dict[str, object] = {}

    def buf(nbytes: int) -> cl.Buffer:
        return cl.Buffer(ctx, mf.READ_WRITE, max(int(nbytes), 16))

    def ints(n: int) -> cl.Buffer:
        return buf(4 * n)

    def float4s(n: int) -> cl.Buffer:
        return buf(16 * n)

    t_start = time.perf_counter()
    # Upload, and the buffers that live for the whole build.
    tri = np.ascontiguousarray(triangles, dtype=_F32)
    tri_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=tri)
    prim_lo, prim_hi = float4s(n_tri), float4s(n_tri)
    idx = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=np.arange(n_tri, dtype=_I32))
    idx_tmp = ints(n_tri)
    node_lo, node_hi = float4s(capacity), float4s(capacity)
    node_clo, node_chi = float4s(capacity), float4s(capacity)
    node_first, node_count, node_left = ints(capacity), ints(capacity), ints(capacity)
    node_mode, node_axis, node_plane = ints(capacity), ints(capacity), ints(capacity)
    node_chunk_begin, node_chunk_end, node_n_left = ints(capacity), ints(capacity), ints(capacity)
    small_nodes, small_depth = ints(n_tri), ints(n_tri)
    level_host = np.array([0, 0, 0, 0, 1, 0, 0, 0], dtype=_I32)
    level = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=level_host)
    queue.finish()
    t_uploaded = time.perf_counter()
    phases["upload"] = t_uploaded - t_start

    # Step 1: primitive bounds and the root.
    n_bound_chunks = (n_tri + CHUNK - 1) // CHUNK
    part = float4s(4 * n_bound_chunks)
    kern.primitive_bounds(queue, (n_bound_chunks,), None, tri_buf, _I32(n_tri), prim_lo, prim_hi,
                          part)
    kern.root_bounds(queue, (1,), None, part, _I32(n_bound_chunks), _I32(n_tri), node_lo,
                     node_hi, node_clo, node_chi, node_first, node_count, node_left)
    root_lo = np.empty(4, dtype=_F32)
    root_hi = np.empty(4, dtype=_F32)
    cl.enqueue_copy(queue, root_lo, node_lo, is_blocking=False)
    cl.enqueue_copy(queue, root_hi, node_hi, is_blocking=True)
    scale = _F32(_area_scale(root_lo[:3], root_hi[:3]))
    phases["bounds"] = time.perf_counter() - t_uploaded

    # Per-level chunk buffers, grown on demand (their contents never outlive a level).
    slot_capacity = 2 * n_bound_chunks + 1
    chunk_bins = float4s(slot_capacity * 6 * options.bins)
    chunk_capacity = 0
    chunks = chunk_left = chunk_boxes = None
    max_next_chunks = n_bound_chunks + 1
    threshold = _I32(options.subtree_threshold)
    max_leaf = _I32(options.max_leaf_size)
    c_trav, c_isect = _F32(options.c_trav), _F32(options.c_isect)

    level_seconds: list[float] = []
    depth = 0
    while True:
        t_level = time.perf_counter()
        if cancel is not None and cancel.is_set():
            raise BuildCancelled()
        if max_next_chunks > chunk_capacity:
            chunk_capacity = max(max_next_chunks, 2 * chunk_capacity)
            chunks = buf(16 * chunk_capacity)
            chunk_left = ints(chunk_capacity)
            chunk_boxes = float4s(8 * chunk_capacity)
        # 1. Plan: what each node of the level needs.
        kern.plan_level(queue, (1,), None, level, _I32(depth), threshold, max_leaf, node_first,
                        node_count, node_clo, node_chi, node_mode, node_chunk_begin,
                        node_chunk_end, chunks, small_nodes, small_depth)
        cl.enqueue_copy(queue, level_host, level, is_blocking=True)
        begin, end, n_chunks = int(level_host[0]), int(level_host[1]), int(level_host[2])
        n_level = end - begin
        if n_level == 0:
            break
        if depth >= MAX_DEPTH:  # cannot happen: index splits end every branch before this
            raise DeviceError("tree depth limit exceeded", device=device.name)
        if n_chunks:
            nc = _I32(n_chunks)
            # 2. Bin counting of nodes spread over several chunks.
            kern.bin_chunks(queue, (n_chunks,), None, chunks, node_clo, node_chi, idx, prim_lo,
                            prim_hi, chunk_bins, nc)
            # 3. Split evaluation: prefix scans, arg-min, leaf decision.
            kern.evaluate_splits(queue, (n_level,), None, level, scale, c_trav, c_isect,
                                 max_leaf, node_mode, node_axis, node_plane, node_chunk_begin,
                                 node_chunk_end, node_first, node_count, node_lo, node_hi,
                                 node_clo, node_chi, idx, prim_lo, prim_hi, chunks, chunk_bins)
        # 4. Children numbered in level order.
        kern.allocate_children(queue, (1,), None, level, node_mode, node_left)
        if n_chunks:
            # 5.-7. Stable partition and child records.
            kern.partition_count(queue, (n_chunks,), None, chunks, nc, node_mode, node_axis,
                                 node_plane, node_first, node_count, node_clo, node_chi, idx,
                                 prim_lo, prim_hi, chunk_left, chunk_boxes)
            kern.emit_children(queue, (n_level,), None, level, node_mode, node_left,
                               node_chunk_begin, node_chunk_end, node_first, node_count,
                               node_lo, node_hi, node_clo, node_chi, node_n_left, chunk_left,
                               chunk_boxes)
            kern.partition_scatter(queue, (n_chunks,), None, chunks, nc, node_mode, node_axis,
                                   node_plane, node_first, node_left, node_count, node_n_left,
                                   node_clo, node_chi, idx, prim_lo, prim_hi, chunk_left, idx_tmp)
            kern.copy_back(queue, (n_chunks,), None, chunks, nc, node_mode, idx_tmp, idx)
        # Next level: at most two children per splitting node, each at most its parent's
        # chunks plus one.
        max_next_chunks = n_bound_chunks + 2 * n_chunks + 1
        depth += 1
        level_seconds.append(time.perf_counter() - t_level)
    n_level_nodes = int(level_host[1])  # the last (empty) level starts at the node count
    n_small = int(level_host[3])

    # Small subtrees: all deferred nodes in one launch, then appended after the level nodes.
    t_sub = time.perf_counter()
    n_nodes = n_level_nodes
    if n_small:
        t_lo, t_hi = float4s(2 * n_tri), float4s(2 * n_tri)
        t_first, t_count, t_left = ints(2 * n_tri), ints(2 * n_tri), ints(2 * n_tri)
        subtree_size, subtree_offset = ints(n_small), ints(n_small)
        ns = _I32(n_small)
        kern.build_subtrees(queue, (n_small,), None, small_nodes, small_depth, ns, scale, c_trav,
                            c_isect, max_leaf, node_first, node_count, node_lo, node_hi, idx,
                            idx_tmp, prim_lo, prim_hi, t_lo, t_hi, t_first, t_count, t_left,
                            subtree_size)
        kern.place_subtrees(queue, (1,), None, level, ns, _I32(n_level_nodes), subtree_size,
                            subtree_offset)
        kern.relocate_subtrees(queue, (n_small,), None, small_nodes, ns, subtree_size,
                               subtree_offset, t_lo, t_hi, t_first, t_count, t_left, node_lo,
                               node_hi, node_first, node_count, node_left)
        cl.enqueue_copy(queue, level_host, level, is_blocking=True)
        n_nodes = int(level_host[5])
    phases["subtrees"] = time.perf_counter() - t_sub

    # Statistics on the device.
    n_sum_chunks = (n_nodes + CHUNK - 1) // CHUNK
    partial = buf(8 * n_sum_chunks)
    kern.node_sums(queue, (n_sum_chunks,), None, _I32(n_nodes), scale, node_lo, node_hi,
                   node_left, node_count, partial)
    kern.fold_sums(queue, (1,), None, _I32(n_sum_chunks), partial)

    # The one download.
    t_down = time.perf_counter()
    lo4 = np.empty((n_nodes, 4), dtype=_F32)
    hi4 = np.empty((n_nodes, 4), dtype=_F32)
    left = np.empty(n_nodes, dtype=_I32)
    first = np.empty(n_nodes, dtype=_I32)
    count = np.empty(n_nodes, dtype=_I32)
    prim_index = np.empty(n_tri, dtype=_I32)
    sums = np.empty(2, dtype=_F32)
    for host, dev in ((lo4, node_lo), (hi4, node_hi), (left, node_left), (first, node_first),
                      (count, node_count), (prim_index, idx), (sums, partial)):
        cl.enqueue_copy(queue, host, dev, is_blocking=False)
    queue.finish()
    t_end = time.perf_counter()
    phases["download"] = t_end - t_down
    phases["levels"] = level_seconds

    right = np.where(left >= 0, left + 1, -1).astype(_I32)
    result = BuildResult(node_min=np.ascontiguousarray(lo4[:, :3]),
                         node_max=np.ascontiguousarray(hi4[:, :3]), left=left, right=right,
                         first=first, count=count, prim_index=prim_index)
    root_area = float(_half_area32(lo4[0], hi4[0], scale))
    device_stats = {
        "interior_area_sum": float(sums[0]) / root_area if root_area > 0 else math.nan,
        "leaf_area_count_sum": float(sums[1]) / root_area if root_area > 0 else math.nan,
    }
    result.stats = {
        "build_seconds": t_end - t_start,
        "phase_seconds": phases,
        "levels": len(level_seconds),
        "small_subtrees": n_small,
        "device": device.name,
        "device_sums": device_stats,
    }
    return result


def _half_area32(lo: np.ndarray, hi: np.ndarray, scale: np.float32) -> np.float32:
    d = np.maximum((hi[:3] - lo[:3]) * scale, _F32(0))
    return d[0] * d[1] + d[1] * d[2] + d[2] * d[0]
