"""Closest-hit ray queries on an OpenCL device (kernel: ``kernels/raycast.cl``).

The float64 twin of the kernel, and the brute-force reference, live in
:mod:`clbvh.client.intersect`; the results have the same keys:

* ``t`` float64 (R,): distance along the ray (in units of ``|direction|``), ``inf`` for a miss;
* ``prim`` int32 (R,): the index into ``triangles`` of the triangle hit, -1 for a miss;
* ``node_visits`` (R,): nodes whose box was tested; ``tri_tests`` (R,): triangle tests.

The device works in float32: origins and directions are rounded to float32 before the
launch (the float64 twin sees the unrounded rays, so feed float32-representable rays when
comparing the two ray by ray). It traces in a frame scaled by a power of two from the root
box (``frame_scale``, see kernels/raycast.cl), so 1e-25 and 2^99 scenes keep the edge
functions inside float32's range; ``t`` comes back divided by that power of two, exactly.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from .device import Device, cl, default_device
from .errors import DeviceError
from .geometry import frame_scale
from .options import MAX_DEPTH
from .result import ARRAY_NAMES

__all__ = ["PROGRAM_OPTIONS", "closest_hit_device"]

#: Build options of raycast.cl: correctly rounded division keeps the slab test's gamma(3)
#: error bound valid; STACK_SIZE covers the engine's depth cap.
PROGRAM_OPTIONS = f"-cl-fp32-correctly-rounded-divide-sqrt -DSTACK_SIZE={MAX_DEPTH}"


def _node_arrays(result_or_arrays: object) -> dict[str, np.ndarray]:
    """The seven node arrays of a BuildResult, a BVH-like object or a mapping."""
    if isinstance(result_or_arrays, Mapping):
        return {name: np.asarray(result_or_arrays[name]) for name in ARRAY_NAMES}
    return {name: np.asarray(getattr(result_or_arrays, name)) for name in ARRAY_NAMES}


def closest_hit_device(result_or_arrays: object, triangles: np.ndarray, origins: np.ndarray,
                       directions: np.ndarray, device: Device | None = None,
                       t_max: float | np.ndarray = np.inf) -> dict[str, np.ndarray]:
    """Closest hit of each ray (origins, directions: (R, 3)) against the BVH's triangles.

    ``result_or_arrays`` is a :class:`~clbvh.service.engine.result.BuildResult` or anything with the
    seven node arrays as attributes or keys; ``triangles`` (T, 3, 3) are the triangles the
    tree was built over (``prim_index`` refers to them). Hits count for ``0 < t < t_max``.
    """
    device = device or default_device()
    arrays = _node_arrays(result_or_arrays)
    tris = np.ascontiguousarray(triangles, dtype=np.float32).reshape(-1, 3, 3)
    o = np.ascontiguousarray(origins, dtype=np.float32).reshape(-1, 3)
    d = np.ascontiguousarray(directions, dtype=np.float32).reshape(-1, 3)
    if o.shape != d.shape:
        raise ValueError(f"origins {o.shape} and directions {d.shape} differ")
    n_rays = o.shape[0]
    n_nodes = arrays["left"].shape[0]
    out = {
        "t": np.full(n_rays, np.inf),
        "prim": np.full(n_rays, -1, dtype=np.int32),
        "node_visits": np.zeros(n_rays, dtype=np.int32),
        "tri_tests": np.zeros(n_rays, dtype=np.int32),
    }
    # Step 1: nothing to trace. A ray with no tree around it misses without visits.
    if n_rays == 0 or n_nodes == 0:
        return out
    if arrays["prim_index"].size and int(arrays["prim_index"].max()) >= tris.shape[0]:
        raise ValueError("prim_index refers to more triangles than were given")
    t_max_arr = np.ascontiguousarray(np.broadcast_to(np.asarray(t_max, np.float32), (n_rays,)))
    # The kernel's frame: positions times this power of two (the float32 twin's, from the
    # same float32 root box).
    scale = frame_scale(np.asarray(arrays["node_min"], np.float32).reshape(-1, 3)[0],
                        np.asarray(arrays["node_max"], np.float32).reshape(-1, 3)[0])

    # Step 2: upload the tree, the triangles and the rays.
    mf = cl.mem_flags
    ctx, queue = device.context, device.queue

    def upload(array: np.ndarray, dtype: type) -> object:
        host = np.ascontiguousarray(array, dtype=dtype)
        if host.size == 0:  # OpenCL buffers cannot be empty
            host = np.zeros(1, dtype=dtype)
        return cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=host)

    inputs = [
        upload(arrays["node_min"], np.float32), upload(arrays["node_max"], np.float32),
        upload(arrays["left"], np.int32), upload(arrays["right"], np.int32),
        upload(arrays["first"], np.int32), upload(arrays["count"], np.int32),
        upload(arrays["prim_index"], np.int32), upload(tris, np.float32),
        upload(o, np.float32), upload(d, np.float32), upload(t_max_arr, np.float32),
    ]
    t32 = np.empty(n_rays, dtype=np.float32)
    status = np.empty(n_rays, dtype=np.int32)
    outputs = [t32, out["prim"], out["node_visits"], out["tri_tests"], status]
    out_bufs = [cl.Buffer(ctx, mf.WRITE_ONLY, a.nbytes) for a in outputs]

    # Step 3: one work-item per ray.
    program = device.program("raycast.cl", PROGRAM_OPTIONS)
    # A fresh kernel object per call: kernel arguments are state, calls may be concurrent.
    kernel = cl.Kernel(program, "closest_hit")
    try:
        kernel(queue, (n_rays,), None, *inputs, np.float32(scale), np.int32(n_rays),
               *out_bufs)
        for host, buf in zip(outputs, out_bufs, strict=True):
            cl.enqueue_copy(queue, host, buf)
        queue.finish()
    except cl.Error as exc:
        raise DeviceError(f"raycast kernel failed: {exc}", device=device.name) from exc

    if status.any():
        raise DeviceError(f"BVH deeper than the ray stack ({MAX_DEPTH} entries) for "
                          f"{int(np.count_nonzero(status))} rays", device=device.name)
    # Out of the frame: a division by a power of two, exact in float64.
    out["t"] = t32.astype(np.float64) / scale
    return out
