"""The tree store in Redis (``CLBVH_REDIS_URL``): a tree built on one replica or worker
refits on any other, and on a replica started after the first one died. The interface of
the in-process :class:`~.store.TreeStore`.

A tree is one hash, ``clbvh:tree:<id>``: ``meta`` (JSON: triangle count, options, build
statistics, refit count) and the topology's four int32 arrays, written with its expiry in
one ``MULTI``/``EXEC`` transaction. Its TTL is ``CLBVH_TREE_TTL_SECONDS``, restarted on
every use (``GETEX``-like: ``EXPIRE`` in the read's transaction), so Redis expires idle
trees itself; under memory pressure ``allkeys-lru`` evicts them (docker/README.md).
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
from ..engine.refit import Topology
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
        meta = json.dumps({"triangle_count": topology.triangle_count,
                           "options": options.to_dict(), "build_stats": keep,
                           "created": time.time()}, default=str)
        mapping: dict[str, bytes | str] = {"meta": meta}
        for name in _ARRAYS:
            mapping[name] = np.ascontiguousarray(getattr(topology, name), np.int32).tobytes()

        def write(client: Any) -> None:
            with client.pipeline(transaction=True) as pipe:
                pipe.hset(_TREE + tree_id, mapping=mapping)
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

        def read(client: Any) -> list[Any]:
            with client.pipeline(transaction=True) as pipe:
                pipe.hmget(key, ["meta", "refits", *_ARRAYS])
                pipe.pexpire(key, self._ttl_ms())
                return pipe.execute()

        (meta, refits, *arrays), _ = self.link.call("tree_get", read)
        if meta is None or any(array is None for array in arrays):
            return None
        fields = json.loads(meta)
        left, first, count, prim_index = (np.frombuffer(a, dtype=np.int32) for a in arrays)
        topology = Topology(left=left, first=first, count=count, prim_index=prim_index,
                            triangle_count=int(fields["triangle_count"]))
        options = BuildOptions(**fields["options"])
        return StoredTree(tree_id, topology, options, fields["build_stats"],
                          topology.nbytes, time.monotonic(), int(refits or 0),
                          float(fields["created"]))

    def touch(self, tree_id: str | None) -> bool:
        if tree_id is None:
            return False
        try:
            return bool(self.link.call(
                "tree_touch", lambda client: client.pexpire(_TREE + tree_id, self._ttl_ms())))
        except StoreUnavailable:
            return True  # unknown: do not rebuild the tree into a store that is down

    def record_refit(self, tree: StoredTree) -> None:
        tree.refits += 1
        self.refits += 1
        with contextlib.suppress(StoreUnavailable):  # a count, not the refit: it stands
            self.link.call("tree_refit",
                           lambda client: client.hincrby(_TREE + tree.tree_id, "refits", 1))
