"""``WideBVH``: a decoded 4- or 8-wide tree (layouts "bvh4"/"bvh8", docs/FORMAT.md), with
its closest-hit query in numpy."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from . import wire
from .meshes import mesh_triangles


class WideBVH:
    """A W-wide BVH (W = 4 or 8): the six arrays plus the statistics.

    ==========  ========  =======  ==============================================
    array       shape     dtype    meaning
    ==========  ========  =======  ==============================================
    node_min    (N, 3)    float32  lower corner of each node's box
    node_max    (N, 3)    float32  upper corner
    children    (N, W)    int32    child nodes in order, -1 after the last; a leaf
                                   has none
    first       (N,)      int32    leaf: first slot in ``prim_index``; interior:
                                   first slot of its subtree
    count       (N,)      int32    leaf: primitive count; interior: 0
    prim_index  (M,)      int32    input triangle indices, leaf by leaf
    ==========  ========  =======  ==============================================
    """

    node_min: np.ndarray
    node_max: np.ndarray
    children: np.ndarray
    first: np.ndarray
    count: np.ndarray
    prim_index: np.ndarray

    def __init__(self, arrays: Mapping[str, np.ndarray], stats: Mapping[str, object] | None = None,
                 *, triangle_count: int | None = None, check: bool = True) -> None:
        missing = [name for name in wire.WIDE_ARRAY_NAMES if name not in arrays]
        if missing:
            raise ValueError(f"missing arrays: {', '.join(missing)}")
        for name in wire.WIDE_ARRAY_NAMES:
            setattr(self, name, arrays[name])
        self.stats: dict[str, object] = dict(stats or {})
        self.triangle_count = (int(self.prim_index.shape[0]) if triangle_count is None
                               else int(triangle_count))
        #: Not kept by the service for refits (wide answers carry no tree id).
        self.tree_id: str | None = None
        self.width = wire.check_wide(self.arrays(), self.triangle_count) if check else int(
            self.children.shape[1])

    # -- wire format ---------------------------------------------------------------------

    @classmethod
    def from_bytes(cls, data: bytes | bytearray | memoryview, *,
                   verify_checksum: bool = True) -> WideBVH:
        """Decode a wide blob; raises ``FormatError`` if it is invalid (every check of
        ``wire.check_wide``)."""
        decoded = wire.decode_wide(data, verify_checksum=verify_checksum)
        return cls(decoded.arrays, decoded.stats, triangle_count=decoded.triangle_count,
                   check=False)

    def to_bytes(self) -> bytes:
        return wire.encode_wide(self.arrays(), self.stats, triangle_count=self.triangle_count)

    def save(self, path: str | Path) -> None:
        """Write the wire blob to ``path`` (conventionally ``*.clbvh``)."""
        Path(path).write_bytes(self.to_bytes())

    @classmethod
    def load(cls, path: str | Path) -> WideBVH:
        return cls.from_bytes(Path(path).read_bytes())

    def to_npz(self, path: str | Path) -> None:
        """The six arrays (``children (N, W)`` int32, -1 for none) plus ``stats`` as JSON."""
        np.savez(path, **self.arrays(), stats=np.array(json.dumps(self.stats)))

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in wire.WIDE_ARRAY_NAMES}

    @property
    def node_count(self) -> int:
        return int(self.children.shape[0])

    @property
    def leaf_count(self) -> int:
        return int(np.count_nonzero(self.count))

    # -- queries -------------------------------------------------------------------------

    def intersect(self, origins: np.ndarray, directions: np.ndarray, triangles: object, *,
                  t_max: float | np.ndarray = np.inf) -> dict[str, np.ndarray]:
        """Closest hits in float64, as ``BVH.intersect`` (the same ray and triangle tests):
        ``t`` (inf for a miss), ``prim`` (-1), ``node_visits`` (boxes tested),
        ``interior_steps`` (interior nodes entered: what ``wide_sah_cost`` counts with
        ``c_trav``) and ``tri_tests`` per ray."""
        from .intersect import prepare_rays

        triangle_array = mesh_triangles(triangles)
        if triangle_array.shape[0] != self.triangle_count:
            raise ValueError(f"the tree was built over {self.triangle_count} triangles, "
                             f"got {triangle_array.shape[0]}")
        rays = prepare_rays(np.asarray(origins), np.asarray(directions))
        return _WideTraversal(self, np.asarray(triangle_array, np.float64), rays,
                              t_max).run()

    def __repr__(self) -> str:
        return (f"WideBVH(width={self.width}, nodes={self.node_count}, "
                f"leaves={self.leaf_count}, prims={self.prim_index.shape[0]}, "
                f"triangles={self.triangle_count})")


def _depth(children: np.ndarray) -> int:
    """The tree's depth (root 0), level by level."""
    level, depth = np.zeros(1, np.int64), 0
    while True:
        below = children[level]
        level = below[below >= 0]
        if not level.size:
            return depth
        depth += 1


