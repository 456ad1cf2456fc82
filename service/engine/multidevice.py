"""Large builds through a device pool: which device(s) build them, and the shared build.

**Policy** (:func:`pool_plan`, :func:`pool_build`, what ``engine.build(devices=pool)`` runs).
A mesh of at least ``SHARED_MIN_TRIANGLES`` is *shared* (below) only when the pool has more
compute than its best single device can use, i.e. when some device brings its own cores (a
GPU, an accelerator). CPU devices of one host share the host's cores: sub-devices partition
one device's compute units, and PoCL's pthread devices of a process share one scheduler over
the same cores. There a shared build can at best equal one device with all the cores and
pays the stitch on top (bench/results/multidevice.md), so the pool builds the mesh
*unshared* on the device with the most compute: for a pool of sub-devices their parent
(``Device.parent``, all their cores), otherwise the device with the most compute units
(ties: pool order, the scheduler's device first). That is exactly the build a one-device
service makes (``engine.build(tri, device=...)``), so on a host of CPU devices 1, 2 or 4
devices give byte-identical arrays. ``CLBVH_SHARE`` (or :data:`SHARE`, or ``share=``)
overrides the policy: ``always`` shares whatever the pool, ``never`` never shares.
A failure of the chosen device (``DeviceError``) is reported (``stats["device_failures"]``)
and the build is redone unshared on the next candidate (the other devices by compute
units): same bytes.

**Shared build** (:func:`shared_build`):

1. Top phase (one device): the usual level loop, but every node of at most
   ``share_threshold(T)`` primitives is deferred instead of built: these are the tasks.
2. Tasks go to the devices by primitive count (longest first, each to the least-loaded
   device); each device builds its tasks together as one *forest* (several roots in one
   level loop), with the whole mesh's area scale, so each task's subtree is exactly the one
   the same rules give it anywhere.
3. Stitch: the top nodes, then every task's subtree in task order, indices remapped.

A subtree's nodes keep their relative order inside a forest whatever else shares it (level
order is kept per tree, small subtrees follow in plan order), so the stitched arrays do not
depend on how the tasks were grouped: 1, 2 or 4 devices give byte-identical output.
The decomposition depends only on the mesh and options: a pool that shares does so for
every build of at least ``SHARED_MIN_TRIANGLES``, including a pool of one. Its node order
differs from the unshared build's (same decisions, same SAH cost).

Device failures: a :class:`DeviceError` (an OpenCL error, a program that fails to build, a
device out of resources) in any phase drops that device from the rest of the build
(logged, listed in ``stats["device_failures"]``, or in the ``failures`` of the
``DeviceError`` when the build fails) and its share is redone on another device of the
pool: the top levels and the cost sums on the next one, a failed forest group on the one
with the least work queued. A group's subtrees do not depend on the device that builds
them, so the output stays byte-identical. Only when no device of the pool is left does the
build fail. Which devices are in rotation is the caller's (the scheduler's): it passes the
devices a pool may use, and ``exclude`` for those a pool would otherwise reach (a failed
parent of sub-devices).
Each device builds its groups one after another (one thread per device): pyopencl kernel
objects are shared per device and are not safe to launch from two threads at once.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Collection
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import pyopencl as cl

from .builder import (
    BuildCancelled,
    DeviceBuild,
    Forest,
    build_on_device,
    device_cost_sums,
    forest_trees,
    level_method,
)
from .device import Device
from .errors import DeviceError, OptionError
from .options import BuildOptions
from .result import BuildResult

_I32 = np.int32

log = logging.getLogger("clbvh.multidevice")

_T = TypeVar("_T")

#: Smallest mesh that takes the whole pool (``pool_plan`` decides: one device with all the
#: cores, or shared); smaller ones build on the pool's first device (launch overheads win).
SHARED_MIN_TRIANGLES = 262_144

#: Tasks per mesh, roughly: a node becomes a task at T / TASK_DIVISOR primitives or fewer,
#: giving 30-100 tasks, enough to balance 2-8 devices by primitive count.
TASK_DIVISOR = 64


#: The sharing policy: ``"auto"`` (share only across devices with their own cores),
#: ``"always"`` or ``"never"``; ``None`` reads ``CLBVH_SHARE`` (default ``auto``).
SHARE: str | None = None
SHARE_MODES = ("auto", "always", "never")


def share_mode(share: str | None = None) -> str:
    """``share``, else :data:`SHARE`, else ``$CLBVH_SHARE``, else ``auto`` (validated)."""
    mode = share if share is not None else SHARE
    if mode is None:
        mode = os.environ.get("CLBVH_SHARE", "") or "auto"
    mode = mode.strip().lower()
    if mode not in SHARE_MODES:
        raise OptionError(f"CLBVH_SHARE must be one of {', '.join(SHARE_MODES)}: {mode!r}",
                          option="share")
    return mode


@dataclass(frozen=True)
class PoolPlan:
    """How a pool builds a large mesh: ``shared`` over ``devices``, or unshared on the
    first healthy one of ``devices`` (the others: fallbacks, in order)."""

    shared: bool
    devices: list[Device]
    reason: str


def pool_plan(devices: list[Device], share: str | None = None,
              exclude: Collection[Device] = ()) -> PoolPlan:
    """The policy of the module docstring for ``devices`` (none of ``exclude``)."""
    mode = share_mode(share)
    healthy = [d for d in devices if not _among(d, exclude)]
    if not healthy:
        raise DeviceError("no healthy device in the pool")
    if mode == "always":
        return PoolPlan(True, healthy, "sharing forced (CLBVH_SHARE=always)")
    if mode == "auto" and not all(d.host_cores for d in healthy):
        return PoolPlan(True, healthy, "devices with their own cores")
    # Parents first (each once, if healthy): they hold all their sub-devices' cores.
    candidates: list[Device] = []
    for device in healthy:
        parent = device.parent
        if parent is not None and not _among(parent, (*exclude, *candidates)):
            candidates.append(parent)
    candidates += healthy
    candidates.sort(key=lambda d: -d.compute_units)  # stable: pool order among equals
    reason = ("sharing disabled (CLBVH_SHARE=never)" if mode == "never" else
              "CPU devices share the host's cores: the device with the most builds alone")
    return PoolPlan(False, candidates, reason)


def _among(device: Device, devices: Collection[Device]) -> bool:
    """Whether ``device`` is one of ``devices`` (by identity: devices are not values)."""
    return any(device is other for other in devices)


def pool_build(triangles: np.ndarray, options: BuildOptions, devices: list[Device],
               cancel: threading.Event | None = None, share: str | None = None,
               exclude: Collection[Device] = ()) -> BuildResult:
    """Build with a device pool (``engine.build(devices=...)``): a mesh below
    ``SHARED_MIN_TRIANGLES`` on the pool's first device; a larger one as
    :func:`pool_plan` says, shared or on one device with failover. ``exclude``: devices
    out of rotation that the pool would otherwise reach (a parent of sub-devices)."""
    if triangles.shape[0] < SHARED_MIN_TRIANGLES:
        return build_on_device(triangles, options, devices[0], cancel)
    plan = pool_plan(devices, share, exclude)
    if plan.shared:
        result = shared_build(triangles, options, plan.devices, cancel)
    else:
        result = whole_build(triangles, options, plan.devices, cancel)
    result.stats["pool_policy"] = plan.reason
    return result


def whole_build(triangles: np.ndarray, options: BuildOptions, candidates: list[Device],
                cancel: threading.Event | None = None) -> BuildResult:
    """The unshared build (``build_on_device``) on the first candidate; a device that
    fails is reported and the next one builds (same bytes)."""
    pool = _Pool(candidates)
    device, result = pool.run("whole", lambda d: build_on_device(triangles, options, d,
                                                                 cancel))
    result.stats.update({"devices_used": 1, "pool_device": device.index,
                         "device_failures": list(pool.failures)})
    return result


def share_threshold(n_triangles: int, options: BuildOptions) -> int:
    return max(n_triangles // TASK_DIVISOR, options.subtree_threshold)


def assign_tasks(counts: np.ndarray, n_devices: int) -> list[list[int]]:
    """Longest task first to the device with the fewest primitives (ties: lowest index);
    each device's tasks in task order."""
    load = [0] * n_devices
    groups: list[list[int]] = [[] for _ in range(n_devices)]
    for task in sorted(range(len(counts)), key=lambda k: (-int(counts[k]), k)):
        target = min(range(n_devices), key=lambda d: (load[d], d))
        load[target] += int(counts[task])
        groups[target].append(task)
    return [sorted(group) for group in groups]


