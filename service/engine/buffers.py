"""Device buffers kept for reuse between builds, one pool per device.

Why: a fresh PoCL buffer is fresh host memory, so a build's kernels take a page fault on
every first touch of its gigabyte-scale scratch (and on a busy machine transparent-huge-page
compaction stalls); reusing the last builds' buffers skips that in steady state. Small
buffers (under ``MIN_POOLED_BYTES``) are cheap to make and are not pooled.

Buffers come in size classes four to a power of two (at most 19% larger than asked), so a
build of a similar mesh finds the buffers of the one before. A build takes its buffers with
:meth:`BufferPool.take` and gives them back with :meth:`BufferPool.give` only after its
queue has finished every command on them (``builder.DeviceBuild.release``); a build that
fails gives nothing back.

The pool is sized by the meshes it builds: its free buffers stay under the footprint of the
largest of its last ``RECENT_BUILDS`` builds (what the next similar build takes again), and
under ``POOL_MAX_BYTES`` if that is set; beyond that the oldest free buffers are dropped
(freed with their last reference). A take that finds no free buffer of its class drops the
oldest free ones of other classes while the buffers out plus free ones would pass that
footprint: a build of a new size does not hold the last size's buffers besides its own.
"""

from __future__ import annotations

import os
import threading
import weakref
from collections import defaultdict, deque

import pyopencl as cl
from clbvh.client.memory import size_class  # the host pool's classes too

#: Buffers at least this large are pooled.
MIN_POOLED_BYTES = 1 << 20
#: A cap on the bytes of free buffers one device's pool keeps (``CLBVH_BUFFER_POOL_BYTES``;
#: 0 turns pooling off; unset: only the recent builds' footprints bound it).
POOL_MAX_BYTES = int(os.environ.get("CLBVH_BUFFER_POOL_BYTES", 1 << 62))
#: Builds whose footprints (bytes given back at once) size the pool.
RECENT_BUILDS = 4


class BufferPool:
    """The free buffers of one context, by size class."""

    def __init__(self, context: object, max_bytes: int | None = None) -> None:
        self.context = context
        self.max_bytes = POOL_MAX_BYTES if max_bytes is None else max_bytes
        #: Free buffers by size class, each list oldest first, as (give order, buffer).
        self._free: dict[int, list[tuple[int, cl.Buffer]]] = defaultdict(list)
        self._free_bytes = 0
        self._out_bytes = 0  # taken and not given back
        self._given = 0
        self._recent: deque[int] = deque(maxlen=RECENT_BUILDS)
        self._lock = threading.Lock()

    @property
    def free_bytes(self) -> int:
        return self._free_bytes

    def take(self, nbytes: int) -> cl.Buffer:
        """A read-write buffer of at least ``nbytes`` (its contents are undefined)."""
        size = size_class(nbytes)
        with self._lock:
            self._out_bytes += size
            free = self._free[size]
            if free:
                self._free_bytes -= size
                return free.pop()[1]
            if self._recent:
                self._drop_oldest(max(self._recent) - self._out_bytes)
        return cl.Buffer(self.context, cl.mem_flags.READ_WRITE, size)

    def _drop_oldest(self, limit: int) -> None:
        """Drop the oldest free buffers until at most ``limit`` bytes are free (lock held)."""
        while self._free_bytes > max(limit, 0):
            oldest = min((free[0][0], size) for size, free in self._free.items() if free)
            self._free[oldest[1]].pop(0)
            self._free_bytes -= oldest[1]

    def give(self, buffers: list[cl.Buffer]) -> None:
        """Keep ``buffers`` (taken from this pool, in the order they were taken, no command
        pending on them) for reuse, dropping the oldest free buffers beyond the pool's size.

        Each class's free list takes them back in reverse, so that the next build's takes
        (last given first) return them in the order they were taken: a build of the same
        shape gets every buffer back in the same role, and the pages a role never writes
        (the level-only records beyond the level nodes) stay untouched instead of becoming
        resident as roles swap from build to build."""
        with self._lock:
            footprint = sum(int(b.size) for b in buffers)
            self._recent.append(footprint)
            self._out_bytes = max(self._out_bytes - footprint, 0)
            for buffer in reversed(buffers):
                size = int(buffer.size)
                self._given += 1
                self._free[size].append((self._given, buffer))
                self._free_bytes += size
            self._drop_oldest(min(self.max_bytes, max(self._recent)))

    def forget(self, buffers: list[cl.Buffer]) -> None:
        """``buffers`` were taken and will not come back (a failed build keeps them)."""
        with self._lock:
            self._out_bytes = max(self._out_bytes - sum(int(b.size) for b in buffers), 0)

    def clear(self) -> None:
        with self._lock:
            self._free.clear()
            self._free_bytes = 0


_pools: dict[int, tuple[weakref.ref, BufferPool]] = {}
#: Reentrant: a device's finalizer (``_drop``) can run from a garbage collection that
#: ``pool_for`` itself triggers while holding it (seen: the suite hung there).
_pools_lock = threading.RLock()


def pool_for(device: object) -> BufferPool:
    """The buffer pool of ``device`` (a ``device.Device``), made on first use and dropped
    with the device."""
    with _pools_lock:
        entry = _pools.get(id(device))
        if entry is None or entry[0]() is not device:
            entry = (weakref.ref(device), BufferPool(device.context))  # type: ignore[attr-defined]
            _pools[id(device)] = entry
            weakref.finalize(device, _drop, id(device), entry[1])
        return entry[1]


def _drop(key: int, pool: BufferPool) -> None:
    with _pools_lock:
        if key in _pools and _pools[key][1] is pool:
            del _pools[key]
