"""``BVH``: a decoded tree on the client side, with the engine's array names and dtypes."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from . import wire
from .meshes import mesh_triangles


class BVH:
    """The seven node arrays of a build plus its statistics (layout: ``service/result.py``).

    ==========  ========  =======  ==============================================
    array       shape     dtype    meaning
    ==========  ========  =======  ==============================================
    node_min    (N, 3)    float32  lower corner of each node's box
    node_max    (N, 3)    float32  upper corner
    left        (N,)      int32    first child, -1 for a leaf
    right       (N,)      int32    second child (``left + 1``), -1 for a leaf
    first       (N,)      int32    leaf: first slot in ``prim_index``; interior:
                                   first slot of its subtree
    count       (N,)      int32    leaf: primitive count; interior: 0
    prim_index  (M,)      int32    input triangle indices, leaf by leaf
    ==========  ========  =======  ==============================================

    Decoded trees keep views on the blob (read-only), so loading costs no copy.
    """

    node_min: np.ndarray
    node_max: np.ndarray
    left: np.ndarray
    right: np.ndarray
    first: np.ndarray
    count: np.ndarray
    prim_index: np.ndarray

    def __init__(
        self,
        arrays: Mapping[str, np.ndarray],
        stats: Mapping[str, object] | None = None,
        *,
        triangle_count: int | None = None,
        tree_id: str | None = None,
    ) -> None:
        missing = [name for name in wire.ARRAY_NAMES if name not in arrays]
        if missing:
            raise ValueError(f"missing arrays: {', '.join(missing)}")
        for name in wire.ARRAY_NAMES:
            setattr(self, name, arrays[name])
        self.stats: dict[str, object] = dict(stats or {})
        #: Input triangles ``prim_index`` refers to (``len(prim_index)`` unless some were
        #: dropped); ``intersect`` checks the triangles it is given against it.
        self.triangle_count = (
            int(self.prim_index.shape[0]) if triangle_count is None else int(triangle_count)
        )
        #: The service's id of this tree (``X-Clbvh-Tree-Id``), which ``Client.refit``
        #: takes; None for a tree not answered by a service that keeps trees (e.g. loaded
        #: from a file). Not part of the wire blob.
        self.tree_id: str | None = tree_id
        #: Whether the structure was checked (``wire.check_arrays``); ``intersect`` checks a
        #: tree decoded with ``check_tree=False`` before its first traversal.
        self.tree_checked = False

    # -- wire format ---------------------------------------------------------------------

    @classmethod
    def from_bytes(cls, data: bytes | bytearray | memoryview, *, verify_checksum: bool = True,
                   check_tree: bool = True, checksum: int | None = None,
                   links: wire.LinkDecoder | None = None) -> BVH:
        """Decode a wire blob (docs/FORMAT.md); raises ``FormatError`` if it is invalid.

        The arguments are ``wire.decode``'s: ``check_tree=False`` leaves the structure
        check (a walk over the whole tree) to :meth:`check`, which :meth:`intersect` runs
        before it first traverses; the client decodes the service's answers so, their
        checksum verified.
        """
        arrays, stats = wire.decode(data, verify_checksum=verify_checksum,
                                    check_tree=check_tree, checksum=checksum, links=links)
        bvh = cls(arrays, stats, triangle_count=wire.decode_triangle_count(data))
        bvh.tree_checked = check_tree
        return bvh

    def check(self) -> BVH:
        """Raise ``FormatError`` unless the arrays are a tree a traversal can trust (the
        decoder's structure check, ``wire.check_arrays``); returns the tree."""
        if not self.tree_checked:
            wire.check_arrays(self.arrays(), self.triangle_count)
            self.tree_checked = True
        return self

    def to_bytes(self) -> bytes:
        """Encode as a wire blob; ``BVH.from_bytes(b.to_bytes())`` gives identical arrays."""
        return wire.encode(self.arrays(), self.stats, triangle_count=self.triangle_count)

    def save(self, path: str | Path) -> None:
        """Write the wire blob to ``path`` (conventionally ``*.clbvh``)."""
        Path(path).write_bytes(self.to_bytes())

    @classmethod
    def load(cls, path: str | Path) -> BVH:
        """Read a file written by :meth:`save` (or a service response saved verbatim)."""
        return cls.from_bytes(Path(path).read_bytes())

    def to_npz(self, path: str | Path) -> None:
        """The seven arrays plus ``stats`` as JSON text, like ``BuildResult.save_npz``."""
        np.savez(path, **self.arrays(), stats=np.array(json.dumps(self.stats)))

    # -- queries -------------------------------------------------------------------------

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in wire.ARRAY_NAMES}

    @property
    def node_count(self) -> int:
        return int(self.left.shape[0])

    @property
    def leaf_count(self) -> int:
        return int(np.count_nonzero(self.left == -1))

    def intersect(
        self,
        origins: np.ndarray,
        directions: np.ndarray,
        triangles: object,
        *,
        t_max: float | np.ndarray = np.inf,
    ) -> dict[str, np.ndarray]:
        """Closest hits of rays against the tree's triangles (numpy, ``client/intersect.py``).

        ``triangles`` are the input the tree was built from, as any in-memory mesh the
        client accepts ((T,3,3) array, ``(vertices, faces)``, an object with ``.vertices``
        and ``.faces``); after a ``drop_invalid`` build, all of them (the tree names the source's
        triangles and never reads the dropped ones). Hits beyond
        ``t_max`` are ignored. Returns ``t`` (inf for a miss), ``prim`` (-1 for a miss),
        ``node_visits`` and ``tri_tests`` per ray.
        """
        from .intersect import closest_hit  # lazy: the traversal is needed only here

        self.check()  # the traversal relies on the structure
        triangle_array = mesh_triangles(triangles)
        if triangle_array.shape[0] != self.triangle_count:
            raise ValueError(
                f"the tree was built over {self.triangle_count} triangles, "
                f"got {triangle_array.shape[0]}"
            )
        return closest_hit(
            self.node_min, self.node_max, self.left, self.right, self.first, self.count,
            self.prim_index, triangle_array,
            np.asarray(origins), np.asarray(directions), t_max=t_max,
        )

    def __repr__(self) -> str:
        return (
            f"BVH(nodes={self.node_count}, leaves={self.leaf_count}, "
            f"prims={self.prim_index.shape[0]}, triangles={self.triangle_count})"
        )