class _Pool:
    """The devices of one pool build (shared or whole) and the failures met on the way."""

    def __init__(self, devices: list[Device]) -> None:
        self.devices = list(devices)
        if not self.devices:
            raise DeviceError("no healthy device in the pool")
        self.failures: list[dict[str, object]] = []
        self._failed: set[int] = set()
        self._lock = threading.Lock()

    def healthy(self, among: list[Device] | None = None) -> list[Device]:
        """The devices (of ``among``, default the pool) that have not failed in this build."""
        return [d for d in (self.devices if among is None else among)
                if id(d) not in self._failed]

    def fail(self, device: Device, exc: DeviceError, phase: str) -> None:
        """Drop ``device`` from this build (once) and record why, for the caller."""
        with self._lock:
            if id(device) in self._failed:
                return
            self._failed.add(id(device))
            self.failures.append({"index": device.index, "name": device.name,
                                  "phase": phase, "error": exc.message})
        log.error("device %s (%s) failed in the %s phase of a pool build: %s", device.index,
                  device.name, phase, exc.message)

    def run(self, phase: str, work: Callable[[Device], _T]) -> tuple[Device, _T]:
        """``work(device)`` on the first healthy device, then the next ones while they fail."""
        last: DeviceError | None = None
        while True:
            healthy = self.healthy()
            if not healthy:
                raise DeviceError(f"no healthy device left for the {phase} phase of a pool "
                                  f"build: {last.message if last else 'none given'}",
                                  failures=list(self.failures)) from last
            device = healthy[0]
            try:
                return device, work(device)
            except cl.Error as exc:
                last = DeviceError(f"OpenCL error in the {phase} phase of a pool build: "
                                   f"{exc}", device=device.name)
            except DeviceError as exc:
                last = exc
            self.fail(device, last, phase)
            log.warning("redoing the %s phase of a pool build on another device", phase)


