"""Content-addressed cache of build answers: the same request is never built twice.

Two keys lead to one entry (both blake2b, 256 bits):

* the **body key**: the request body's bytes, the format it is read as and the validated
  options. The body is hashed while it streams in (:meth:`ResponseCache.hasher`), so a
  repeated request is answered as soon as its last byte arrives, without parsing.
* the **triangle key**: the validated triangles (after ``drop_invalid``), the number of
  dropped triangles and the options, so one mesh sent in another encoding (a PLY, then raw
  triangles) is a hit too. It costs one hash of the triangle array on a body-key miss
  (none for raw bodies: their bytes *are* the triangles).

The value is the serialized answer (:class:`CacheEntry`): the wire blob, the statistics it
carries and the id of the tree in the tree store. Entries are evicted least recently used
first once their bytes would exceed ``max_bytes`` (``CLBVH_CACHE_BYTES``; ``0`` disables the
cache). A build's output depends only on the triangles and the options (builds are
deterministic), so an entry never goes stale.

Thread-safe: every method takes the cache's lock; hashing happens outside it.
"""

from __future__ import annotations

import hashlib
import json
import threading
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ..engine.options import BuildOptions

if TYPE_CHECKING:  # pragma: no cover
    from .store import TreeStore

#: Bytes of bookkeeping charged per entry on top of its blob and statistics.
ENTRY_OVERHEAD = 512
DIGEST_SIZE = 32
#: Part of every key: bumped whenever the bytes a key names change (3: the sweep's small
#: subtrees are numbered depth first), so a shared store never serves another version's.
_VERSION = b"clbvh-cache-3"


def hasher() -> Any:
    """A fresh blake2b hash object for a body (``update`` it chunk by chunk)."""
    return hashlib.blake2b(digest_size=DIGEST_SIZE)


def digest(data: bytes | bytearray | memoryview | np.ndarray) -> bytes:
    """blake2b of ``data``'s bytes (an array's C-order bytes)."""
    if isinstance(data, np.ndarray):
        data = memoryview(np.ascontiguousarray(data)).cast("B")
    return hashlib.blake2b(data, digest_size=DIGEST_SIZE).digest()


def _options_bytes(options: BuildOptions) -> bytes:
    return json.dumps(options.to_dict(), sort_keys=True, separators=(",", ":")).encode()


def body_key(body_digest: bytes, fmt: str | None, options: BuildOptions) -> str:
    """Key of a request: its body (digest), the format it is read as (None: sniffed) and
    the validated options."""
    parts = (_VERSION, b"body", (fmt or "").encode(), _options_bytes(options), body_digest)
    return hashlib.blake2b(b"\0".join(parts), digest_size=DIGEST_SIZE).hexdigest()


def triangles_key(triangles_digest: bytes, dropped: int, options: BuildOptions) -> str:
    """Key of a validated mesh: its (T,3,3) float32 triangles (digest), how many were
    dropped (the statistics report it) and the options."""
    parts = (_VERSION, b"triangles", str(int(dropped)).encode(), _options_bytes(options),
             triangles_digest)
    return hashlib.blake2b(b"\0".join(parts), digest_size=DIGEST_SIZE).hexdigest()


@dataclass
class CacheEntry:
    """A serialized build answer."""

    #: The wire blob (``application/x-clbvh-bvh``), identical for every hit: the encoder's
    #: read-only buffer (``wire.encode_buffer``), or ``b""`` when only JSON was asked for.
    blob: bytes | memoryview
    #: The statistics as JSON-ready values (what the blob carries).
    stats: dict[str, object]
    triangle_count: int
    #: The tree in the tree store (None: store off, or the tree was evicted).
    tree_id: str | None = None
    keys: set[str] = field(default_factory=set)
    #: Where a blob not held in ``blob`` is read from, chunk by chunk (a large answer in
    #: Redis: ``redis_cache.ChunkSource``); None: ``blob`` is the answer.
    source: Any = None

    @property
    def nbytes(self) -> int:
        # The statistics are a copy of what the blob carries: count them once more, roughly.
        return len(self.blob) + 2 * ENTRY_OVERHEAD + 64 * len(self.keys)


