"""The engine's one entry point: validated triangles in, a finished BVH with statistics out.

``build`` runs the device builder (``builder.py``), then recomputes the statistics in
float64 on the host (``stats.py``) and reports how far the device's float32 sums are from
them. It takes the device as an argument; ``None`` means the process default device.
"""

from __future__ import annotations

import threading
from collections.abc import Collection, Sequence

import numpy as np

from .coordinates import check_device_coordinates
from .device import Device, default_device
from .errors import EmptyMesh, MeshError
from .options import BuildOptions
from .result import BuildResult
from .stats import tree_statistics


def as_triangle_array(triangles: object) -> np.ndarray:
    """(T,3,3) C-contiguous float32 view or copy of ``triangles`` (or its ``.array``),
    checked as the devices need it: every coordinate finite and within the range (the last
    check before any upload; ~2 ms of two reductions for 1M triangles)."""
    array = getattr(triangles, "array", triangles)
    try:
        with np.errstate(over="ignore"):  # a float64 beyond float32 becomes inf: refused below
            array = np.ascontiguousarray(array, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise MeshError(f"triangles must be a (T, 3, 3) array or load_triangles' result, "
                        f"not {type(triangles).__name__} (meshio.load_triangles reads files "
                        f"and meshes)") from exc
    if array.ndim != 3 or array.shape[1:] != (3, 3):
        raise MeshError(f"triangles must have shape (T, 3, 3), got {array.shape}")
    if array.shape[0] == 0:
        raise EmptyMesh("the mesh has no triangles")
    check_device_coordinates(array)
    return array


def index_source_triangles(result: BuildResult, triangles: object) -> None:
    """Make ``prim_index`` name the source's triangles when validation dropped some
    (``Triangles.kept``): a caller indexes its own mesh, dropped triangles included."""
    kept = getattr(triangles, "kept", None)
    if kept is not None:
        result.prim_index = np.ascontiguousarray(kept[result.prim_index], dtype=np.int32)


def on_host(n_triangles: int, options: BuildOptions) -> bool:
    """Tiny binned builds run on the host: launching kernels costs more than the build
    (bench/results/host.md); the output bytes are the same."""
    from .hostbuild import HOST_MAX_TRIANGLES

    return (options.method == "binned"
            and n_triangles <= min(HOST_MAX_TRIANGLES, max(options.subtree_threshold, 1)))


def build(triangles: object, options: BuildOptions | None = None, device: Device | None = None,
          cancel: threading.Event | None = None,
          devices: list[Device] | None = None, statistics: bool = True,
          exclude: Collection[Device] = ()) -> BuildResult:
    """Build the SAH BVH of ``triangles`` (see README, "Options").

    ``options.optimize``: the greedy tree is then optimised on the device (``optimize.py``;
    the first of ``devices``).
    ``device``: one device builds the whole tree (default: the process default device);
    meshes of at most ``hostbuild.HOST_MAX_TRIANGLES`` are built on the host (same bytes).
    ``devices``: a device pool; a mesh of at least ``multidevice.SHARED_MIN_TRIANGLES`` is
    built as the pool's policy says (``multidevice.pool_build``: shared by the pool, or on
    its device with the most compute; the output is the same for a pool of any size),
    smaller ones on the first device; ``exclude``: devices out of rotation that the pool
    would otherwise reach (a failed parent of sub-devices).
    ``statistics=False`` leaves out the float64 host statistics (``finish_statistics``
    adds them later, with the same result): the service sends the tree while they run.
    """
    from .builder import build_on_device

    options = options or BuildOptions()
    array = as_triangle_array(triangles)
    if on_host(array.shape[0], options):
        from .hostbuild import build_on_host

        result = build_on_host(array, options)
    elif devices:
        from .multidevice import pool_build  # the pool's policy: shared, or one device

        result = pool_build(array, options, list(devices), cancel, exclude=exclude)
    else:
        result = build_on_device(array, options, device or default_device(), cancel)
    if options.optimize:
        from .optimize import optimize_on_device

        result = optimize_on_device(result, array, options,
                                    (devices or [device or default_device()])[0], cancel)
    index_source_triangles(result, triangles)
    if options.layout != "bvh2":
        from .collapse import collapse_result

        collapse_result(result, options)
    # Before the host statistics, so that the keys keep one order however they are added.
    result.stats["dropped_triangles"] = int(getattr(triangles, "dropped", 0))
    if statistics:
        finish_statistics(result, options)
    return result


#: Largest mesh a batch takes: the gain falls with size as the device's work outweighs the
#: launches a batch shares (bench/results/batch.md).
BATCH_MAX_TRIANGLES = 16_384
#: Most triangles in one batch, which bounds its buffers and its first job's wait.
BATCH_TOTAL_TRIANGLES = 262_144


def batchable(n_triangles: int, options: BuildOptions) -> bool:
    """Whether a build of ``n_triangles`` gains from sharing its launches with others: a
    device build (not the host path) of a mesh of at most ``BATCH_MAX_TRIANGLES``."""
    return (not on_host(n_triangles, options) and n_triangles <= BATCH_MAX_TRIANGLES
            and not options.optimize  # the optimiser runs tree by tree
            and options.layout == "bvh2")  # and so does the collapse


def build_batch(meshes: Sequence[object], options: BuildOptions | None = None,
                device: Device | None = None,
                cancel: threading.Event | None = None) -> list[BuildResult]:
    """``[build(mesh, options, device) for mesh in meshes]``, with the same bytes (arrays
    and statistics but the timings), built together where that saves launches: meshes of
    one area scale that ``batchable`` admits share one forest build (``batch.py``); the
    others build one by one."""
    from .batch import area_scale_of, build_batch_on_device, root_box

    options = options or BuildOptions()
    device = device or default_device()
    arrays = [as_triangle_array(mesh) for mesh in meshes]
    results: list[BuildResult | None] = [None] * len(arrays)
    boxes: dict[int, np.ndarray] = {}
    groups: dict[float, list[int]] = {}
    for i, array in enumerate(arrays):
        if batchable(array.shape[0], options):
            boxes[i] = root_box(array)
            groups.setdefault(area_scale_of(boxes[i]), []).append(i)
    for members in groups.values():
        if len(members) < 2:
            continue
        trees = build_batch_on_device([arrays[i] for i in members], options, device, cancel,
                                      [boxes[i] for i in members])
        for i, result in zip(members, trees, strict=True):
            index_source_triangles(result, meshes[i])
            result.stats["dropped_triangles"] = int(getattr(meshes[i], "dropped", 0))
            finish_statistics(result, options)
            results[i] = result
    for i, result in enumerate(results):
        if result is None:
            results[i] = build(meshes[i], options, device, cancel)
    return results  # type: ignore[return-value]


def finish_statistics(result: BuildResult, options: BuildOptions,
                      parallel: bool = True) -> None:
    """Add the float64 statistics and the device-vs-host relative error to ``result.stats``.
    ``parallel=False``: on the calling thread only (the same figures)."""
    device_part = result.stats
    host = tree_statistics(result, options, parallel)
    sums = device_part.pop("device_sums", None)
    stats = {**host, **device_part}
    if sums is not None:
        device_cost = (options.c_trav * sums["interior_area_sum"]
                       + options.c_isect * sums["leaf_area_count_sum"])
        stats["sah_cost_device"] = device_cost
        stats["sah_cost_relative_error"] = (abs(device_cost - host["sah_cost"]) / host["sah_cost"]
                                            if host["sah_cost"] > 0 else 0.0)
    result.stats = stats
