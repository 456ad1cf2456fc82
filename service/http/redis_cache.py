"""The response cache in Redis (``CLBVH_REDIS_URL``): every replica and worker sees every
answer. The same keys and :class:`~.cache.CacheEntry` as the in-process
:class:`~.cache.ResponseCache`, the same methods, so the app does not tell them apart.

Layout: ``clbvh:cache:k:<key>`` names an entry id; ``clbvh:cache:e:<id>`` is the answer's
JSON (statistics, triangle count, tree id, chunk count) and ``clbvh:cache:e:<id>:c:<i>``
its wire blob in chunks (``redis_chunks.py``: staged first, then renamed into place in
the ``MULTI``/``EXEC`` transaction that also writes the entry and its keys), so no reader
ever sees a key without its whole entry (a half-written answer is never served). Nothing
expires: a build's answer never goes stale; Redis's ``maxmemory`` with
``maxmemory-policy allkeys-lru`` evicts (docker/README.md), and a key whose entry was
evicted is a miss. ``CLBVH_CACHE_BYTES`` still bounds one answer (larger ones are not
kept) and ``0`` still turns the cache off.

A hit on an answer of several chunks is not read whole first: the entry carries a
:class:`ChunkSource` and the answer streams chunk by chunk as Redis returns them (its
length is known, so the answer has a ``Content-Length``). A chunk gone mid-answer (evicted
since the lookup checked them all, or Redis failing) cuts the answer, which the client
sees as a broken connection and retries, and drops the entry so the retry builds.

Redis failing is a miss (counted as ``bypassed``), never an error of the build.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any

from starlette.concurrency import run_in_threadpool

from . import redis_chunks
from .cache import CacheEntry, digest, hasher
from .redis_link import PREFIX, RedisLink, StoreUnavailable

_KEY = PREFIX + "cache:k:"
_ENTRY = PREFIX + "cache:e:"


@dataclass
class ChunkSource:
    """The chunks of one cached answer in Redis."""

    link: RedisLink
    entry_id: str
    chunks: int
    length: int

    @property
    def prefix(self) -> str:
        return _ENTRY + self.entry_id

    def read(self) -> bytes:
        """The whole blob (:class:`StoreUnavailable` if a chunk is gone)."""
        blob = self.link.call("cache_read", lambda client: redis_chunks.fetch(
            client, self.prefix, self.chunks))
        if blob is None:
            self._drop()
            raise StoreUnavailable("a cached answer lost a chunk while it was read")
        return blob

    async def stream(self) -> AsyncIterator[bytes]:
        for name in redis_chunks.chunk_keys(self.prefix, self.chunks):
            piece = await run_in_threadpool(self._chunk, name)
            if piece is None:  # cut the answer: the client retries, and the retry builds
                await run_in_threadpool(self._drop)
                raise StoreUnavailable("a cached answer lost a chunk while it was sent")
            yield piece

    def _chunk(self, name: str) -> bytes | None:
        try:
            return self.link.call("cache_stream", lambda client: client.get(name))
        except StoreUnavailable:
            return None

    def _drop(self) -> None:
        with contextlib.suppress(StoreUnavailable):
            self.link.call("cache_drop", lambda client: client.delete(self.prefix))


class RedisResponseCache:
    """Answers by request key in Redis; the interface of :class:`~.cache.ResponseCache`."""

    hasher = staticmethod(hasher)
    digest = staticmethod(digest)

    def __init__(self, link: RedisLink, max_bytes: int) -> None:
        self.link = link
        self.max_bytes = int(max_bytes)
        self.hits: dict[str, int] = {"body": 0, "triangles": 0}
        self.misses = 0
        #: Never held by this process: Redis evicts (its own INFO counts them).
        self.evictions = 0
        self.too_large = 0
        #: Lookups and writes skipped because Redis failed (the build went on without).
        self.bypassed = 0

    @property
    def enabled(self) -> bool:
        return self.max_bytes > 0

    @property
    def bytes(self) -> int:
        return 0  # held by Redis: see its INFO memory

    def __len__(self) -> int:
        return 0

    def get(self, key: str | None, kind: str) -> CacheEntry | None:
        if key is None or not self.enabled:
            return None

        def read(client: Any) -> tuple[dict[str, Any], bytes | ChunkSource] | None:
            entry_id = client.get(_KEY + key)
            if entry_id is None:
                return None
            prefix = _ENTRY + entry_id.decode()
            meta = client.get(prefix)
            if meta is None:  # the entry was evicted before its key
                return None
            fields = json.loads(meta)
            count = int(fields["chunks"])
            if count == 1:
                blob = redis_chunks.fetch(client, prefix, 1)
                return None if blob is None else (fields, blob)
            if client.exists(*redis_chunks.chunk_keys(prefix, count)) != count:
                return None  # a chunk was evicted: a miss
            return fields, ChunkSource(self.link, entry_id.decode(), count,
                                       int(fields["length"]))

        try:
            found = self._call("cache_get", read)
        except StoreUnavailable:
            return None
        if found is None:
            return None
        fields, blob = found
        self.hits[kind] = self.hits.get(kind, 0) + 1
        if isinstance(blob, ChunkSource):
            return CacheEntry(b"", fields["stats"], int(fields["triangle_count"]),
                              fields.get("tree_id"), keys={key}, source=blob)
        return CacheEntry(blob, fields["stats"], int(fields["triangle_count"]),
                          fields.get("tree_id"), keys={key})

    def miss(self) -> None:
        self.misses += 1

    def put(self, keys: list[str | None], entry: CacheEntry) -> bool:
        if not self.enabled:
            return False
        named = [key for key in keys if key is not None]
        if not named:
            return False
        if entry.nbytes > self.max_bytes:
            self.too_large += 1
            return False
        entry_id = named[-1]  # the triangles key when there is one: any encoding finds it

        def write(client: Any) -> None:
            staged = redis_chunks.stage(client, entry.blob)
            meta = json.dumps({"stats": entry.stats, "triangle_count": entry.triangle_count,
                               "tree_id": entry.tree_id, "chunks": len(staged),
                               "length": len(memoryview(entry.blob).cast("B"))})
            with client.pipeline(transaction=True) as pipe:
                redis_chunks.publish(pipe, staged, _ENTRY + entry_id, None)
                pipe.set(_ENTRY + entry_id, meta)
                for key in named:
                    pipe.set(_KEY + key, entry_id)
                pipe.execute()

        try:
            self._call("cache_put", write)
        except StoreUnavailable:
            return False
        entry.keys.update(named)
        return True

    def alias(self, key: str | None, entry: CacheEntry) -> None:
        if key is None or not self.enabled or not entry.keys:
            return
        source = next(iter(entry.keys))

        def link_key(client: Any) -> None:
            entry_id = client.get(_KEY + source)
            if entry_id is not None:
                client.set(_KEY + key, entry_id, nx=True)

        try:
            self._call("cache_alias", link_key)
        except StoreUnavailable:
            return

    def _call(self, operation: str, function: Any) -> Any:
        try:
            return self.link.call(operation, function)
        except StoreUnavailable:
            self.bypassed += 1
            raise
