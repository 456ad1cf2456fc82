"""Runs builds off the event loop: bounded admission, one worker thread per device.

Why threads and not processes: a build spends its time in OpenCL kernels (PoCL runs them
on its own pthreads, outside the GIL) and the triangles are already in memory; a thread
per device keeps each device's context and queue on one thread and needs no pickling.

Flow of one job::

    submit() --admission (bounded: queue_size × devices, else Busy)--> least-loaded healthy
    device's queue --its worker--> engine.build(triangles, options, device, cancel=event
    [, devices=every healthy device, for a large mesh]) --> concurrent Future --> awaited
    by the request

* **Least loaded**: a job goes to the healthy device with the fewest jobs running
  (:meth:`Scheduler.in_flight`) plus waiting in its queue; ties go to the lowest index.
  Which devices are in rotation and what runs on each is the scheduler's alone: the engine
  reports the devices that failed, the scheduler takes them out.
* **Other device work** (:meth:`Scheduler.run`, e.g. a refit): admitted, queued, run by
  the device's worker and retried on a device failure like a build, never batched or
  shared.
* **Large builds**: a mesh of at least ``multidevice.SHARED_MIN_TRIANGLES`` triangles
  (``shared_min_triangles``) goes to the device pool:
  ``engine.build(..., devices=[its device, *the other healthy devices])``, whose policy
  (``multidevice.pool_plan``) builds it shared by the pool, or unshared on the device with
  the most compute (on a host of CPU devices, which share its cores). Its device's worker
  waits until the other devices are idle (and warmed up), and no other job starts until it
  is done, so no device runs two builds at a time (pyopencl kernel objects are shared per
  device and not thread-safe) and the build has every core; every device of the pool counts
  it in ``in_flight``. Devices out of rotation that a pool would reach through a
  sub-device (its parent) are passed as ``exclude``. A scheduler of one device takes the
  same path with a pool of one, so the output never depends on how many devices are
  configured or still up. Smaller meshes build on one device.
* **Batches**: when a worker starts a small job, it also takes the jobs queued behind it
  on its device with the same options that ``engine.batchable`` admits (up to
  ``batch_max_jobs`` and ``engine.BATCH_TOTAL_TRIANGLES``) and builds them all with one
  ``engine.build_batch`` call: one forest build instead of one build each, with the same
  bytes for every job (``batch.py``). It only batches jobs that would otherwise wait, so no
  job waits longer for it; a scheduler given its own ``build`` function batches only if also
  given ``batch_build``. A batch that fails on the device is retried job by job elsewhere as
  a single job would be; any other error in a batch reruns its jobs one by one, so each job
  gets its own answer.
* **Cancellation**: when the awaiting request is cancelled (the client went away), a job
  still queued is removed at once, and a running job has its ``cancel`` event set. The
  engine convention: ``engine.build(..., cancel: threading.Event | None = None)`` checks
  ``cancel.is_set()`` between levels and stops by raising (any exception); the scheduler
  passes ``cancel=`` only when ``build`` accepts it, and treats whatever a cancelled build
  raises or returns as a cancellation, never as a device failure.
* **Device failure**: a :class:`DeviceError` takes the device out of rotation (counted in
  metrics), its queued jobs move to other healthy devices, and the failed job is retried
  once on each healthy device it has not yet tried. With no device left the job fails
  with :class:`DeviceError` (503). Inside a pool build, ``multidevice`` itself redoes a
  failed device's share on another device of the pool (the output is the same) and
  reports it (``stats["device_failures"]``, or the ``failures`` of its ``DeviceError``);
  the scheduler takes each reported device out of rotation (log, metrics, its queue
  moved), whether the build succeeded or not.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import inspect
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..engine.device import Device
from ..engine.errors import ClbvhError, DeviceError
from ..engine.options import BuildOptions
from ..engine.result import BuildResult

log = logging.getLogger("clbvh.scheduler")

BuildFn = Callable[..., BuildResult]
BatchFn = Callable[..., list[BuildResult]]


class Busy(ClbvhError):
    """The admission queue is full: retry after ``retry_after`` seconds (HTTP 503)."""

    kind = "busy"


class Cancelled(ClbvhError):
    """The build was cancelled because its requester went away."""

    kind = "cancelled"


class ShuttingDown(Busy):
    """The service is stopping and takes no more builds."""

    kind = "shutting_down"


class _AllCancelled:
    """The cancellation event of a batch: set once every job of it is cancelled."""

    def __init__(self, jobs: list[_Job]) -> None:
        self.jobs = jobs

    def is_set(self) -> bool:
        return all(job.cancel.is_set() for job in self.jobs)


@dataclass(eq=False)
class _Job:
    triangles: np.ndarray
    options: BuildOptions | None
    future: concurrent.futures.Future = field(default_factory=concurrent.futures.Future)
    cancel: threading.Event = field(default_factory=threading.Event)
    tried: set[int] = field(default_factory=set)
    submitted: float = field(default_factory=time.perf_counter)
    #: True while the job holds an admission slot (queued, never started).
    admitted: bool = True
    device: int | None = None
    #: Built by every healthy device (a large mesh), decided when it starts.
    shared: bool = False
    #: The devices the running job holds (counted in their ``in_flight``).
    pool: list[Device] = field(default_factory=list)
    #: False: the engine leaves the host statistics to the caller (``engine.build``'s
    #: ``statistics``), who computes them while it sends the tree.
    statistics: bool = True
    #: Device work other than a build (``Scheduler.run``): ``work(device)``.
    work: Callable[[Device], Any] | None = None


def triangle_count(triangles: object) -> int:
    """Triangles of a job's input (``meshio.Triangles``, an array; 0 if unknown)."""
    count = getattr(triangles, "count", None)
    if isinstance(count, int):
        return count
    shape = getattr(getattr(triangles, "array", triangles), "shape", None)
    return int(shape[0]) if shape else 0