class ResponseCache:
    """Thread-safe LRU map from request keys to :class:`CacheEntry`, bounded by bytes."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = int(max_bytes)
        self._lock = threading.Lock()
        self._entries: OrderedDict[int, CacheEntry] = OrderedDict()  # id(entry) -> entry
        self._index: dict[str, CacheEntry] = {}
        self._bytes = 0
        #: Hits by key kind ("body", "triangles"), misses, evictions (LRU), and answers too
        #: large to keep.
        self.hits: dict[str, int] = {"body": 0, "triangles": 0}
        self.misses = 0
        self.evictions = 0
        self.too_large = 0

    @property
    def enabled(self) -> bool:
        return self.max_bytes > 0

    @property
    def bytes(self) -> int:
        return self._bytes

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, key: str | None, kind: str) -> CacheEntry | None:
        """The entry for ``key`` (now the most recently used), counting a hit of ``kind``;
        None (nothing counted) if absent. Count the miss with :meth:`miss`."""
        if key is None or not self.enabled:
            return None
        with self._lock:
            entry = self._index.get(key)
            if entry is None:
                return None
            self._entries.move_to_end(id(entry))
            self.hits[kind] = self.hits.get(kind, 0) + 1
            return entry

    def miss(self) -> None:
        with self._lock:
            self.misses += 1

    def put(self, keys: list[str | None], entry: CacheEntry) -> bool:
        """Keep ``entry`` under every key given; False if it does not fit (or cache off)."""
        if not self.enabled:
            return False
        with self._lock:
            for key in keys:
                if key is not None and key not in self._index:
                    entry.keys.add(key)
            if not entry.keys:  # every key already names an entry (a concurrent twin)
                return False
            size = entry.nbytes
            if size > self.max_bytes:
                self.too_large += 1
                return False
            while self._entries and self._bytes + size > self.max_bytes:
                self._evict_oldest()
            for key in entry.keys:
                self._index[key] = entry
            self._entries[id(entry)] = entry
            self._bytes += size
            return True

    def alias(self, key: str | None, entry: CacheEntry) -> None:
        """Also find ``entry`` under ``key`` (a body key whose triangles were a hit)."""
        if key is None or not self.enabled:
            return
        with self._lock:
            if id(entry) not in self._entries or key in self._index:
                return
            self._bytes -= entry.nbytes
            entry.keys.add(key)
            self._index[key] = entry
            self._bytes += entry.nbytes

    def _evict_oldest(self) -> None:
        _, entry = self._entries.popitem(last=False)
        for key in entry.keys:
            if self._index.get(key) is entry:
                del self._index[key]
        self._bytes -= entry.nbytes
        self.evictions += 1


# ------------------------------------------------------------------------------ metrics


class ReuseCollector:
    """Prometheus collector of the cache's and the tree store's own counters (read at
    scrape time, so the counts have one source of truth)."""

    def __init__(self, cache: ResponseCache, trees: TreeStore) -> None:
        self.cache = cache
        self.trees = trees

    def collect(self) -> Iterator[Any]:
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

        cache, trees = self.cache, self.trees
        hits = CounterMetricFamily("clbvh_cache_hits", "Build requests answered from the "
                                   "cache, by the key that matched (body or triangles).",
                                   labels=["key"])
        for kind, count in sorted(cache.hits.items()):
            hits.add_metric([kind], count)
        yield hits
        yield CounterMetricFamily("clbvh_cache_misses", "Build requests the cache could "
                                  "not answer (built).", value=cache.misses)
        yield CounterMetricFamily("clbvh_cache_evictions", "Cache entries evicted to stay "
                                  "within CLBVH_CACHE_BYTES.", value=cache.evictions)
        yield GaugeMetricFamily("clbvh_cache_bytes", "Bytes held by the cache.",
                                value=cache.bytes)
        yield GaugeMetricFamily("clbvh_cache_entries", "Answers held by the cache.",
                                value=len(cache))
        yield GaugeMetricFamily("clbvh_cache_capacity_bytes", "CLBVH_CACHE_BYTES.",
                                value=cache.max_bytes)
        yield GaugeMetricFamily("clbvh_trees_stored", "Trees kept for refits.",
                                value=len(trees))
        yield GaugeMetricFamily("clbvh_tree_store_bytes", "Bytes held by the tree store.",
                                value=trees.bytes)
        evicted = CounterMetricFamily("clbvh_tree_evictions", "Trees dropped from the store, "
                                      "by reason (lru: memory bound, ttl: expired).",
                                      labels=["reason"])
        for reason, count in sorted(trees.evictions.items()):
            evicted.add_metric([reason], count)
        yield evicted
        yield CounterMetricFamily("clbvh_refits", "Successful refits.", value=trees.refits)
