"""The response cache and the tree store in a real Redis (``redis-server`` on a free
loopback port): round trips, shared between two stores, expiry by Redis's TTL, a Redis
that is down (fast failures, counted, degraded, then back), and ``clbvh serve`` refusing
``--workers`` without Redis."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from clbvh.service.engine.options import BuildOptions
from clbvh.service.engine.topology import Topology
from clbvh.service.http.cache import CacheEntry
from clbvh.service.http.redis_link import StoreUnavailable
from clbvh.service.http.reuse import reuse_for
from clbvh.service.http.settings import Settings
from local_servers import free_port, needs_redis, running_redis

pytestmark = needs_redis


def _topology(nodes: int = 7) -> Topology:
    left = np.array([1, 3, 5, -1, -1, -1, -1][:nodes], dtype=np.int32)
    first = np.arange(nodes, dtype=np.int32)
    count = np.where(left < 0, 1, 0).astype(np.int32)
    return Topology(left=left, first=first, count=count,
                    prim_index=np.arange(4, dtype=np.int32)[::-1].copy(), triangle_count=4)


def blob_of(entry: CacheEntry) -> bytes:
    """An entry's whole blob: held, or read from its Redis chunks."""
    return bytes(entry.blob) if entry.source is None else entry.source.read()


def _stores(url: str, **settings: object):
    return reuse_for(Settings(redis_url=url, redis_timeout_seconds=0.2,
                              redis_retry_seconds=0.3, **settings))


def test_two_stores_share_answers_and_trees() -> None:
    with running_redis() as redis:
        one, two = _stores(redis.url), _stores(redis.url)
        blob = bytes(range(256)) * 1000
        entry = CacheEntry(blob, {"sah_cost": 1.5}, 4, "tree-1")
        assert one.cache.put(["body-key", "tri-key"], entry)
        got = two.cache.get("body-key", "body")
        assert got is not None and bytes(got.blob) == blob and got.stats == {"sah_cost": 1.5}
        assert got.triangle_count == 4 and got.tree_id == "tree-1"
        assert two.cache.hits["body"] == 1 and two.cache.get("other", "body") is None
        two.cache.alias("third-key", got)
        assert bytes(one.cache.get("third-key", "body").blob) == blob

        topology = _topology()
        options = BuildOptions(bins=16)
        tree_id = one.trees.put(topology, options, {"sah_cost": 2.0, "levels": [1, 2]})
        tree = two.trees.get(tree_id)
        assert tree is not None and tree.options == options
        assert tree.build_stats == {"sah_cost": 2.0}  # per-level figures are not kept
        for name in ("left", "first", "count", "prim_index"):
            assert np.array_equal(getattr(tree.topology, name), getattr(topology, name))
        assert tree.topology.triangle_count == 4
        two.trees.record_refit(tree)
        assert one.trees.get(tree_id).refits == 1
        assert two.trees.get("no-such-tree") is None
        assert one.status() == {"store": "redis"}


def test_trees_expire_by_redis_ttl_restarted_on_use() -> None:
    with running_redis() as redis:
        store = _stores(redis.url, tree_ttl_seconds=0.6).trees
        tree_id = store.put(_topology(), BuildOptions(), {})
        for _ in range(3):  # each use restarts the TTL
            time.sleep(0.3)
            assert store.get(tree_id) is not None
        assert store.touch(tree_id)
        time.sleep(0.9)
        assert store.get(tree_id) is None and not store.touch(tree_id)