def shared_build(triangles: np.ndarray, options: BuildOptions, devices: list[Device],
                 cancel: threading.Event | None = None) -> BuildResult:
    """Build one BVH with all ``devices`` (see the module docstring)."""
    t_start = time.perf_counter()
    n_tri = int(triangles.shape[0])
    pool = _Pool(devices)

    def top_phase(device: Device) -> tuple[BuildResult, np.ndarray, np.ndarray, float, float]:
        with DeviceBuild(triangles, options, device) as build:
            build.run_levels(level_method(build, triangles), cancel,
                             defer_threshold=share_threshold(n_tri, options))
            return (*build.finish_top(), float(build.scale), build.root_area)

    lead, (top, deferred, depths, scale, root_area) = pool.run("top", top_phase)
    t_top = time.perf_counter()

    task_first = top.first[deferred].astype(np.int64)
    task_count = top.count[deferred].astype(np.int64)
    depth_offset = int(depths.max()) if depths.size else 0
    # The lead first: it is the device the caller chose to start on.
    order = [lead, *(d for d in pool.healthy() if d is not lead)]
    assignment = [(order[d], g) for d, g in enumerate(assign_tasks(task_count, len(order)))
                  if g]

    def build_group(device: Device, group: list[int]) -> BuildResult:
        if not pool.healthy([device]):  # failed while this group waited behind another
            raise DeviceError("the device was taken out of rotation", device=device.name)
        positions = np.concatenate([top.prim_index[task_first[k]:task_first[k] + task_count[k]]
                                    for k in group]).astype(_I32)
        counts = task_count[group]
        roots = np.stack([np.cumsum(counts) - counts, counts], axis=1).astype(_I32)
        forest = Forest(order=positions, roots=roots, scale=scale, root_area=root_area)
        try:
            with DeviceBuild(triangles, options, device, forest) as build:
                build.run_levels(level_method(build, triangles), cancel,
                                 depth_offset=depth_offset)
                return build.finish()
        except cl.Error as exc:
            raise DeviceError(f"OpenCL error in a shared build: {exc}",
                              device=device.name) from exc

    parts = _build_groups(pool, order, assignment, build_group)
    if cancel is not None and cancel.is_set():
        raise BuildCancelled()
    t_forests = time.perf_counter()

    result = stitch(top, deferred, task_first, parts)
    _, sums = pool.run("sums", lambda d: device_cost_sums(result, d, options, scale, root_area))
    result.stats = {
        "device_sums": sums,
        "build_seconds": time.perf_counter() - t_start,
        "phase_seconds": {"top": t_top - t_start, "forests": t_forests - t_top,
                          "stitch": time.perf_counter() - t_forests,
                          "top_levels": top.stats["phase_seconds"]["levels"]},
        "levels": top.stats["levels"],
        "shared_tasks": len(deferred),
        "devices_used": len(assignment),
        "device": ", ".join(sorted({d.name for d in pool.devices})),
        "device_failures": list(pool.failures),
    }
    return result


