"""Build options: every knob of a build, each with its documented default.

The defaults come from ``bench/bench_build.py`` (see README, "Choosing the defaults").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

from .errors import OptionError

Method = Literal["binned", "sweep"]
#: ``layout``: the binary tree, or it collapsed into a 4- or 8-wide tree.
Layout = Literal["bvh2", "bvh4", "bvh8"]
#: ``optimize``: 0 (off), a number of treelet-restructuring passes, or ``"auto"``.
Optimize = int | Literal["auto"]

#: Most passes ``optimize`` takes (and ``"auto"`` runs at most; see service/engine/optimize.py).
MAX_OPTIMIZE_PASSES = 16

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
    #: After the greedy build, restructure treelets on the device to lower the SAH cost
    #: (service/engine/optimize.py; its leaves are re-formed, up to ``max_leaf_size``):
    #: 0 = off, 1..16 passes, or ``"auto"`` (until a pass gains under 0.25 % of the cost).
    optimize: Optimize = 0
    #: ``"bvh2"``: the binary tree; ``"bvh4"``/``"bvh8"``: the finished binary tree collapsed
    #: into a 4- or 8-wide tree by SAH (service/engine/collapse.py, the optimal collapse of
    #: Ylitie et al. 2017); the answer is then a wide blob (docs/FORMAT.md, "Wide trees").
    layout: Layout = "bvh2"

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
        if self.optimize != "auto" and (
                isinstance(self.optimize, bool) or not isinstance(self.optimize, int)
                or not 0 <= self.optimize <= MAX_OPTIMIZE_PASSES):
            raise OptionError(f"optimize must be 'auto' or an integer from 0 to "
                              f"{MAX_OPTIMIZE_PASSES}", option="optimize", value=self.optimize)

        if self.layout not in ("bvh2", "bvh4", "bvh8"):
            raise OptionError("layout must be 'bvh2', 'bvh4' or 'bvh8'", option="layout",
                              value=self.layout)

    def replace(self, **changes: object) -> BuildOptions:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, object]:
        return dataclasses.asdict(self)


#: The sweep's fastest ``subtree_threshold`` (bench/results/sweep.md): its level kernels
#: scan every plane of three lists, so its subtree kernel pays off on larger nodes than the
#: binned build's.
SWEEP_SUBTREE_THRESHOLD = 2048

#: Quality presets: what each sets, and the worst SAH cost above the exact sweep measured on
#: the corpus (bench/results/build.md: bins=8 peaks at +3.9% on sponza, bins=16 at +1.7% on
#: fandisk). Build time barely depends on the bin count; the exact sweep takes about twice
#: as long as binning.
QUALITY_PRESETS: dict[str, dict[str, object]] = {
    "fast": {"bins": 8, "method": "binned"},
    "balanced": {"bins": 16, "method": "binned"},
    "high": {"method": "sweep", "subtree_threshold": SWEEP_SUBTREE_THRESHOLD},
    "max": {"method": "sweep", "subtree_threshold": SWEEP_SUBTREE_THRESHOLD, "optimize": "auto"},
}
#: ``max``: the least gain of the optimiser over the sweep on the corpus, -0.12 % on igea_loop1
#: (docs/ACCURACY.md, bench/results/optimize.md), so a negative ``max_cost_overhead`` down to
#: it picks ``max``.
QUALITY_WORST_OVERHEAD = {"fast": 0.039, "balanced": 0.017, "high": 0.0, "max": -0.001}


def parse_optimize(value: str | int | None) -> Optimize | None:
    """``optimize`` from a query string or command line: ``auto`` or a pass count."""
    if value is None or value == "auto" or isinstance(value, int):
        return value
    try:
        return int(value)
    except ValueError:
        raise OptionError("optimize must be 'auto' or an integer from 0 to "
                          f"{MAX_OPTIMIZE_PASSES}", option="optimize", value=value) from None


def resolve_options(quality: str | None = None, max_cost_overhead: float | None = None,
                    **given: object) -> BuildOptions:
    """Options from a quality knob plus explicit settings (explicit ones win).

    ``quality``: ``fast``, ``balanced`` (the defaults), ``high`` (exact sweep) or ``max``
    (exact sweep, then the optimiser).
    ``max_cost_overhead``: the SAH cost above the exact sweep the caller accepts (0.02 = 2%;
    negative: below it): the fastest preset whose worst measured overhead is within it.
    """
    if quality is not None and max_cost_overhead is not None:
        raise OptionError("give quality or max_cost_overhead, not both", option="quality")
    if max_cost_overhead is not None:
        lowest = min(QUALITY_WORST_OVERHEAD.values())
        if (not isinstance(max_cost_overhead, int | float)
                or not max_cost_overhead >= lowest):
            raise OptionError(f"max_cost_overhead must be a number >= {lowest} (the worst "
                              "gain of quality=max over the exact sweep)",
                              option="max_cost_overhead", value=max_cost_overhead)
        quality = next(name for name in QUALITY_PRESETS
                       if QUALITY_WORST_OVERHEAD[name] <= max_cost_overhead)
    preset: dict[str, object] = {}
    if quality is not None:
        if quality not in QUALITY_PRESETS:
            raise OptionError("quality must be fast, balanced, high or max", option="quality",
                              value=quality)
        preset = dict(QUALITY_PRESETS[quality])
    preset.update({k: v for k, v in given.items() if v is not None})
    return BuildOptions(**preset)
