"""What a refit keeps of a built tree: its links and primitive ranges (``Topology``), and the
order a refit visits the nodes in (``RefitPlan``: the leaves, then each level's interior
nodes, deepest first). The tree store keeps topologies; ``refit.py`` refits them."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from .coordinates import MAX_ABS_COORDINATE
from .result import BuildResult

_I32 = np.int32


@dataclass(frozen=True)
class RefitPlan:
    """The order of a refit: the leaves, then the interior nodes level by level, deepest
    level first (``order[levels[k]:levels[k + 1]]`` is one launch)."""

    leaves: np.ndarray  # (L,) int32 leaf node indices, ascending
    order: np.ndarray  # (I,) int32 interior node indices, deepest level first
    levels: np.ndarray  # (levels + 1,) int64 offsets into ``order``

    @property
    def nbytes(self) -> int:
        return int(self.leaves.nbytes + self.order.nbytes + self.levels.nbytes)


def plan_refit(left: np.ndarray) -> RefitPlan:
    """The leaves and the interior nodes grouped by depth, deepest first."""
    from .stats import node_depths

    left = np.asarray(left)
    depth = node_depths(left)
    interior = np.flatnonzero(left >= 0)
    leaves = np.flatnonzero(left < 0).astype(_I32)
    interior_depth = depth[interior]
    order = interior[np.argsort(-interior_depth, kind="stable")].astype(_I32)
    per_level = np.bincount(interior_depth)[::-1] if interior.size else np.zeros(0, np.int64)
    per_level = per_level[per_level > 0]
    levels = np.concatenate([[0], np.cumsum(per_level)]).astype(np.int64)
    return RefitPlan(leaves=leaves, order=order, levels=levels)


@dataclass
class Topology:
    """What a refit keeps of a tree: its links and primitive ranges (``engine/result.py``)."""

    left: np.ndarray
    first: np.ndarray
    count: np.ndarray
    prim_index: np.ndarray
    #: Triangles the tree indexes (``prim_index`` entries are below it): a refit must send
    #: exactly this many.
    triangle_count: int
    _plan: RefitPlan | None = field(default=None, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @classmethod
    def of(cls, tree: object, triangle_count: int | None = None) -> Topology:
        """The topology of a ``BuildResult``, a client ``BVH`` or decoded wire arrays."""
        get = tree.__getitem__ if isinstance(tree, dict) else lambda name: getattr(tree, name)
        prim_index = np.ascontiguousarray(get("prim_index"), dtype=_I32)
        return cls(left=np.ascontiguousarray(get("left"), dtype=_I32),
                   first=np.ascontiguousarray(get("first"), dtype=_I32),
                   count=np.ascontiguousarray(get("count"), dtype=_I32),
                   prim_index=prim_index,
                   triangle_count=int(prim_index.shape[0] if triangle_count is None
                                      else triangle_count))

    def detached(self) -> Topology:
        """The same topology in arrays of its own (not views of a build's pooled buffers,
        which go back to the host pool only when nothing refers to them)."""
        return Topology(left=self.left.copy(), first=self.first.copy(),
                        count=self.count.copy(), prim_index=self.prim_index.copy(),
                        triangle_count=self.triangle_count, _plan=self._plan)

    @property
    def node_count(self) -> int:
        return int(self.left.shape[0])

    @property
    def plan(self) -> RefitPlan:
        """The refit order, computed on first use (a walk over the tree's levels)."""
        with self._lock:
            if self._plan is None:
                self._plan = plan_refit(self.left)
            return self._plan

    def blank_unreferenced(self, triangles: np.ndarray) -> np.ndarray:
        """``triangles`` as a refit reads them: a tree built with ``drop_invalid`` does not
        refer to the triangles it dropped, so their positions (often invalid in every frame)
        are not read. When some of them are invalid, zeros take their place in a copy, so the
        check before the device sees only the triangles the tree refers to; otherwise (or
        once blanked) ``triangles`` is returned as it is."""
        if self.prim_index.shape[0] >= self.triangle_count:
            return triangles
        unreferenced = np.ones(triangles.shape[0], dtype=bool)
        unreferenced[self.prim_index] = False
        dropped = np.asarray(triangles[unreferenced], dtype=np.float64)
        if np.all(np.abs(dropped) <= MAX_ABS_COORDINATE):  # NaN compares false: invalid
            return triangles
        blanked = np.array(triangles, dtype=np.float32)
        blanked[unreferenced] = 0.0
        return blanked

    @property
    def nbytes(self) -> int:
        """Host memory of the topology, with its plan (counted even before it exists)."""
        arrays = self.left.nbytes + self.first.nbytes + self.count.nbytes
        plan = 4 * self.node_count + 8 * 130  # leaves + order, level offsets
        return int(arrays + self.prim_index.nbytes + plan)

    def result(self, node_min: np.ndarray, node_max: np.ndarray) -> BuildResult:
        """A ``BuildResult`` with these boxes and this topology."""
        right = np.where(self.left >= 0, self.left + 1, -1).astype(_I32)
        return BuildResult(node_min=node_min, node_max=node_max, left=self.left, right=right,
                           first=self.first, count=self.count, prim_index=self.prim_index)
