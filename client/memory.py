"""Large host buffers: mapped with their pages up front, and used again once let go.

Why: a blob, a request body or a build's downloaded arrays are tens of megabytes, and fresh
memory costs a page fault per 4 KiB page on its first touch: 25 ms for 60 MB here, about
as long as writing the data. (Transparent huge pages would cut that, but on a busy machine
their compaction stalls the first touches instead, for 100 ms and more.) So:

* a new buffer is anonymous memory with every page mapped when it is made (Linux
  ``MAP_POPULATE``): filling it takes no page faults;
* a buffer whose last view is gone goes back to a free list (:class:`HostPool`), so the
  next request of its size class takes it with its pages already mapped: steady-state
  builds, answers and uploads take no page faults at all.

A lease is one numpy array. Every view, slice, reshape or ``memoryview`` of it keeps it
alive (numpy points views at it; a ``memoryview`` holds its exporter), so the buffer goes
back only when nothing can read or write it any more: ``weakref.finalize`` on the lease.
A reused buffer holds whatever its last user wrote; every caller overwrites the bytes it
uses. The free lists keep at most ``HOST_POOL_BYTES``; beyond that a buffer let go is
unmapped. Buffers under ``MIN_POOLED_BYTES`` are plain allocations.

Size classes are four to a power of two (a buffer is at most 19% larger than asked), the
same classes as the device buffers (``service/engine/buffers.py``).

(:func:`row_items`, for fast whole-row copies between host arrays, lives here too.) This
module imports nothing else of the client: the engine uses it without the wire format.
"""

from __future__ import annotations

import contextlib
import math
import mmap
import os
import threading
import weakref
from collections import defaultdict

import numpy as np

#: Buffers at least this large are mapped up front and pooled.
MIN_POOLED_BYTES = 1 << 20
#: Most bytes of free buffers the process keeps (``CLBVH_HOST_POOL_BYTES``; 0 keeps none,
#: so every buffer is new). A 1M-triangle answer is 60 MB; its build downloads about 120 MB.
HOST_POOL_BYTES = int(os.environ.get("CLBVH_HOST_POOL_BYTES", 512 << 20))
_PAGE = 4096


def _class_size(step: int) -> int:
    """Size class ``step``: 2^(step/4) bytes rounded up to whole pages."""
    return -(-math.ceil(2.0 ** (step / 4)) // _PAGE) * _PAGE


def size_class(nbytes: int) -> int:
    """The pooled size for a request of ``nbytes``: the smallest class that holds it."""
    step = math.ceil(4 * math.log2(max(nbytes, 1)))
    while step > 0 and _class_size(step - 1) >= nbytes:
        step -= 1
    while _class_size(step) < nbytes:
        step += 1
    return _class_size(step)


def _mapped(size: int) -> mmap.mmap | None:
    """``size`` bytes of anonymous memory, every page mapped now; None where that is not
    available (not Linux, or refused)."""
    try:
        flags = mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | mmap.MAP_POPULATE
        return mmap.mmap(-1, size, flags=flags)
    except (AttributeError, TypeError, ValueError, OSError):
        return None


class HostPool:
    """Free mapped buffers by size class; :meth:`take` leases one (see the module)."""

    def __init__(self, max_bytes: int | None = None) -> None:
        self.max_bytes = HOST_POOL_BYTES if max_bytes is None else max_bytes
        self._free: dict[int, list[mmap.mmap]] = defaultdict(list)
        self._free_bytes = 0
        # Re-entrant: a lease dropped by the garbage collector inside take() gives back.
        self._lock = threading.RLock()
        #: Leases served from the free lists / newly mapped (for tests and benchmarks).
        self.reused = 0
        self.mapped = 0

    @property
    def free_bytes(self) -> int:
        return self._free_bytes

    def take(self, nbytes: int) -> np.ndarray:
        """A uint8 array of ``nbytes`` (contents undefined), in mapped memory when it is
        at least ``MIN_POOLED_BYTES``; goes back to the pool when its last view is gone."""
        if nbytes < MIN_POOLED_BYTES:
            return np.empty(nbytes, np.uint8)
        size = size_class(nbytes)
        region = None
        with self._lock:
            free = self._free.get(size)
            if free:
                region = free.pop()
                self._free_bytes -= size
                self.reused += 1
        if region is None:
            region = _mapped(size)
            if region is None:  # no mmap here: numpy's own memory, not pooled
                return np.empty(nbytes, np.uint8)
            self.mapped += 1
        lease = np.frombuffer(region, np.uint8, nbytes)
        finalizer = weakref.finalize(lease, self._give_back, size, region)
        finalizer.atexit = False  # at exit the memory goes with the process
        return lease

    def _give_back(self, size: int, region: mmap.mmap) -> None:
        with self._lock:
            if self._free_bytes + size <= self.max_bytes:
                self._free[size].append(region)
                self._free_bytes += size
        # Over the cap the region is dropped: unmapped with its last reference. (Not
        # closed here: the dying lease's own memoryview of it is released just after this
        # callback.)

    def clear(self) -> None:
        """Unmap every free buffer."""
        with self._lock:
            regions = [region for free in self._free.values() for region in free]
            self._free.clear()
            self._free_bytes = 0
        for region in regions:
            with contextlib.suppress(BufferError):  # a lease let go a moment ago
                region.close()


#: The process's pool (the service's bodies, downloads and answers; the client's answers).
HOST_POOL = HostPool()


def host_buffer(nbytes: int) -> memoryview:
    """A writable ``memoryview`` of ``nbytes`` from :data:`HOST_POOL` (contents undefined)."""
    return memoryview(HOST_POOL.take(nbytes))


def host_array(shape: tuple[int, ...], dtype: object) -> np.ndarray:
    """An uninitialised array from :data:`HOST_POOL` (``np.empty`` when it is small)."""
    dtype = np.dtype(dtype)
    nbytes = math.prod(shape) * dtype.itemsize
    if nbytes < MIN_POOLED_BYTES:
        return np.empty(shape, dtype)
    return HOST_POOL.take(nbytes).view(dtype).reshape(shape)


def row_items(rows: np.ndarray) -> np.ndarray:
    """(N, 3) rows of 4-byte values (float32 corners, int32 faces) as N opaque 12-byte
    items: a view, strided like the rows, for copies of whole rows. numpy copies an item in
    one move but a row of 3 values one by one, so whole-row copies between differently
    strided arrays (records, float4s, file records) run about 2.5x faster this way. Rows
    whose 3 values are not adjacent are made so first."""
    if rows.strides[1] != rows.itemsize:
        rows = np.ascontiguousarray(rows)
    return rows.view(np.dtype((np.void, 3 * rows.itemsize)))[:, 0]
