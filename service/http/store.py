"""Built trees kept addressable by id, for refits (``POST /v1/bvh/{id}/refit``).

A :class:`TreeStore` maps a random id (the ``X-Clbvh-Tree-Id`` of a build's answer) to what a
refit needs: the tree's :class:`~clbvh.service.engine.topology.Topology`, the build options and the
build's statistics. It lives in the service process's memory, bounded two ways:

* **memory**: at most ``max_bytes`` of topology arrays (``CLBVH_TREE_STORE_BYTES``; about
  20 bytes per triangle); the least recently used trees are evicted first. ``0`` disables
  the store: answers carry no tree id and every refit is a 404.
* **time**: a tree not used (built, served from the cache, refit) for ``ttl_seconds``
  (``CLBVH_TREE_TTL_SECONDS``) expires.

Ids are per process: behind a load balancer with several replicas, a refit has to reach the
replica that answered the build.

Thread-safe: every method takes the store's lock (none holds it during device work).
"""

from __future__ import annotations

import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

from ..engine.options import BuildOptions
from ..engine.topology import Topology


def new_tree_id() -> str:
    """A fresh, unguessable tree id."""
    return uuid.uuid4().hex


@dataclass
class StoredTree:
    tree_id: str
    topology: Topology
    options: BuildOptions
    #: The build's statistics (``sah_cost`` and the topology figures a refit reports).
    build_stats: dict[str, object]
    nbytes: int
    last_used: float
    refits: int = 0
    created: float = field(default_factory=time.time)


class TreeStore:
    """LRU store of trees by id, bounded by bytes, with an idle time-to-live."""

    def __init__(self, max_bytes: int, ttl_seconds: float,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.max_bytes = int(max_bytes)
        self.ttl_seconds = float(ttl_seconds)
        self._clock = clock
        self._lock = threading.Lock()
        self._trees: OrderedDict[str, StoredTree] = OrderedDict()
        self._bytes = 0
        #: Trees removed so far, by reason: "lru" (memory bound) or "ttl" (expired).
        self.evictions: dict[str, int] = {"lru": 0, "ttl": 0}
        self.refits = 0

    @property
    def enabled(self) -> bool:
        return self.max_bytes > 0

    @property
    def bytes(self) -> int:
        return self._bytes

    def __len__(self) -> int:
        return len(self._trees)

    def admits(self, nbytes: int) -> bool:
        """Whether :meth:`put` keeps a tree of ``nbytes``."""
        return self.enabled and nbytes <= self.max_bytes

    def put(self, topology: Topology, options: BuildOptions,
            build_stats: dict[str, object], tree_id: str | None = None) -> str | None:
        """Keep a tree; its id (``tree_id``, or a new one), or None when the store is off or
        the tree is larger than the whole store. A streamed answer names its tree before
        its statistics exist: it draws the id first and puts the tree once they do."""
        nbytes = topology.nbytes
        if not self.admits(nbytes):
            return None
        # Copies, not the build's arrays: those are pooled host buffers (client/memory.py)
        # that a tree kept for minutes would hold out of the pool, so every later build of
        # that size would map and fault in fresh memory inside its device time.
        topology = topology.detached()
        keep = {key: build_stats[key] for key in build_stats
                if key not in ("phase_seconds", "levels")}
        tree = StoredTree(tree_id or new_tree_id(), topology, options, keep, nbytes,
                          self._clock())
        with self._lock:
            self._expire()
            while self._trees and self._bytes + nbytes > self.max_bytes:
                _, old = self._trees.popitem(last=False)
                self._bytes -= old.nbytes
                self.evictions["lru"] += 1
            self._trees[tree.tree_id] = tree
            self._bytes += nbytes
        return tree.tree_id

    def get(self, tree_id: str) -> StoredTree | None:
        """The tree (now the most recently used, its TTL restarted), or None if the id is
        unknown, expired or evicted."""
        with self._lock:
            self._expire()
            tree = self._trees.get(tree_id)
            if tree is not None:
                tree.last_used = self._clock()
                self._trees.move_to_end(tree_id)
            return tree

    def touch(self, tree_id: str | None) -> bool:
        """Mark a tree used (e.g. its build was answered from the cache); False if gone."""
        return tree_id is not None and self.get(tree_id) is not None

    def record_refit(self, tree: StoredTree) -> None:
        with self._lock:
            tree.refits += 1
            self.refits += 1

    def _expire(self) -> None:
        """Drop the trees idle for longer than the TTL (lock held). The LRU order is the
        order of last use, so they are at the front."""
        deadline = self._clock() - self.ttl_seconds
        while self._trees:
            tree = next(iter(self._trees.values()))
            if tree.last_used > deadline:
                break
            self._trees.popitem(last=False)
            self._bytes -= tree.nbytes
            self.evictions["ttl"] += 1