def test_a_redis_that_is_down_fails_fast_then_recovers() -> None:
    port = free_port()
    reuse = _stores(f"redis://127.0.0.1:{port}/0")
    started = time.monotonic()
    assert reuse.cache.get("key", "body") is None  # a miss, not an error
    assert not reuse.cache.put(["key"], CacheEntry(b"x", {}, 1))
    assert reuse.trees.put(_topology(), BuildOptions(), {}) is None  # no tree id
    with pytest.raises(StoreUnavailable) as caught:
        reuse.trees.get("some-id")
    assert caught.value.kind == "store_unavailable"
    assert time.monotonic() - started < 2.0  # timeouts are short, then calls fail at once
    assert reuse.status()["store"] == "degraded"
    assert reuse.cache.bypassed >= 2 and sum(reuse.redis.errors.values()) >= 4
    with running_redis(port=port):
        time.sleep(0.4)  # past the retry interval
        assert reuse.cache.put(["key"], CacheEntry(b"x", {}, 1))
        assert reuse.status() == {"store": "redis"}
        assert bytes(reuse.cache.get("key", "body").blob) == b"x"


def test_a_reader_never_sees_a_key_without_its_whole_entry() -> None:
    # MULTI/EXEC: polled while 8 MiB answers are written, a key is absent or complete.
    with running_redis() as redis:
        writer, reader = _stores(redis.url), _stores(redis.url)
        blobs = [np.random.default_rng(seed).bytes(8 << 20) for seed in range(4)]
        stop = threading.Event()
        seen: list[bool] = []

        def poll() -> None:
            while not stop.is_set():
                for index in range(len(blobs)):
                    got = reader.cache.get(f"tri-{index}", "triangles")
                    if got is not None:
                        seen.append(got.source is not None and blob_of(got) == blobs[index])

        thread = threading.Thread(target=poll)
        thread.start()
        try:
            for index, blob in enumerate(blobs):
                assert writer.cache.put([f"body-{index}", f"tri-{index}"],
                                        CacheEntry(blob, {"n": index}, 9))
            time.sleep(0.1)
        finally:
            stop.set()
            thread.join(timeout=10)
        assert seen and all(seen)


def test_workers_without_redis_are_refused() -> None:
    done = subprocess.run([sys.executable, "-m", "clbvh.service.cli", "serve", "--port", "0",
                           "--workers", "2"], capture_output=True, text=True, timeout=60,
                          stdin=subprocess.DEVNULL)
    assert done.returncode == 2
    assert "--workers 2 needs --redis-url" in done.stderr


def test_large_values_go_in_chunks_and_a_lost_chunk_is_a_miss() -> None:
    from clbvh.service.http.redis_chunks import CHUNK_BYTES

    with running_redis() as redis:
        reuse = _stores(redis.url)
        client = reuse.redis.client
        blob = np.random.default_rng(1).bytes(2 * CHUNK_BYTES + 5)
        assert reuse.cache.put(["k-big"], CacheEntry(blob, {}, 3))
        entry_id = client.get("clbvh:cache:k:k-big").decode()
        chunks = sorted(client.keys(f"clbvh:cache:e:{entry_id}:c:*"))
        assert len(chunks) == 3 and max(len(client.get(c)) for c in chunks) == CHUNK_BYTES
        assert not client.keys("clbvh:stage:*")  # every staged chunk was published
        assert all(client.pttl(c) == -1 for c in chunks)  # answers never expire
        streamed = reuse.cache.get("k-big", "body")
        assert streamed.source is not None and streamed.source.length == len(blob)
        assert blob_of(streamed) == blob

        async def received() -> bytes:
            return b"".join([piece async for piece in streamed.source.stream()])

        assert asyncio.run(received()) == blob
        client.delete(chunks[1])  # as allkeys-lru may do
        with pytest.raises(StoreUnavailable):  # mid-answer: the answer is cut
            asyncio.run(received())
        assert reuse.cache.get("k-big", "body") is None  # and the entry dropped

        tree_id = reuse.trees.put(_topology(), BuildOptions(), {})
        tree_chunks = client.keys(f"clbvh:tree:{tree_id}:c:*")
        assert tree_chunks and all(0 < client.pttl(c) <= 3600_000 for c in tree_chunks)
        assert reuse.trees.touch(tree_id)
        client.delete(*tree_chunks)
        assert reuse.trees.get(tree_id) is None and not reuse.trees.touch(tree_id)
