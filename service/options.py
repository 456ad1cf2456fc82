"""Build options: every knob of a build, each with its documented default.

The defaults come from ``bench/bench_build.py`` (see README, "Choosing the defaults").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

from .errors import OptionError

Method = Literal["binned", "sweep"]

#: Hard cap on tree depth (root = depth 0). The builder never exceeds it: nodes at
#: SAH_DEPTH_LIMIT or deeper are split by index, which ends every branch in time.
MAX_DEPTH = 128

#: Depth from which nodes are split by index (median of the current order) instead of by
#: SAH. Median splits halve a node, so any mesh under 2^31 triangles finishes before
#: MAX_DEPTH; SAH trees of real meshes are far shallower than this (see README).
SAH_DEPTH_LIMIT = 96


@dataclass(frozen=True)
class BuildOptions:
    #: Number of centroid bins per axis for ``method="binned"`` (2..256).
    bins: int = 16
    #: Fewer bins where they cannot pay: a node of n primitives gets min(bins, 4 + n // 16)
    #: (Embree's rule is min(32, 4 + 0.05 n)). False: every node gets ``bins``.
    adaptive_bins: bool = True
    #: ``"binned"``: candidate planes at bin boundaries; ``"sweep"``: all n-1 planes
    #: between primitives sorted by centroid (exact greedy SAH, slower).
    method: Method = "binned"
    #: Cost of one traversal step (pbrt-v4 uses 0.5 relative to ``c_isect`` = 1).
    c_trav: float = 0.5
    #: Cost of one ray-triangle test.
    c_isect: float = 1.0
    #: Largest leaf allowed; a node with more primitives is always split.
    max_leaf_size: int = 8
    #: Drop triangles with non-finite or out-of-range coordinates instead of refusing
    #: the mesh; the statistics count them (``dropped_triangles``).
    drop_invalid: bool = False
    #: Nodes with at most this many primitives are finished in one launch by one work
    #: item each (0 = level by level down to the leaves).
    subtree_threshold: int = 256

    def __post_init__(self) -> None:
        if not isinstance(self.bins, int) or not 2 <= self.bins <= 256:
            raise OptionError("bins must be an integer from 2 to 256", option="bins",
                              value=self.bins)
        if not isinstance(self.adaptive_bins, bool):
            raise OptionError("adaptive_bins must be true or false", option="adaptive_bins",
                              value=self.adaptive_bins)
        if self.method not in ("binned", "sweep"):
            raise OptionError("method must be 'binned' or 'sweep'", option="method",
                              value=self.method)
        for name in ("c_trav", "c_isect"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not (0.0 < float(value) < 1e6):
                raise OptionError(f"{name} must be a number in (0, 1e6)", option=name,
                                  value=value)
        if not isinstance(self.max_leaf_size, int) or not 1 <= self.max_leaf_size <= 255:
            raise OptionError("max_leaf_size must be an integer from 1 to 255",
                              option="max_leaf_size", value=self.max_leaf_size)
        if not isinstance(self.subtree_threshold, int) or not 0 <= self.subtree_threshold <= 4096:
            raise OptionError("subtree_threshold must be an integer from 0 to 4096",
                              option="subtree_threshold", value=self.subtree_threshold)

    def replace(self, **changes: object) -> BuildOptions:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, object]:
        return dataclasses.asdict(self)
