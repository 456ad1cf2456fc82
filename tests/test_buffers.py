"""The device buffer pool (``service/buffers.py``): reused buffers never change a build."""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import pytest
from clbvh.service import engine
from clbvh.service.engine.buffers import (
    MIN_POOLED_BYTES,
    RECENT_BUILDS,
    BufferPool,
    pool_for,
    size_class,
)
from clbvh.service.engine.builder import DeviceBuild
from clbvh.service.engine.device import Device, default_device
from clbvh.service.engine.options import BuildOptions
from conftest import random_soup
from invariants import assert_same_arrays

#: Large enough that the build's per-primitive buffers are pooled (16 B x 70k > 1 MiB).
MESH = random_soup(70_000, seed=3)
OPTIONS = [BuildOptions(), BuildOptions(method="sweep"), BuildOptions(subtree_threshold=0),
           BuildOptions(bins=64, adaptive_bins=False)]


@pytest.mark.parametrize("nbytes", [1, 4095, 4096, 1 << 20, (1 << 20) + 1, 3_000_001,
                                    123_456_789])
def test_size_classes_fit_and_waste_little(nbytes: int) -> None:
    size = size_class(nbytes)
    assert size >= nbytes and size % 4096 == 0
    assert size <= max(1.19 * nbytes, nbytes + 4096) + 4096
    assert size_class(size) == size  # a class is its own class


def test_the_pool_reuses_and_stays_under_its_cap(device: Device) -> None:
    pool = BufferPool(device.context, max_bytes=3 * MIN_POOLED_BYTES)
    a, b = pool.take(MIN_POOLED_BYTES), pool.take(MIN_POOLED_BYTES + 10)
    assert a.size == MIN_POOLED_BYTES and b.size >= MIN_POOLED_BYTES + 10
    pool.give([a, b])
    assert pool.free_bytes == a.size + b.size
    assert pool.take(MIN_POOLED_BYTES) is a and pool.take(MIN_POOLED_BYTES + 10) is b
    assert pool.free_bytes == 0
    pool.give([pool.take(2 * MIN_POOLED_BYTES), pool.take(2 * MIN_POOLED_BYTES)])
    assert pool.free_bytes == 2 * MIN_POOLED_BYTES  # the second one is over the cap


def test_the_pool_is_sized_by_its_recent_builds(device: Device) -> None:
    """Free buffers stay under the largest footprint of the last RECENT_BUILDS builds: a
    large build's buffers go once that many smaller builds have come back since."""
    pool = BufferPool(device.context)
    big = [pool.take(8 * MIN_POOLED_BYTES) for _ in range(2)]
    pool.give(big)
    assert pool.free_bytes == 16 * MIN_POOLED_BYTES
    pool.give([pool.take(MIN_POOLED_BYTES)])  # the oldest large buffer makes room
    assert pool.free_bytes == 9 * MIN_POOLED_BYTES
    for _ in range(RECENT_BUILDS - 1):
        pool.give([pool.take(MIN_POOLED_BYTES)])
    assert pool.free_bytes <= MIN_POOLED_BYTES, "only the small builds' footprint is kept"
    assert pool.take(MIN_POOLED_BYTES).size == MIN_POOLED_BYTES


def test_the_next_build_gets_each_buffer_back_in_the_same_role(device: Device) -> None:
    """Buffers of one class come back in the order they were taken, so a role whose pages
    are mostly never written does not inherit a buffer another role wrote all over."""
    pool = BufferPool(device.context)
    taken = [pool.take(2 * MIN_POOLED_BYTES) for _ in range(3)]
    pool.give(taken)
    again = [pool.take(2 * MIN_POOLED_BYTES) for _ in range(3)]
    assert [id(b) for b in again] == [id(b) for b in taken]


