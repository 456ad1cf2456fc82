"""``InstancedBVH``: a decoded two-level container (docs/FORMAT.md, layout "inst").

One bottom-level tree (BLAS, a :class:`~clbvh.client.bvh.BVH`) per distinct mesh, a
top-level tree (TLAS) whose primitives are the instances, and one record per instance
(``wire.INSTANCE_DTYPE``: BLAS index, 3×4 float32 transform and inverse, world box).
Decoding keeps views on the blob, like :class:`BVH`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from . import wire
from .bvh import BVH
from .meshes import mesh_triangles


class InstancedBVH:
    """A two-level BVH as the service sends it (``application/x-clbvh-instanced``)."""

    def __init__(self, tlas: BVH, blas: Sequence[BVH], instances: np.ndarray,
                 stats: Mapping[str, object] | None = None) -> None:
        #: The top-level tree; its ``prim_index`` entries are instance indices.
        self.tlas = tlas
        #: One tree per distinct mesh; ``prim_index`` into that mesh's triangles.
        self.blas = list(blas)
        #: (K,) ``wire.INSTANCE_DTYPE`` records (a view on the blob when decoded).
        self.instances = instances
        self.stats: dict[str, object] = dict(stats or {})

    # -- wire format ---------------------------------------------------------------------

    @classmethod
    def from_bytes(cls, data: bytes | bytearray | memoryview, *, verify_checksum: bool = True
                   ) -> InstancedBVH:
        """Decode an "inst" container; raises ``FormatError`` if it is invalid."""
        decoded = wire.decode_instanced(data, verify_checksum=verify_checksum)

        def tree(part: wire.DecodedTree) -> BVH:
            bvh = BVH(part.arrays, part.stats, triangle_count=part.triangle_count)
            bvh.tree_checked = True  # decode_instanced checks every tree's structure
            return bvh

        return cls(tree(decoded.tlas), [tree(b) for b in decoded.blas], decoded.instances,
                   decoded.stats)

    def to_bytes(self) -> bytes:
        """Encode again; ``from_bytes(blob).to_bytes() == blob`` byte for byte."""
        return wire.encode_instanced(self.tlas.to_bytes(), [b.to_bytes() for b in self.blas],
                                     self.instances, self.stats)

    def save(self, path: str | Path) -> None:
        Path(path).write_bytes(self.to_bytes())

    @classmethod
    def load(cls, path: str | Path) -> InstancedBVH:
        return cls.from_bytes(Path(path).read_bytes())

    def to_npz(self, path: str | Path) -> None:
        """Every array: ``tlas_<name>``, ``blas<j>_<name>``, the instance fields
        ``instance_<field>``, and ``stats`` as JSON text."""
        arrays = {f"tlas_{k}": v for k, v in self.tlas.arrays().items()}
        for j, tree in enumerate(self.blas):
            arrays.update({f"blas{j}_{k}": v for k, v in tree.arrays().items()})
        for name in ("blas", "transform", "inverse", "min", "max"):
            arrays[f"instance_{name}"] = self.instances[name]
        np.savez(path, **arrays, stats=np.array(json.dumps(self.stats)))

    # -- queries -------------------------------------------------------------------------

    @property
    def instance_count(self) -> int:
        return int(self.instances.shape[0])

    @property
    def blas_count(self) -> int:
        return len(self.blas)

    def inverse64(self) -> np.ndarray:
        """(K, 3, 4) float64 inverses of the stored float32 transforms, computed in float64.

        ``intersect`` moves rays with these rather than with the stored float32 ``inverse``
        (which float32 readers use): the instance's geometry is then exactly its stored
        transform applied to its mesh, up to float64 rounding, as the world boxes assume.
        """
        forward = self.instances["transform"].astype(np.float64)
        linear = np.linalg.inv(forward[:, :, :3])
        shift = -np.einsum("kij,kj->ki", linear, forward[:, :, 3])
        return np.concatenate([linear, shift[:, :, None]], axis=2)

    def _mesh_list(self, meshes: object) -> list[np.ndarray]:
        names = self.stats.get("blas")
        if isinstance(meshes, Mapping):
            chosen = []
            for j in range(self.blas_count):
                entry = names[j] if isinstance(names, list) and j < len(names) else {}
                candidates = entry.get("names", []) if isinstance(entry, dict) else []
                found = [meshes[n] for n in candidates if n in meshes]
                if not found:
                    raise KeyError(f"no mesh for BLAS {j} (geometry names {candidates})")
                chosen.append(found[0])
            meshes = chosen
        if not isinstance(meshes, Sequence) or len(meshes) != self.blas_count:
            count = len(meshes) if isinstance(meshes, Sequence) else type(meshes).__name__
            raise ValueError(f"need one mesh per BLAS ({self.blas_count}), got {count}")
        arrays = []
        for j, (mesh, tree) in enumerate(zip(meshes, self.blas, strict=True)):
            array = mesh_triangles(mesh)
            if array.shape[0] != tree.triangle_count:
                raise ValueError(f"BLAS {j} was built over {tree.triangle_count} triangles, "
                                 f"got {array.shape[0]}")
            arrays.append(array)
        return arrays

    def intersect(self, origins: np.ndarray, directions: np.ndarray, meshes: object, *,
                  t_max: float | np.ndarray = np.inf) -> dict[str, np.ndarray]:
        """Closest hits of world-space rays (numpy, float64; ``client/intersect.py``).

        ``meshes``: the object-space triangles of each BLAS, in BLAS order (a sequence of
        anything ``BVH.intersect`` accepts), or a mapping from geometry name to mesh (e.g. a
        trimesh scene's ``geometry``; baked BLAS have no such name). The TLAS is traversed
        for the instances whose world boxes a ray enters, the ray is moved into each such
        instance's space with its inverse transform (``t`` is the same parameter in both
        spaces, the transform being affine), and the BLAS is traversed with the closest hit
        so far as ``t_max``. Returns ``t`` (inf for a miss), ``instance`` and ``prim`` (the
        triangle in the instance's mesh; -1 for a miss), ``node_visits`` (box tests: TLAS
        nodes, instance world boxes, BLAS nodes) and ``tri_tests``. Among equal distances
        the instance entered first wins. The TLAS walk collects every instance a ray enters
        (not nearest first); instances are then taken in order of their nearest entry and
        skipped for rays whose closest hit is already nearer.
        """
        from .intersect import closest_hit, prepare_rays  # lazy, as in BVH.intersect

        triangles = self._mesh_list(meshes)
        rays = prepare_rays(np.asarray(origins), np.asarray(directions))
        o, d = rays["o"], rays["d"]
        n_rays = o.shape[0]
        best_t = np.broadcast_to(np.asarray(t_max, dtype=np.float64), (n_rays,)).copy()
        best_inst = np.full(n_rays, -1, dtype=np.int32)
        best_prim = np.full(n_rays, -1, dtype=np.int32)
        visits = np.zeros(n_rays, dtype=np.int64)
        tests = np.zeros(n_rays, dtype=np.int64)

        pair_ray, pair_inst, pair_t = self._candidates(rays, best_t, visits)
        # Instances in order of their nearest entry distance, so early hits prune later
        # instances (a pair whose entry is beyond the ray's best hit is skipped).
        order = np.lexsort((pair_ray, pair_t, pair_inst))
        pair_ray, pair_inst, pair_t = pair_ray[order], pair_inst[order], pair_t[order]
        starts = np.flatnonzero(np.r_[True, pair_inst[1:] != pair_inst[:-1]]) \
            if pair_inst.size else np.empty(0, dtype=np.int64)
        ends = np.r_[starts[1:], pair_inst.size].astype(np.int64)
        nearest = pair_t[starts] if starts.size else np.empty(0)
        inverse = self.inverse64()
        blas_of = self.instances["blas"]
        for group in np.argsort(nearest, kind="stable"):
            lo, hi = int(starts[group]), int(ends[group])
            inst = int(pair_inst[lo])
            ray = pair_ray[lo:hi]
            ray = ray[pair_t[lo:hi] <= best_t[ray]]
            if not ray.size:
                continue
            matrix = inverse[inst]
            local_o = o[ray] @ matrix[:, :3].T + matrix[:, 3]
            local_d = d[ray] @ matrix[:, :3].T
            tree = self.blas[int(blas_of[inst])]
            hits = closest_hit(tree.node_min, tree.node_max, tree.left, tree.right,
                               tree.first, tree.count, tree.prim_index,
                               triangles[int(blas_of[inst])], local_o, local_d,
                               t_max=best_t[ray])
            visits[ray] += hits["node_visits"]
            tests[ray] += hits["tri_tests"]
            better = (hits["prim"] >= 0) & (hits["t"] < best_t[ray])
            best_t[ray[better]] = hits["t"][better]
            best_inst[ray[better]] = inst
            best_prim[ray[better]] = hits["prim"][better]
        return {"t": np.where(best_inst >= 0, best_t, np.inf), "instance": best_inst,
                "prim": best_prim, "node_visits": visits, "tri_tests": tests}

    def _candidates(self, rays: dict[str, np.ndarray], t_far: np.ndarray,
                    visits: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ray, instance, entry distance) of every instance world box a ray enters before
        ``t_far``, by a breadth-first walk of the TLAS over (ray, node) pairs."""
        from .intersect import slab_test

        o, inv_d, zero = rays["o"], rays["inv_d"], rays["zero"]
        tlas, records = self.tlas, self.instances
        lo_all = tlas.node_min.astype(np.float64)
        hi_all = tlas.node_max.astype(np.float64)
        box_lo = records["min"].astype(np.float64)
        box_hi = records["max"].astype(np.float64)
        ray = np.flatnonzero(rays["valid"])
        node = np.zeros(ray.size, dtype=np.int64)
        out_ray, out_inst, out_t = [], [], []
        while ray.size:
            visits[ray] += 1
            hit, _ = slab_test(o[ray], inv_d[ray], zero[ray], lo_all[node], hi_all[node],
                                t_far[ray])
            ray, node = ray[hit], node[hit]
            leaf = tlas.left[node] < 0
            # Leaves: every instance in the leaf, tested against its own world box.
            leaf_ray, leaf_node = ray[leaf], node[leaf]
            sizes = tlas.count[leaf_node].astype(np.int64)
            pr = np.repeat(leaf_ray, sizes)
            starts = np.cumsum(sizes) - sizes
            slots = np.repeat(tlas.first[leaf_node].astype(np.int64) - starts, sizes) \
                + np.arange(pr.size)
            inst = tlas.prim_index[slots].astype(np.int64)
            if pr.size:
                np.add.at(visits, pr, 1)  # each instance's world box is a box test too
                ok, t_enter = slab_test(o[pr], inv_d[pr], zero[pr], box_lo[inst],
                                         box_hi[inst], t_far[pr])
                out_ray.append(pr[ok])
                out_inst.append(inst[ok])
                out_t.append(t_enter[ok])
            inner_ray, inner_node = ray[~leaf], node[~leaf]
            kids = tlas.left[inner_node].astype(np.int64)
            ray = np.concatenate([inner_ray, inner_ray])
            node = np.concatenate([kids, kids + 1])
        if not out_ray:
            empty = np.empty(0, dtype=np.int64)
            return empty, empty, np.empty(0)
        return np.concatenate(out_ray), np.concatenate(out_inst), np.concatenate(out_t)

    def __repr__(self) -> str:
        return (f"InstancedBVH(instances={self.instance_count}, blas={self.blas_count}, "
                f"tlas_nodes={self.tlas.node_count})")