def _build_groups(pool: _Pool, devices: list[Device],
                  assignment: list[tuple[Device, list[int]]],
                  build_group: Callable[[Device, list[int]], BuildResult]
                  ) -> list[tuple[list[int], BuildResult]]:
    """Each group on its device, one thread per device (a device's groups run one after
    another); a group whose device fails goes to the healthy device of ``devices`` with the
    fewest groups outstanding."""
    if not assignment:
        return []
    groups = [group for _, group in assignment]
    executors = {id(d): ThreadPoolExecutor(max_workers=1,
                                           thread_name_prefix=f"clbvh-forest-{d.index}")
                 for d in devices}
    outstanding = {id(d): 0 for d in devices}
    running: dict[Future, tuple[int, Device]] = {}
    results: list[BuildResult | None] = [None] * len(groups)

    def submit(slot: int, device: Device) -> None:
        outstanding[id(device)] += 1
        running[executors[id(device)].submit(build_group, device, groups[slot])] = (slot, device)

    try:
        for slot, (device, _) in enumerate(assignment):
            submit(slot, device)
        while running:
            done, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for future in done:
                slot, device = running.pop(future)
                outstanding[id(device)] -= 1
                try:
                    results[slot] = future.result()
                    continue
                except DeviceError as exc:
                    pool.fail(device, exc, "forest")
                    error = exc
                healthy = pool.healthy(devices)
                if not healthy:
                    raise DeviceError(f"no healthy device left for a shared build: "
                                      f"{error.message}",
                                      failures=list(pool.failures)) from error
                target = min(healthy, key=lambda d: outstanding[id(d)])
                log.warning("rebuilding forest group %d (%d tasks) of device %s on device %s",
                            slot, len(groups[slot]), device.index, target.index)
                submit(slot, target)
    finally:
        for executor in executors.values():
            executor.shutdown(wait=True, cancel_futures=True)
    assert all(r is not None for r in results)
    return list(zip(groups, results, strict=True))  # type: ignore[arg-type]


def stitch(top: BuildResult, deferred: np.ndarray, task_first: np.ndarray,
           parts: list[tuple[list[int], BuildResult]]) -> BuildResult:
    """The top nodes, then each task's subtree (root excluded) in task order."""
    n_tasks = deferred.shape[0]
    n_top = top.node_count
    # Subtree sizes first: they fix every task's offset in the output.
    sizes = np.zeros(n_tasks, dtype=np.int64)
    trees = []
    for group, forest in parts:
        tree = forest_trees(forest.left, len(group))[0]
        sizes[group] = np.bincount(tree, minlength=len(group))
        trees.append(tree)
    offsets = n_top + np.concatenate([[0], np.cumsum(sizes - 1)])[:-1]
    n_nodes = int(n_top + (sizes - 1).sum())

    node_min = np.empty((n_nodes, 3), np.float32)
    node_max = np.empty((n_nodes, 3), np.float32)
    left = np.empty(n_nodes, np.int32)
    first = np.empty(n_nodes, np.int32)
    count = np.empty(n_nodes, np.int32)
    node_min[:n_top], node_max[:n_top] = top.node_min, top.node_max
    left[:n_top], first[:n_top], count[:n_top] = top.left, top.first, top.count
    prim_index = top.prim_index.copy()
    for (group, forest), tree in zip(parts, trees, strict=True):
        # Each tree's nodes in forest order (the root first): they go to one contiguous
        # range of the output, so every copy below is a gather into a slice.
        by_tree = np.argsort(tree, kind="stable")
        bounds = np.searchsorted(tree[by_tree], np.arange(len(group) + 1))
        final = np.empty(forest.node_count, np.int64)  # forest index -> output index
        for r, k in enumerate(group):
            nodes = by_tree[bounds[r]:bounds[r + 1]]
            root, inner = nodes[0], nodes[1:]
            out = slice(int(offsets[k]), int(offsets[k]) + inner.shape[0])
            final[root] = deferred[k]
            final[inner] = np.arange(out.start, out.stop)
            node_min[out], node_max[out] = forest.node_min[inner], forest.node_max[inner]
            shift = int(task_first[k]) - int(forest.first[root])  # forest -> mesh positions
            first[out] = forest.first[inner] + shift
            count[out] = forest.count[inner]
            count[deferred[k]] = forest.count[root]  # 0 when its subtree split it
            # The leaves' triangle order over the task's range.
            begin, n = int(forest.first[root]), int(top.count[deferred[k]])
            prim_index[begin + shift:begin + shift + n] = forest.prim_index[begin:begin + n]
        kids = forest.left
        left[final] = np.where(kids >= 0, final[np.maximum(kids, 0)], -1)
    right = np.where(left >= 0, left + 1, -1).astype(np.int32)
    return BuildResult(node_min=node_min, node_max=node_max, left=left, right=right,
                       first=first, count=count, prim_index=prim_index)
