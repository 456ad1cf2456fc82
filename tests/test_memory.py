"""The host buffer pool (client/memory.py): a buffer goes back only when nothing can reach
it, comes back with its pages mapped, and pooled memory never changes what is written."""

from __future__ import annotations

import gc
import threading

import numpy as np
import pytest
from clbvh.client import memory, wire
from clbvh.client.memory import MIN_POOLED_BYTES, HostPool, size_class

BIG = 3 * MIN_POOLED_BYTES


def _address(array: np.ndarray) -> int:
    return int(array.__array_interface__["data"][0])


def test_small_buffers_are_not_pooled() -> None:
    pool = HostPool(1 << 30)
    small = pool.take(MIN_POOLED_BYTES - 1)
    assert small.nbytes == MIN_POOLED_BYTES - 1
    del small
    gc.collect()
    assert pool.free_bytes == 0 and pool.mapped == 0


def test_a_lease_returns_only_after_its_last_view_is_gone() -> None:
    pool = HostPool(1 << 30)
    lease = pool.take(BIG)
    address = _address(lease)
    # Every way the service and the client hold on to a buffer.
    sliced = memoryview(lease)[10:1000].toreadonly()
    holders = [sliced, lease.view(np.int32).reshape(-1, 4)[7:], np.frombuffer(sliced, np.uint8)]
    del lease, sliced
    while holders:
        assert pool.free_bytes == 0, f"given back while {len(holders)} views remain"
        holders.pop()
    gc.collect()
    assert pool.free_bytes == size_class(BIG)
    again = pool.take(BIG - 100)  # the same class
    assert _address(again) == address
    assert (pool.reused, pool.mapped) == (1, 1)


def test_live_leases_never_share_memory_across_threads() -> None:
    pool = HostPool(1 << 30)
    live: dict[int, int] = {}
    lock = threading.Lock()
    clashes: list[int] = []

    def worker(seed: int) -> None:
        rng = np.random.default_rng(seed)
        for _ in range(40):
            lease = pool.take(int(rng.integers(MIN_POOLED_BYTES, BIG)))
            start = _address(lease)
            with lock:
                if start in live:
                    clashes.append(start)
                live[start] = seed
            lease[:: 4096] = seed  # touch it while it is ours
            assert (lease[:: 4096] == seed).all()
            with lock:
                del live[start]
            del lease

    threads = [threading.Thread(target=worker, args=(seed,)) for seed in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not clashes
    assert pool.reused > 0  # the point of the pool: later leases found free buffers


def test_the_free_lists_stay_under_the_cap() -> None:
    cap = 2 * size_class(BIG)
    pool = HostPool(cap)
    leases = [pool.take(BIG) for _ in range(5)]
    del leases
    gc.collect()
    assert pool.free_bytes == cap
    off = HostPool(0)
    lease = off.take(BIG)
    del lease
    gc.collect()
    assert off.free_bytes == 0


def test_a_blob_written_into_reused_dirty_memory_is_the_same_blob(monkeypatch) -> None:
    """Reused buffers hold their last user's bytes; the encoder must write every byte."""
    rng = np.random.default_rng(5)
    triangles = rng.random((40_000, 3, 3), dtype=np.float32)
    from clbvh.service import engine

    result = engine.build(triangles)
    arrays = result.arrays()
    fresh = bytes(wire.encode_buffer(arrays, result.stats))
    assert len(fresh) >= MIN_POOLED_BYTES
    pool = HostPool(1 << 30)
    monkeypatch.setattr(memory, "HOST_POOL", pool)
    for _ in range(2):  # poison whatever class the blob will take, then give it back
        dirty = pool.take(len(fresh))
        dirty[:] = 0xFF
        del dirty
    gc.collect()
    again = wire.encode_buffer(arrays, result.stats)
    assert pool.reused >= 1
    assert bytes(again) == fresh
    decoded, _ = wire.decode(again)
    for name in wire.ARRAY_NAMES:
        np.testing.assert_array_equal(decoded[name], arrays[name])


@pytest.mark.parametrize("shape, dtype", [((300_000, 3), np.float32), ((1 << 19,), np.int32)])
def test_host_arrays_have_the_asked_shape_and_type(shape, dtype) -> None:
    array = memory.host_array(shape, dtype)
    assert array.shape == shape and array.dtype == dtype and array.flags.c_contiguous
    array[...] = 7
    assert (array == 7).all()


def test_the_tree_store_keeps_copies_so_the_build_buffers_go_back() -> None:
    """A stored tree must not hold the build's pooled arrays for its lifetime (every later
    build of that size would otherwise map fresh memory inside its device time)."""
    from clbvh.service.engine.options import BuildOptions
    from clbvh.service.engine.refit import Topology
    from clbvh.service.http.store import TreeStore

    pool = HostPool(1 << 30)
    n = MIN_POOLED_BYTES  # int32 arrays of 4 MiB each
    arrays = {}
    for name in ("left", "first", "count", "prim_index"):
        lease = pool.take(4 * n).view(np.int32)
        lease[:] = np.arange(n, dtype=np.int32) % 1000 - (name == "left")
        arrays[name] = lease
    expected = {name: value.copy() for name, value in arrays.items()}
    store = TreeStore(1 << 30, 600.0)
    tree_id = store.put(Topology.of(arrays), BuildOptions(), {"sah_cost": 1.0})
    del arrays, lease
    gc.collect()
    assert pool.free_bytes == 4 * size_class(4 * n)  # every build buffer is back
    kept = store.get(tree_id)
    assert kept is not None
    for name, value in expected.items():
        np.testing.assert_array_equal(getattr(kept.topology, name), value)


@pytest.mark.parametrize("module", ["clbvh.client.memory", "clbvh.client.protocol"])
def test_the_shared_client_modules_load_nothing_else_of_the_client(module: str) -> None:
    """The engine imports the host allocator (and may import the protocol's names) without
    the wire format or httpx: in a fresh interpreter, importing either loads no other client
    module."""
    import subprocess
    import sys

    probe = (f"import sys, {module}; "
             "print(' '.join(sorted(m for m in sys.modules "
             "if m.startswith('clbvh.') or m == 'httpx')))")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          timeout=60, check=True)
    assert done.stdout.split() == sorted({"clbvh.client", module})


def test_row_items_views_whole_rows_as_items() -> None:
    rows = np.arange(12, dtype=np.float32).reshape(4, 3)
    items = memory.row_items(rows)
    assert items.shape == (4,) and items.base is not None  # a view, not a copy
    target = np.zeros((4, 4), np.float32)  # differently strided: a float4 per row
    memory.row_items(target[:, :3])[:] = items  # written through the strided view
    np.testing.assert_array_equal(memory.row_items(np.ascontiguousarray(target[:, :3])), items)
    assert wire.row_items is memory.row_items  # the wire's name stays, for now