class _WideTraversal:
    """All rays in lock step: at an interior node every child box is tested, the nearest
    hit child is next and the other hit ones are pushed farthest first; leaves test their
    triangles; a popped entry farther than the closest hit is dropped."""

    def __init__(self, tree: WideBVH, triangles: np.ndarray, rays: dict[str, np.ndarray],
                 t_max: float | np.ndarray) -> None:
        self.lo = np.asarray(tree.node_min, np.float64)
        self.hi = np.asarray(tree.node_max, np.float64)
        self.children = np.asarray(tree.children, np.int64)
        self.first = np.asarray(tree.first, np.int64)
        self.count = np.asarray(tree.count, np.int64)
        self.prim_index = np.asarray(tree.prim_index, np.int64)
        self.triangles, self.rays = triangles, rays
        n = rays["o"].shape[0]
        self.best_t = np.broadcast_to(np.asarray(t_max, np.float64), (n,)).copy()
        self.best_prim = np.full(n, -1, np.int32)
        self.visits = np.zeros(n, np.int64)
        self.steps = np.zeros(n, np.int64)
        self.tests = np.zeros(n, np.int64)
        self.node = np.full(n, -1, np.int64)
        # A ray holds at most W - 1 entries per level it has descended.
        rows = (tree.width - 1) * (_depth(self.children) + 1)
        self.stack_node = np.zeros((n, rows), np.int64)
        self.stack_t = np.zeros(self.stack_node.shape, np.float64)
        self.sp = np.zeros(n, np.int64)

    def boxes(self, ray: np.ndarray, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from .intersect import slab_test

        r = self.rays
        return slab_test(r["o"][ray], r["inv_d"][ray], r["zero"][ray], self.lo[nodes],
                         self.hi[nodes], self.best_t[ray])

    def run(self) -> dict[str, np.ndarray]:
        live = np.flatnonzero(self.rays["valid"])
        self.visits[live] = 1
        hit, _ = self.boxes(live, np.zeros(live.size, np.int64))
        live = live[hit]
        self.node[live] = 0
        while live.size:
            current = self.node[live]
            leaf = self.count[current] > 0
            self.descend(live[~leaf], current[~leaf])
            self.test_leaves(live[leaf], current[leaf])
            self.pop(live[self.node[live] < 0])
            live = live[self.node[live] >= 0]
        return {"t": np.where(self.best_prim >= 0, self.best_t, np.inf),
                "prim": self.best_prim, "node_visits": self.visits,
                "interior_steps": self.steps, "tri_tests": self.tests}

    def descend(self, ray: np.ndarray, at: np.ndarray) -> None:
        if not ray.size:
            return
        kids = self.children[at]  # (K, W)
        present = kids >= 0
        k_ray, k_col = np.nonzero(present)
        self.visits[ray] += present.sum(axis=1)
        self.steps[ray] += 1
        hit, t_near = self.boxes(ray[k_ray], kids[k_ray, k_col])
        entry = np.full(kids.shape, np.inf)
        entry[k_ray[hit], k_col[hit]] = t_near[hit]
        # Nearest first; a stable sort keeps the child order among equal distances.
        order = np.argsort(entry, axis=1, kind="stable")
        sorted_t = np.take_along_axis(entry, order, axis=1)
        sorted_node = np.take_along_axis(kids, order, axis=1)
        n_hit = np.isfinite(sorted_t).sum(axis=1)
        for column in range(kids.shape[1] - 1, 0, -1):  # farthest pushed first
            push = column < n_hit
            who = ray[push]
            self.stack_node[who, self.sp[who]] = sorted_node[push, column]
            self.stack_t[who, self.sp[who]] = sorted_t[push, column]
            self.sp[who] += 1
        self.node[ray] = np.where(n_hit > 0, sorted_node[:, 0], -1)

    def test_leaves(self, ray: np.ndarray, at: np.ndarray) -> None:
        from .intersect import nearest_in_leaves

        if not ray.size:
            return
        n_tri = self.count[at]
        self.tests[ray] += n_tri
        pair_ray = np.repeat(ray, n_tri)
        seg_start = np.cumsum(n_tri) - n_tri
        slot = np.repeat(self.first[at] - seg_start, n_tri) + np.arange(pair_ray.size)
        prim = self.prim_index[slot]
        nearest_in_leaves(self.rays, pair_ray, prim, self.triangles, self.triangles,
                          seg_start, n_tri, self.best_t, self.best_prim)
        self.node[ray] = -1

    def pop(self, need: np.ndarray) -> None:
        while need.size:
            need = need[self.sp[need] > 0]
            self.sp[need] -= 1
            cand = self.stack_node[need, self.sp[need]]
            ok = self.stack_t[need, self.sp[need]] <= self.best_t[need]
            self.node[need[ok]] = cand[ok]
            need = need[~ok]
