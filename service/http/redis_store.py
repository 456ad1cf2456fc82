"""The tree store in Redis (``CLBVH_REDIS_URL``): a tree built on one replica or worker
refits on any other, and on a replica started after the first one died. The interface of
the in-process :class:`~.store.TreeStore`.

A tree is a hash, ``clbvh:tree:<id>`` (``meta``: JSON of the triangle count, options,
build statistics, array lengths and chunk count; ``refits``: a counter), and the
topology's four int32 arrays, one after the other, in chunks ``clbvh:tree:<id>:c:<i>``
(``redis_chunks.py``: staged, then renamed into place in the ``MULTI``/``EXEC`` that
writes the hash and every expiry). Its TTL is ``CLBVH_TREE_TTL_SECONDS``, restarted on
every use, so Redis expires idle trees itself; under memory pressure ``allkeys-lru``
evicts them (docker/README.md); a tree missing a chunk reads as gone.
``CLBVH_TREE_STORE_BYTES`` still bounds one tree and ``0`` still turns the store off.

Redis failing: a build's answer carries no tree id (the build succeeds), a refit raises
:class:`~.redis_link.StoreUnavailable` (503 with ``Retry-After``), never a 404 that would
tell the client its tree is gone.
"""

from __future__ import annotations

import contextlib
import json
import time
from typing import Any

import numpy as np

from ..engine.options import BuildOptions
from ..engine.topology import Topology
from . import redis_chunks
from .redis_link import PREFIX, RedisLink, StoreUnavailable
from .store import StoredTree, new_tree_id

_TREE = PREFIX + "tree:"
_ARRAYS = ("left", "first", "count", "prim_index")


class RedisTreeStore:
    """Trees by id in Redis, expiring after an idle TTL."""

    def __init__(self, link: RedisLink, max_bytes: int, ttl_seconds: float) -> None:
        self.link = link
        self.max_bytes = int(max_bytes)
        self.ttl_seconds = float(ttl_seconds)
        #: Redis expires and evicts: this process sees neither.
        self.evictions: dict[str, int] = {"lru": 0, "ttl": 0}
        self.refits = 0

    @property
    def enabled(self) -> bool:
        return self.max_bytes > 0

    @property
    def bytes(self) -> int:
        return 0  # held by Redis

    def __len__(self) -> int:
        return 0

    def _ttl_ms(self) -> int:
        return max(1, int(self.ttl_seconds * 1000))

    def admits(self, nbytes: int) -> bool:
        return self.enabled and nbytes <= self.max_bytes

    def put(self, topology: Topology, options: BuildOptions,
            build_stats: dict[str, object], tree_id: str | None = None) -> str | None:
        if not self.admits(topology.nbytes):
            return None
        tree_id = tree_id or new_tree_id()
        keep = {key: build_stats[key] for key in build_stats
                if key not in ("phase_seconds", "levels")}
        arrays = [np.ascontiguousarray(getattr(topology, name), np.int32) for name in _ARRAYS]
        packed = np.concatenate(arrays)

        def write(client: Any) -> None:
            staged = redis_chunks.stage(client, packed)
            meta = json.dumps({"triangle_count": topology.triangle_count,
                               "options": options.to_dict(), "build_stats": keep,
                               "created": time.time(), "chunks": len(staged),
                               "lengths": [int(a.shape[0]) for a in arrays]}, default=str)
            with client.pipeline(transaction=True) as pipe:
                redis_chunks.publish(pipe, staged, _TREE + tree_id, self._ttl_ms())
                pipe.hset(_TREE + tree_id, mapping={"meta": meta, "refits": 0})
                pipe.pexpire(_TREE + tree_id, self._ttl_ms())
                pipe.execute()

        try:
            self.link.call("tree_put", write)
        except StoreUnavailable:
            return None  # the answer goes out without a tree id
        return tree_id

    def get(self, tree_id: str) -> StoredTree | None:
        """The tree (its TTL restarted), None if unknown or expired; raises
        :class:`StoreUnavailable` when Redis does not answer."""
        key = _TREE + tree_id

        def read(client: Any) -> tuple[dict[str, Any], int, bytes] | None:
            meta, refits = client.hmget(key, ["meta", "refits"])
            if meta is None:
                return None
            fields = json.loads(meta)
            packed = redis_chunks.fetch(client, key, fields["chunks"])
            if packed is None:  # a chunk was evicted: the tree is gone
                return None
            self._expire_later(client, key, fields["chunks"])
            return fields, int(refits or 0), packed

        found = self.link.call("tree_get", read)
        if found is None:
            return None
        fields, refits, packed = found
        ends = np.cumsum(fields["lengths"])[:-1]
        left, first, count, prim_index = np.split(np.frombuffer(packed, np.int32), ends)
        topology = Topology(left=left, first=first, count=count, prim_index=prim_index,
                            triangle_count=int(fields["triangle_count"]))
        options = BuildOptions(**fields["options"])
        return StoredTree(tree_id, topology, options, fields["build_stats"],
                          topology.nbytes, time.monotonic(), refits,
                          float(fields["created"]))

    def _expire_later(self, client: Any, key: str, chunks: int) -> int:
        """Restart the TTL of the tree's hash and chunks; how many of them exist."""
        with client.pipeline(transaction=False) as pipe:
            for name in [key, *redis_chunks.chunk_keys(key, chunks)]:
                pipe.pexpire(name, self._ttl_ms())
            return sum(bool(done) for done in pipe.execute())

    def touch(self, tree_id: str | None) -> bool:
        if tree_id is None:
            return False
        key = _TREE + tree_id

        def touch(client: Any) -> bool:
            meta = client.hget(key, "meta")
            if meta is None:
                return False
            chunks = json.loads(meta)["chunks"]
            return self._expire_later(client, key, chunks) == chunks + 1

        try:
            return bool(self.link.call("tree_touch", touch))
        except StoreUnavailable:
            return True  # unknown: do not rebuild the tree into a store that is down

    def record_refit(self, tree: StoredTree) -> None:
        tree.refits += 1
        self.refits += 1
        with contextlib.suppress(StoreUnavailable):  # a count, not the refit: it stands
            self.link.call("tree_refit",
                           lambda client: client.hincrby(_TREE + tree.tree_id, "refits", 1))
