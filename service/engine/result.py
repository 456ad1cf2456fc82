"""The product of a build: the node arrays and their statistics.

Node layout (structure of arrays, breadth-first, root is node 0):

=============  ========  =======  =========================================================
array          shape     dtype    meaning
=============  ========  =======  =========================================================
node_min       (N, 3)    float32  lower corner of the node's box (exact union of its boxes)
node_max       (N, 3)    float32  upper corner
left           (N,)      int32    first child, -1 for a leaf
right          (N,)      int32    second child (always ``left + 1``), -1 for a leaf
first          (N,)      int32    a leaf's first slot in ``prim_index``; for an interior
                                  node the first slot of its whole subtree
count          (N,)      int32    a leaf's primitive count; 0 for an interior node
prim_index     (M,)      int32    triangle indices into the input, leaf by leaf
=============  ========  =======  =========================================================

Siblings are adjacent (``right == left + 1``), which lets the 32-byte "bvh2" wire node store
one child index (see docs/FORMAT.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from clbvh.client.protocol import ARRAY_NAMES

__all__ = ["ARRAY_NAMES", "BuildResult"]


@dataclass
class BuildResult:
    node_min: np.ndarray
    node_max: np.ndarray
    left: np.ndarray
    right: np.ndarray
    first: np.ndarray
    count: np.ndarray
    prim_index: np.ndarray
    #: Statistics, keys as listed in README "Statistics".
    stats: dict[str, object] = field(default_factory=dict)
    #: (N,) int32 depth of every node (root 0) when the builder knows it (one tree built on
    #: a device, or a tree split from a batch's forest); else None, and the statistics walk
    #: the tree (``stats.node_depths``). Not part of the wire format.
    depth: np.ndarray | None = None

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in ARRAY_NAMES}

    @property
    def node_count(self) -> int:
        return int(self.left.shape[0])

    def save_npz(self, path: str | Path) -> None:
        """Write the seven arrays (and the statistics as JSON text) to an .npz."""
        import json

        np.savez(path, **self.arrays(), stats=np.array(json.dumps(self.stats)))