class Scheduler:
    """Bounded admission queue in front of one worker thread per device."""

    def __init__(self, devices: Sequence[Device], queue_size: int = 8, *,
                 retry_after: float = 2.0, metrics: Any = None,
                 build: BuildFn | None = None,
                 shared_min_triangles: int | None = None,
                 batch_build: BatchFn | None = None, batch_max_jobs: int = 32) -> None:
        if not devices:
            raise DeviceError("the scheduler needs at least one device")
        self.devices = list(devices)
        #: Jobs admitted but not started, over all devices.
        self.capacity = queue_size * len(self.devices)
        self.retry_after = retry_after
        self.metrics = metrics
        self._build = build
        #: Builds several jobs at once (``engine.build_batch`` unless ``build`` is given).
        self._batch_build = batch_build
        self._batching = batch_max_jobs > 1 and (batch_build is not None or build is None)
        self.batch_max_jobs = batch_max_jobs
        self._accepts_cancel: bool | None = None
        self._accepts_devices: bool | None = None
        self._accepts_exclude = False
        #: Meshes this large are built by all devices (``None``: the engine's
        #: ``multidevice.SHARED_MIN_TRIANGLES``, read when a job starts).
        self.shared_min_triangles = shared_min_triangles
        #: The shared job that holds (or waits for) every device, if any.
        self._exclusive: _Job | None = None
        self._lock = threading.Condition()
        self._queues: dict[int, collections.deque[_Job]] = {
            d.index: collections.deque() for d in self.devices}
        self._pending = 0
        self._stopping = False
        self._threads: list[threading.Thread] = []
        self._warm: dict[int, bool] = {}
        self._warmup: Callable[[Device], None] | None = None
        #: By device index: in rotation (a device's parent too, index ``PARENT_INDEX``,
        #: once a pool build reports it failed), and jobs running.
        self._healthy: dict[int, bool] = {d.index: True for d in self.devices}
        self._in_flight: dict[int, int] = {d.index: 0 for d in self.devices}

    # ------------------------------------------------------------------ lifecycle

    def start(self, warmup: Callable[[Device], None] | None = None) -> None:
        """Start the workers. Each first runs ``warmup(device)`` (e.g. a tiny build that
        compiles the device's programs); a warm-up :class:`DeviceError` takes the device
        out of rotation before it sees a request."""
        self._warmup = warmup
        for device in self.devices:
            self._set_health_metric(device)
            thread = threading.Thread(target=self._worker, args=(device,),
                                      name=f"clbvh-device-{device.index}", daemon=True)
            thread.start()
            self._threads.append(thread)

    def close(self, timeout: float = 5.0) -> None:
        """Stop taking jobs, fail the queued ones, and join the workers."""
        with self._lock:
            self._stopping = True
            leftovers = [job for q in self._queues.values() for job in q]
            for q in self._queues.values():
                q.clear()
            self._pending = 0
            self._lock.notify_all()
        for job in leftovers:
            job.cancel.set()
            _fail(job, ShuttingDown("the service is shutting down",
                                    retry_after=self.retry_after))
        deadline = time.monotonic() + timeout
        for thread in self._threads:
            thread.join(max(0.0, deadline - time.monotonic()))
        self._update_queue_metric()

    @property
    def ready(self) -> bool:
        """Every device has finished its warm-up and at least one is healthy."""
        with self._lock:
            return len(self._warm) == len(self.devices) and any(
                self.is_healthy(d) for d in self.devices)

    @property
    def pending(self) -> int:
        return self._pending

    def is_healthy(self, device: Device) -> bool:
        """Whether ``device`` is in rotation (one of the scheduler's, or a parent of them)."""
        return self._healthy.get(device.index, True)

    def in_flight(self, device: Device) -> int:
        """Jobs running on ``device`` (a pool build counts on every device it holds)."""
        return self._in_flight.get(device.index, 0)

    def healthy_devices(self) -> list[Device]:
        return [d for d in self.devices if self.is_healthy(d)]

    def describe(self, device: Device) -> dict[str, object]:
        """The device as ``/v1/devices`` lists it: what it is, and its state here."""
        return {**device.describe(), "in_flight": self.in_flight(device),
                "healthy": self.is_healthy(device)}

    # ------------------------------------------------------------------ submission

    async def submit(self, triangles: np.ndarray, options: BuildOptions | None = None,
                     *, statistics: bool = True) -> BuildResult:
        """Build on the least-loaded healthy device without blocking the event loop.
        ``statistics=False``: without the host statistics (``engine.build``'s).

        Raises :class:`Busy` when the queue is full, :class:`DeviceError` when no device is
        healthy, and whatever the engine raises for the job itself. Cancelling the awaiting
        task cancels the job (see the module docstring).
        """
        job = self.enqueue(triangles, options or BuildOptions(), statistics=statistics)
        return await self._await(job)

    async def run(self, work: Callable[[Device], Any], triangles: Any = None) -> Any:
        """``work(device)`` on the least-loaded healthy device's worker (e.g. a refit),
        admitted, cancelled and retried on a device failure as a build is."""
        return await self._await(self.enqueue(triangles, None, work=work))

    async def _await(self, job: _Job) -> Any:
        try:
            return await asyncio.wrap_future(job.future)
        except asyncio.CancelledError:
            self.cancel(job)
            raise

    def enqueue(self, triangles: np.ndarray, options: BuildOptions | None, *,
                statistics: bool = True, work: Callable[[Device], Any] | None = None) -> _Job:
        """Admit a job (or raise :class:`Busy`) and queue it on a device."""
        job = _Job(triangles, options, statistics=statistics, work=work)
        with self._lock:
            if self._stopping:
                raise ShuttingDown("the service is shutting down",
                                   retry_after=self.retry_after)
            if self._pending >= self.capacity:
                raise Busy(f"all {self.capacity} build slots are taken; retry in "
                           f"{self.retry_after:g} s", retry_after=self.retry_after,
                           queue_size=self.capacity)
            device = self._pick(job)
            if device is None:
                raise DeviceError("no healthy OpenCL device is left to build on",
                                  retry_after=self.retry_after)
            self._pending += 1
            self._push(job, device)
        self._update_queue_metric()
        return job

    def cancel(self, job: _Job) -> None:
        """Cancel a job: drop it if still queued, else ask the running build to stop."""
        job.cancel.set()
        removed = False
        with self._lock:
            if job.device is not None and job in self._queues[job.device]:
                self._queues[job.device].remove(job)
                removed = True
                if job.admitted:
                    job.admitted = False
                    self._pending -= 1
            self._lock.notify_all()  # a shared job waiting for the devices
        if removed:
            _fail(job, Cancelled("the build was cancelled before it started"))
        self._update_queue_metric()

    # ------------------------------------------------------------------ internals

    def _pick(self, job: _Job) -> Device | None:
        """The least-loaded healthy device the job has not tried (lock held)."""
        candidates = [d for d in self.devices
                      if self.is_healthy(d) and d.index not in job.tried]
        if not candidates:
            return None
        return min(candidates, key=lambda d: (self._in_flight[d.index]
                                              + len(self._queues[d.index]), d.index))

    def _push(self, job: _Job, device: Device, front: bool = False) -> None:
        job.device = device.index
        queue = self._queues[device.index]
        if front:
            queue.appendleft(job)
        else:
            queue.append(job)
        self._lock.notify_all()

    def _reroute(self, job: _Job) -> bool:
        """Move a job to another healthy device it has not tried (lock held)."""
        device = self._pick(job)
        if device is None:
            return False
        self._push(job, device, front=True)
        return True

    def _worker(self, device: Device) -> None:
        self._warm_up(device)
        self._build_fn()  # resolve the build function (and what it accepts) once
        queue = self._queues[device.index]
        while True:
            with self._lock:
                # A shared build holds every device: start nothing while one runs or waits.
                while not self._stopping and (not queue or self._exclusive is not None):
                    self._lock.wait()
                if self._stopping:
                    return
                job = queue.popleft()
                self._release(job)
                if not self.is_healthy(device):
                    # Taken out of rotation while the job waited: hand it on.
                    if not self._reroute(job):
                        _fail(job, DeviceError("no healthy OpenCL device is left"))
                    continue
                if job.cancel.is_set():
                    _fail(job, Cancelled("the build was cancelled before it started"))
                    continue
                # A retried job's future is already running; a fresh one may have been
                # cancelled while it waited.
                if not (job.future.running() or job.future.set_running_or_notify_cancel()):
                    continue
                job.shared = self._is_shared(job)
                if job.shared and not self._hold_all_devices(job, device):
                    continue
                job.pool = ([device, *(d for d in self.healthy_devices() if d is not device)]
                            if job.shared else [device])
                for held in job.pool:
                    self._in_flight[held.index] += 1
                batch = [job, *self._companions(job, queue, device)]
            self._update_queue_metric()
            if len(batch) > 1:
                self._run_batch(batch, device)
            else:
                self._run(job, device)

    def _companions(self, job: _Job, queue: collections.deque[_Job],
                    device: Device) -> list[_Job]:
        """The queued jobs a batch started by ``job`` takes along, each made running and
        counted on ``device`` (lock held). None unless ``job`` itself may batch."""
        if not self._batching or job.shared or job.work is not None:
            return []
        from ..engine.api import BATCH_TOTAL_TRIANGLES, batchable

        total = triangle_count(job.triangles)
        if not job.statistics or not batchable(total, job.options):  # batches finish them
            return []
        taken: list[_Job] = []
        for other in list(queue):
            if len(taken) + 1 >= self.batch_max_jobs:
                break
            n = triangle_count(other.triangles)
            if (other.work is not None or other.options != job.options
                    or other.cancel.is_set() or not other.statistics
                    or not batchable(n, other.options) or total + n > BATCH_TOTAL_TRIANGLES):
                continue
            queue.remove(other)
            self._release(other)
            if not (other.future.running() or other.future.set_running_or_notify_cancel()):
                continue  # its requester gave up while it waited
            total += n
            other.pool = [device]
            self._in_flight[device.index] += 1
            taken.append(other)
        return taken

    def _run_batch(self, batch: list[_Job], device: Device) -> None:
        """Build ``batch`` (every job already holding ``device``) with one batch call."""
        self._set_in_flight_metric(device)
        for job in batch:
            job.tried.add(device.index)
        cancel = _AllCancelled(batch)
        try:
            results = self._batch_fn()([job.triangles for job in batch], batch[0].options,
                                       device, cancel=cancel)
        except DeviceError as exc:
            if cancel.is_set():
                for job in batch:
                    self._finish(job, device, error=Cancelled("the build was cancelled"))
                return
            self._mark_unhealthy(device, exc)
            self._retry_elsewhere(batch, [device], exc)
            return
        except BaseException:  # not the device: let every job meet its own fate alone
            log.exception("a batch of %d builds failed; building them one by one", len(batch))
            for job in batch:
                self._run(job, device)
            return
        for job, result in zip(batch, results, strict=True):
            self._deliver(job, device, result)

    def _batch_fn(self) -> BatchFn:
        if self._batch_build is None:
            from ..engine.api import build_batch  # see _build_fn

            self._batch_build = build_batch
        return self._batch_build

    def _is_shared(self, job: _Job) -> bool:
        """Whether the job holds every device and goes to the pool (a large mesh, a
        pool-aware build function)."""
        if not self._accepts_devices or job.work is not None:
            return False
        threshold = self.shared_min_triangles
        if threshold is None:
            from ..engine.multidevice import SHARED_MIN_TRIANGLES as threshold
        return triangle_count(job.triangles) >= threshold

    def _hold_all_devices(self, job: _Job, device: Device) -> bool:
        """Reserve every device for a shared job: wait (lock held) until all are warm and
        idle. False if the job was cancelled or the scheduler stops meanwhile."""
        self._exclusive = job
        while not (self._stopping or job.cancel.is_set()) and (
                len(self._warm) < len(self.devices) or any(self._in_flight.values())):
            self._lock.wait()
        if self._stopping or job.cancel.is_set():
            self._exclusive = None
            self._lock.notify_all()
            _fail(job, ShuttingDown("the service is shutting down", retry_after=self.retry_after)
                  if self._stopping else Cancelled("the build was cancelled before it started"))
            return False
        return True

    def _release(self, job: _Job) -> None:
        """Give back the job's admission slot once it leaves the queue (lock held)."""
        if job.admitted:
            job.admitted = False
            self._pending -= 1

    def _let_go(self, job: _Job) -> list[Device]:
        """The running job gives back its devices (lock held); returns them."""
        pool, job.pool = job.pool, []
        for held in pool:
            self._in_flight[held.index] -= 1
        if self._exclusive is job:
            self._exclusive = None
        self._lock.notify_all()
        return pool

    def _run(self, job: _Job, device: Device) -> None:
        for held in job.pool:
            self._set_in_flight_metric(held)
        if job.shared and self.metrics is not None:
            self.metrics.shared_builds.inc()
        job.tried.add(device.index)
        pool = list(job.pool)
        try:
            result = self._call_build(job, device)
        except DeviceError as exc:
            if job.cancel.is_set():
                self._finish(job, device, error=Cancelled("the build was cancelled"))
                return
            # A pool build reports the devices it lost; a single build loses its device.
            failed = self._reported(exc.details.get("failures"), pool) if job.shared else []
            for lost in failed or [device]:
                self._mark_unhealthy(lost, exc)
                job.tried.add(lost.index)
            self._retry_elsewhere([job], pool, exc)
            return
        except BaseException as exc:  # the job's own error (bad mesh, options, …)
            cancelled = job.cancel.is_set()
            self._finish(job, device,
                         error=Cancelled("the build was cancelled") if cancelled else exc)
            return
        if job.shared:
            self._after_shared(result, pool)
        self._deliver(job, device, result)

    def _deliver(self, job: _Job, device: Device, result: BuildResult) -> None:
        """A finished build's result to its job, unless the job was cancelled meanwhile."""
        if job.cancel.is_set():
            self._finish(job, device, error=Cancelled("the build was cancelled"))
        else:
            self._finish(job, device, result=result)

    def _retry_elsewhere(self, jobs: list[_Job], held: list[Device],
                         exc: DeviceError) -> None:
        """Jobs whose build failed on a device (taken out of rotation already): give back
        ``held``, move each job to a healthy device it has not tried, fail the others."""
        with self._lock:
            retried = []
            for job in jobs:
                self._let_go(job)
                retried.append(self._reroute(job))
        for device in held:
            self._set_in_flight_metric(device)
        for job, again in zip(jobs, retried, strict=True):
            if again:
                log.warning("retrying a build on another device after %s", exc)
                if self.metrics is not None:
                    self.metrics.retries.labels("build").inc()
            else:
                _fail(job, exc)

    def _after_shared(self, result: BuildResult, pool: list[Device]) -> None:
        """Devices a successful pool build reports it lost (their share redone elsewhere):
        out of rotation."""
        stats = getattr(result, "stats", None)
        failures = stats.get("device_failures", []) if isinstance(stats, dict) else []
        for lost in self._reported(failures, pool):
            why = next((f.get("error") for f in failures if f.get("index") == lost.index),
                       "failed during a shared build")
            self._mark_unhealthy(lost, DeviceError(f"{why} (its share was rebuilt on another "
                                                   "device)", device=lost.name))
            if self.metrics is not None:
                self.metrics.retries.labels("shared").inc()

    def _reported(self, failures: object, pool: list[Device]) -> list[Device]:
        """The devices (of ``pool`` and their parents) that a pool build's ``failures``
        (``[{"index": ..., "name": ...}, ...]``) name, each once."""
        if not isinstance(failures, list):
            return []
        reachable = [*pool, *(p for p in self._parents() if all(p is not d for d in pool))]
        named = {(f.get("index"), f.get("name")) for f in failures if isinstance(f, dict)}
        return [d for d in reachable if (d.index, d.name) in named]

    def _parents(self) -> list[Device]:
        """The parents of the scheduler's sub-devices, each once."""
        parents: list[Device] = []
        for device in self.devices:
            parent = getattr(device, "parent", None)
            if parent is not None and all(parent is not p for p in parents):
                parents.append(parent)
        return parents

    def _finish(self, job: _Job, device: Device, *, result: BuildResult | None = None,
                error: BaseException | None = None) -> None:
        with self._lock:
            pool = self._let_go(job)
        for held in pool:
            self._set_in_flight_metric(held)
        if error is not None:
            _fail(job, error)
        else:
            with contextlib.suppress(concurrent.futures.InvalidStateError):
                job.future.set_result(result)

    def _call_build(self, job: _Job, device: Device) -> BuildResult:
        if job.work is not None:
            return job.work(device)
        build = self._build_fn()
        kwargs: dict[str, Any] = {}
        if self._accepts_cancel:
            kwargs["cancel"] = job.cancel
        if job.shared:
            kwargs["devices"] = list(job.pool)
            excluded = [p for p in self._parents() if not self.is_healthy(p)]
            if excluded and self._accepts_exclude:
                kwargs["exclude"] = excluded
        if not job.statistics:  # only asked of the engine's build (never of a batch)
            kwargs["statistics"] = False
        return build(job.triangles, job.options, device, **kwargs)

    def _build_fn(self) -> BuildFn:
        if self._build is None:
            # Imported here, not at module import: the app and CLI import the scheduler
            # long before a build, and the engine pulls in OpenCL and the kernels.
            from ..engine.api import build

            self._build = build
        if self._accepts_cancel is None:
            try:
                params = inspect.signature(self._build).parameters
                var_kw = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
                cancel, devices = "cancel" in params or var_kw, "devices" in params or var_kw
                self._accepts_exclude = "exclude" in params or var_kw
            except (TypeError, ValueError):
                cancel = devices = False
            # ``_accepts_cancel`` last: the other workers take it as "all are known".
            self._accepts_devices = devices
            self._accepts_cancel = cancel
        return self._build

    def _warm_up(self, device: Device) -> None:
        try:
            if self._warmup is not None:
                self._warmup(device)
        except DeviceError as exc:
            self._mark_unhealthy(device, exc)
        except Exception as exc:  # a broken engine must not kill the worker: not ready, logged
            log.exception("warm-up of device %s failed", device.index)
            self._mark_unhealthy(device, exc)
        finally:
            with self._lock:
                self._warm[device.index] = True
                self._lock.notify_all()  # a shared job waits for every warm-up

    def _mark_unhealthy(self, device: Device, exc: BaseException) -> None:
        log.error("device %s (%s) taken out of rotation: %s: %s", device.index, device.name,
                  type(exc).__name__, exc)
        with self._lock:
            self._healthy[device.index] = False
            # Whatever waits here goes to the devices still healthy (a parent has no queue).
            queue = self._queues.get(device.index, collections.deque())
            stranded = list(queue)
            queue.clear()
            orphans = [job for job in stranded if not self._reroute(job)]
            for job in orphans:
                self._release(job)
        for job in orphans:
            _fail(job, DeviceError("no healthy OpenCL device is left"))
        if self.metrics is not None:
            self.metrics.device_failures.labels(str(device.index)).inc()
        self._set_health_metric(device)
        self._update_queue_metric()

    # ------------------------------------------------------------------ metrics

    def _update_queue_metric(self) -> None:
        if self.metrics is not None:
            self.metrics.queue_depth.set(self._pending)

    def _set_in_flight_metric(self, device: Device) -> None:
        if self.metrics is not None:
            self.metrics.in_flight.labels(str(device.index)).set(self.in_flight(device))

    def _set_health_metric(self, device: Device) -> None:
        if self.metrics is not None:
            self.metrics.device_healthy.labels(str(device.index)).set(int(self.is_healthy(device)))


def _fail(job: _Job, error: BaseException) -> None:
    """Resolve a job's future with an error (no-op if the future is already done)."""
    if job.future.done():
        return
    try:
        if job.future.running() or job.future.set_running_or_notify_cancel():
            job.future.set_exception(error)
    except (concurrent.futures.InvalidStateError, RuntimeError):  # pragma: no cover
        pass
