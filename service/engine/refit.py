"""Refit: new bounds for a built tree whose triangles moved, bottom-up, without rebuilding.

The topology (``left``, ``first``, ``count``, ``prim_index``) stays; only ``node_min`` and
``node_max`` are recomputed from new vertex positions of the same triangles, in the same
order. On the device (``kernels/refit.cl``): one launch computes every leaf's box from its
triangles, then one launch per tree level, deepest first, makes each interior box the union
of its two children's. ``refit_numpy`` is the twin, equal bit for bit.

Every box is an exact min/max union (on order keys, see ``kernels/refit.cl``), so the result
keeps the builder's guarantee: conservative bounds by exact float32 comparison, and the
same boxes as the build when the positions are the original ones (up to the sign of a zero
coordinate where a box touches both -0.0 and +0.0: keys order -0.0 below +0.0, the
builder's ``fmin`` returns either).

A refit tree keeps the build's split structure, which gets worse as the motion departs
from the positions the tree was built for; :func:`refit_statistics` reports its SAH cost
next to the build's so the caller can tell when a rebuild is due.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
from clbvh.client.protocol import RAW_TRIANGLE_BYTES

from .coordinates import check_device_coordinates
from .device import Device
from .errors import DeviceError, MeshError
from .options import BuildOptions
from .result import BuildResult
from .topology import RefitPlan, Topology, plan_refit

#: Leaves, or interior nodes of a level, per work-item.
CHUNK = 64

_I32 = np.int32

__all__ = ["RefitPlan", "Topology", "TopologyMismatch", "plan_refit", "refit_numpy",
           "refit_on_device", "refit_statistics"]


class TopologyMismatch(MeshError):
    """A refit body whose triangle count is not the tree's (HTTP 400)."""

    kind = "topology_mismatch"

    @classmethod
    def of(cls, tree_id: str, expected: int, nbytes: int) -> TopologyMismatch:
        """The refusal of ``nbytes`` of body for tree ``tree_id`` of ``expected`` triangles."""
        whole = nbytes % RAW_TRIANGLE_BYTES == 0
        got = (f"{nbytes // RAW_TRIANGLE_BYTES} triangles ({nbytes} bytes)" if whole else
               f"{nbytes} bytes, not a whole number of {RAW_TRIANGLE_BYTES}-byte triangles")
        return cls(f"tree {tree_id} was built over {expected} triangles "
                   f"({RAW_TRIANGLE_BYTES * expected} bytes of raw triangles); the refit "
                   f"body has {got}: a refit takes new positions of the same triangles, "
                   "in the build's order", tree_id=tree_id, expected_triangles=expected,
                   triangles=nbytes // RAW_TRIANGLE_BYTES if whole else None, bytes=nbytes)


# ------------------------------------------------------------------------------ order keys


def order_keys(values: np.ndarray) -> np.ndarray:
    """The int32 order keys of float32 values (``kernels/refit.cl``): min/max of keys is
    min/max of the floats, exactly, with -0.0 below +0.0."""
    bits = np.ascontiguousarray(values, dtype=np.float32).view(_I32)
    return bits ^ ((bits >> 31) & _I32(0x7FFFFFFF))


def from_order_keys(keys: np.ndarray) -> np.ndarray:
    """The float32 values of order keys (the key map is its own inverse)."""
    keys = np.ascontiguousarray(keys, dtype=_I32)
    return (keys ^ ((keys >> 31) & _I32(0x7FFFFFFF))).view(np.float32)


# ------------------------------------------------------------------------------ the twin


def refit_numpy(topology: Topology, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(node_min, node_max), (N, 3) float32, of ``topology`` over ``triangles`` (T, 3, 3):
    the device refit's twin, equal to it bit for bit."""
    tri = _check_triangles(topology, triangles)
    plan = topology.plan
    keys = order_keys(tri).reshape(-1, 3, 3)
    tri_lo, tri_hi = keys.min(axis=1), keys.max(axis=1)  # (T, 3) per-triangle boxes
    n = topology.node_count
    node_lo = np.empty((n, 3), dtype=_I32)
    node_hi = np.empty((n, 3), dtype=_I32)
    # Leaves tile prim_index: in order of ``first`` they are consecutive segments.
    leaves = plan.leaves[np.argsort(topology.first[plan.leaves], kind="stable")]
    starts = topology.first[leaves].astype(np.int64)
    slot_lo, slot_hi = tri_lo[topology.prim_index], tri_hi[topology.prim_index]
    node_lo[leaves] = np.minimum.reduceat(slot_lo, starts, axis=0)
    node_hi[leaves] = np.maximum.reduceat(slot_hi, starts, axis=0)
    for begin, end in zip(plan.levels[:-1], plan.levels[1:], strict=True):
        nodes = plan.order[begin:end]
        kids = topology.left[nodes]
        node_lo[nodes] = np.minimum(node_lo[kids], node_lo[kids + 1])
        node_hi[nodes] = np.maximum(node_hi[kids], node_hi[kids + 1])
    return from_order_keys(node_lo), from_order_keys(node_hi)


def _check_triangles(topology: Topology, triangles: np.ndarray) -> np.ndarray:
    tri = np.ascontiguousarray(triangles, dtype=np.float32)
    if tri.ndim != 3 or tri.shape[1:] != (3, 3):
        raise ValueError(f"triangles must have shape (T, 3, 3), got {tri.shape}")
    if tri.shape[0] != topology.triangle_count:
        raise ValueError(f"the tree has {topology.triangle_count} triangles, "
                         f"got {tri.shape[0]}")
    tri = topology.blank_unreferenced(tri)
    check_device_coordinates(tri)
    return tri


# ------------------------------------------------------------------------------ the device


@dataclass
class RefitOutput:
    node_min: np.ndarray
    node_max: np.ndarray
    #: Device wall time, upload to download (like a build's ``build_seconds``).
    seconds: float
    phase_seconds: dict[str, float]
    device: str
    #: Kernel launches: one for the leaves, one per level of interior nodes.
    launches: int


class _DeviceQueue:
    """A refit queue of its own per device (refits do not wait behind, nor block, the
    build queue's commands) and a lock: one refit at a time per device."""

    def __init__(self, device: Device) -> None:
        import pyopencl as cl

        self.device = device
        self.queue = cl.CommandQueue(device.context)
        self.lock = threading.Lock()


_device_queues: dict[int, _DeviceQueue] = {}
_device_queues_lock = threading.Lock()


def _queue_of(device: Device) -> _DeviceQueue:
    with _device_queues_lock:
        known = _device_queues.get(id(device))
        if known is None or known.device is not device:
            known = _device_queues[id(device)] = _DeviceQueue(device)
        return known


def refit_on_device(topology: Topology, triangles: np.ndarray, device: Device) -> RefitOutput:
    """Refit ``topology`` over ``triangles`` on ``device`` (``kernels/refit.cl``)."""
    import pyopencl as cl

    from .programs import kernels_of

    tri = _check_triangles(topology, triangles)
    plan = topology.plan
    kernels = kernels_of(device, "refit.cl", f"-DCHUNK={CHUNK}")
    target = _queue_of(device)
    n = topology.node_count
    node_lo = np.empty((n, 3), dtype=_I32)
    node_hi = np.empty((n, 3), dtype=_I32)
    try:
        with target.lock:
            queue, ctx, mf = target.queue, device.context, cl.mem_flags
            started = time.perf_counter()
            # CL_MEM_USE_HOST_PTR: a CPU device works on the host arrays in place, so there
            # is no upload copy (PoCL: ~25 ms for a 1M-triangle refit) and no download copy;
            # the boxes are read through a map, which makes them coherent by the spec.
            keep: list[np.ndarray] = []

            def wrap(array: np.ndarray, flags: int) -> cl.Buffer:
                host = array if array.nbytes else np.zeros(4, _I32)
                keep.append(host)
                return cl.Buffer(ctx, flags | mf.USE_HOST_PTR, hostbuf=host)

            def upload(array: np.ndarray) -> cl.Buffer:
                return wrap(array, mf.READ_ONLY)

            tri_buf = upload(tri)
            prim_buf, first_buf = upload(topology.prim_index), upload(topology.first)
            count_buf, left_buf = upload(topology.count), upload(topology.left)
            leaves_buf, order_buf = upload(plan.leaves), upload(plan.order)
            lo_buf = wrap(node_lo, mf.READ_WRITE)
            hi_buf = wrap(node_hi, mf.READ_WRITE)
            queue.finish()
            uploaded = time.perf_counter()

            n_leaves = int(plan.leaves.shape[0])
            kernels.refit_leaves(queue, _chunks(n_leaves), n_leaves=n_leaves, leaves=leaves_buf,
                                 first=first_buf, count=count_buf, prim_index=prim_buf,
                                 tri=tri_buf, node_lo=lo_buf, node_hi=hi_buf)
            queue.finish()
            leaves_done = time.perf_counter()
            for begin, end in zip(plan.levels[:-1], plan.levels[1:], strict=True):
                kernels.refit_interior(queue, _chunks(int(end - begin)), begin=begin, end=end,
                                       order=order_buf, left=left_buf, node_lo=lo_buf,
                                       node_hi=hi_buf)
            queue.finish()
            interior_done = time.perf_counter()

            maps = [cl.enqueue_map_buffer(queue, buf, cl.map_flags.READ, 0, host.shape,
                                          host.dtype, is_blocking=True)[0]
                    for buf, host in ((lo_buf, node_lo), (hi_buf, node_hi))]
            finished = time.perf_counter()
            node_min, node_max = (from_order_keys(m) for m in maps)  # new arrays
            for mapped in maps:
                mapped.base.release(queue)
            queue.finish()
    except cl.Error as exc:
        raise DeviceError(f"OpenCL error during the refit: {exc}", device=device.name) from exc
    phases = {"upload": uploaded - started, "leaves": leaves_done - uploaded,
              "interior": interior_done - leaves_done, "download": finished - interior_done}
    return RefitOutput(node_min=node_min, node_max=node_max,
                       seconds=finished - started, phase_seconds=phases, device=device.name,
                       launches=int(plan.levels.shape[0]))


def _chunks(n: int) -> int:
    return max(1, (n + CHUNK - 1) // CHUNK)


# ------------------------------------------------------------------------------ statistics

#: Statistics of ``stats.tree_statistics`` that depend on the topology alone: a refit tree
#: has the build's values.
TOPOLOGY_KEYS = ("node_count", "leaf_count", "max_depth", "mean_leaf_depth", "leaf_size_min",
                 "leaf_size_mean", "leaf_size_max", "leaf_size_histogram", "triangles")


def refit_statistics(result: BuildResult, options: BuildOptions,
                     build_stats: dict[str, object],
                     output: RefitOutput | None = None) -> dict[str, object]:
    """The refit tree's statistics (the keys of ``stats.tree_statistics``, equal to what it
    computes) plus ``build_sah_cost``, the cost of the build the tree came from, and
    ``sah_cost_ratio`` = ``sah_cost / build_sah_cost`` (1 at the original positions; the
    higher, the more a rebuild would pay).

    The topology statistics are copied from ``build_stats`` when it has them all, else
    recomputed."""
    from .stats import cost_statistics, tree_statistics

    if all(key in build_stats for key in TOPOLOGY_KEYS):
        stats: dict[str, object] = {**cost_statistics(result, options),
                                    **{key: build_stats[key] for key in TOPOLOGY_KEYS},
                                    "options": options.to_dict()}
    else:
        stats = tree_statistics(result, options)
    cost = float(stats["sah_cost"])  # type: ignore[arg-type]
    build_cost = float(build_stats["sah_cost"])  # type: ignore[arg-type]
    stats["refit"] = True
    stats["build_sah_cost"] = build_cost
    stats["sah_cost_ratio"] = cost / build_cost if build_cost > 0 else 1.0
    if output is not None:
        stats["refit_seconds"] = output.seconds
        stats["phase_seconds"] = output.phase_seconds
        stats["refit_launches"] = output.launches
        stats["device"] = output.device
    return stats