def test_a_build_of_a_new_size_does_not_keep_the_last_sizes_buffers(device: Device) -> None:
    """Takes that miss drop free buffers of other classes once the buffers out and free
    would pass the largest recent footprint; takes that hit drop nothing."""
    pool = BufferPool(device.context)
    old = [pool.take(4 * MIN_POOLED_BYTES) for _ in range(3)]
    pool.give(old)  # footprint 12 MiB, all free
    again = pool.take(4 * MIN_POOLED_BYTES)
    assert again in old and pool.free_bytes == 8 * MIN_POOLED_BYTES  # a hit drops nothing
    pool.give([again])
    three = size_class(3 * MIN_POOLED_BYTES)  # about 3.4 MiB
    new = [pool.take(three)]  # out 3.4 + free 12 > 12: the oldest goes
    assert pool.free_bytes == 8 * MIN_POOLED_BYTES
    new += [pool.take(three) for _ in range(2)]  # out 10.1: under 2 MiB may stay free
    assert pool.free_bytes == 0
    pool.give(new)
    assert pool.free_bytes == 3 * three
    taken = pool.take(3 * MIN_POOLED_BYTES)
    pool.forget([taken])  # a failed build keeps it: no longer counted as out
    pool.take(16 * MIN_POOLED_BYTES)  # out 16 > footprint 12: every free buffer goes
    assert pool.free_bytes == 0


def test_a_build_reports_its_peak_bytes(device: Device) -> None:
    result = engine.build(MESH, BuildOptions(), device)
    stats = result.stats
    arrays = (result.node_min, result.node_max, result.left, result.right, result.first,
              result.count, result.prim_index)
    assert stats["peak_host_bytes"] >= sum(a.nbytes for a in arrays)
    # Every node's box and links, and the primitives' boxes in two position buffers.
    assert stats["peak_device_bytes"] >= 48 * result.node_count + 64 * MESH.shape[0]


@pytest.fixture(scope="module")
def device() -> Device:
    return default_device()


def _poison(pool: BufferPool, queue: cl.CommandQueue) -> int:
    """Fill every free buffer of ``pool`` with 0xff bytes (NaN floats, -1 ints)."""
    buffers = [b for free in pool._free.values() for _, b in free]
    for buffer in buffers:
        cl.enqueue_fill_buffer(queue, buffer, np.uint8(0xFF), 0, buffer.size)
    queue.finish()
    return len(buffers)


@pytest.mark.parametrize("options", OPTIONS, ids=lambda o: f"{o.method}-{o.subtree_threshold}"
                         f"-{o.bins}")
def test_poisoned_reused_buffers_give_the_same_bytes(options: BuildOptions,
                                                     device: Device) -> None:
    pool = pool_for(device)
    pool.clear()
    fresh = engine.build(MESH, options, device)  # every buffer new
    assert pool.free_bytes > 0, "the build gave no buffer back"
    assert _poison(pool, device.queue) > 0
    reused = engine.build(MESH, options, device)
    assert_same_arrays(reused, fresh)
    # A smaller mesh in the larger one's buffers, and a batch, equally poisoned.
    small = MESH[:30_000]
    _poison(pool, device.queue)
    assert_same_arrays(engine.build(small, options, device),
                       engine.build(small, options, default_device_fresh(device)))
    _poison(pool, device.queue)
    batch = engine.build_batch([MESH[:9000], MESH[9000:18000]], options, device)
    for part, got in zip((MESH[:9000], MESH[9000:18000]), batch, strict=True):
        assert_same_arrays(got, engine.build(part, options, default_device_fresh(device)))


def default_device_fresh(device: Device) -> Device:
    """``device`` with an empty pool (the reference build takes fresh buffers)."""
    pool_for(device).clear()
    return device


def test_a_failed_build_gives_nothing_back(device: Device) -> None:
    pool = pool_for(device)
    pool.clear()
    with pytest.raises(RuntimeError, match="simulated"), \
            DeviceBuild(MESH, BuildOptions(), device) as build:
        assert build._taken, "the build should hold pooled buffers"
        raise RuntimeError("simulated failure mid-build")
    assert pool.free_bytes == 0
    with DeviceBuild(MESH, BuildOptions(), device) as build:
        held = sum(b.size for b in build._taken)
    assert pool.free_bytes == held > 0
