"""Statistics of a finished tree, recomputed in float64 from the node arrays.

Areas are half surface areas of boxes scaled by ``geometry.area_scale`` (a power of two), and
every sum is divided by the root's, so the figures are scale free. A root of zero area (all
triangles on one line or point) makes every area zero; the cost then counts nodes instead
(each area taken as 1), which keeps it finite and still ranks trees.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from .geometry import area_scale, half_area

if TYPE_CHECKING:  # pragma: no cover
    from .options import BuildOptions
    from .result import BuildResult


def node_depths(left: np.ndarray) -> np.ndarray:
    """Depth of every node (root 0), level by level; children always follow parents."""
    depth = np.zeros(left.shape[0], dtype=np.int32)
    frontier = np.array([0], dtype=np.int64)
    level = 0
    while frontier.size:
        kids = left[frontier]
        kids = kids[kids >= 0].astype(np.int64)
        frontier = np.concatenate([kids, kids + 1])
        level += 1
        depth[frontier] = level
    return depth


#: Nodes per step of the float64 area sums: the temporaries stay in cache instead of
#: being fresh arrays of the whole tree (page faults, memory bandwidth).
AREA_CHUNK = 1 << 15


#: Trees of at least this many nodes have their chunks' area sums computed by two threads
#: (``threads.run_pieces``; numpy releases the GIL).
PARALLEL_AREA_NODES = 1 << 18


def _chunk_area_sums(result: BuildResult, scale: float, unit_areas: bool,
                     chunks: range, out: np.ndarray) -> None:
    """``out[k]`` = (interior area sum, leaf area × count sum) of chunk ``chunks[k]``."""

    lo, hi = result.node_min, result.node_max  # float32, widened inside half_area
    for k, begin in enumerate(chunks):
        part = slice(begin, begin + AREA_CHUNK)
        interior = result.left[part] >= 0
        area = (np.ones(interior.shape[0]) if unit_areas
                else half_area(lo[part], hi[part], scale))
        # Reductions, not ``@``: a matrix product goes to BLAS, whose spinning threads
        # compete with the device's.
        out[k, 0] = np.sum(area, where=interior)
        out[k, 1] = np.sum(area * result.count[part])  # interior counts 0


def cost_statistics(result: BuildResult, options: BuildOptions,
                    parallel: bool = True) -> dict[str, float]:
    """The box-dependent statistics in float64: the SAH costs and the two area sums.

    Per-chunk sums, added in chunk order: the same figures bit for bit whether the chunks
    were summed by one thread or (``parallel``, large trees) two."""
    from .threads import run_pieces

    lo, hi = result.node_min, result.node_max
    scale = area_scale(lo[0].astype(np.float64), hi[0].astype(np.float64))
    root_area = float(half_area(lo[:1], hi[:1], scale)[0])
    unit_areas = root_area == 0.0  # every area taken as 1 (see the module docstring)
    n_nodes = result.left.shape[0]
    chunks = range(0, n_nodes, AREA_CHUNK)
    sums = np.empty((len(chunks), 2))
    if not parallel or n_nodes < PARALLEL_AREA_NODES:
        _chunk_area_sums(result, scale, unit_areas, chunks, sums)
    else:  # chunk by chunk, each thread writing its chunks' own rows
        run_pieces(len(chunks), lambda k: _chunk_area_sums(
            result, scale, unit_areas, chunks[k:k + 1], sums[k:k + 1]))
    interior_area = leaf_area_count = 0.0
    for interior_sum, leaf_sum in sums.tolist():  # in chunk order, as one thread would
        interior_area += interior_sum
        leaf_area_count += leaf_sum
    root_area = 1.0 if unit_areas else root_area
    interior_area /= root_area
    leaf_area_count /= root_area
    return {
        "sah_cost": options.c_trav * interior_area + options.c_isect * leaf_area_count,
        "sah_cost_unit": interior_area + leaf_area_count,
        "interior_area_sum": interior_area,
        "leaf_area_count_sum": leaf_area_count,
    }


def tree_statistics(result: BuildResult, options: BuildOptions,
                    parallel: bool = True) -> dict[str, object]:
    """The float64 statistics (README, "Statistics") of a tree; ``parallel=False`` keeps
    them on the calling thread (see ``cost_statistics``)."""
    depth = result.depth if result.depth is not None else node_depths(result.left)
    # The leaves' sizes and depths from passes over all nodes, not from copies of the
    # leaves' entries: interior nodes count 0, and every leaf holds at least one primitive,
    # so the histogram of all counts with bin 0 cleared is the leaves'. The sums are of
    # integers, exact, so the means are what numpy's mean would give. Chunk by chunk: no
    # temporaries the size of the tree (bincount's int64 copy of the counts among them),
    # which would add to the build's peak memory.
    leaf_count = depth_sum = 0
    histogram = np.zeros(1, dtype=np.int64)
    for begin in range(0, result.left.shape[0], AREA_CHUNK):
        part = slice(begin, begin + AREA_CHUNK)
        is_leaf = result.left[part] < 0
        leaf_count += int(np.count_nonzero(is_leaf))
        depth_sum += int(np.multiply(depth[part], is_leaf).sum(dtype=np.int64))  # 6x where=
        counts = np.bincount(result.count[part])
        if counts.shape[0] > histogram.shape[0]:
            histogram = np.pad(histogram, (0, counts.shape[0] - histogram.shape[0]))
        histogram[:counts.shape[0]] += counts
    histogram[0] = 0
    sizes = np.flatnonzero(histogram)
    size_sum = int(np.dot(histogram, np.arange(histogram.shape[0], dtype=np.int64)))
    return {
        **cost_statistics(result, options, parallel),
        "node_count": int(result.left.shape[0]),
        "leaf_count": leaf_count,
        "max_depth": int(depth.max()),
        "mean_leaf_depth": depth_sum / leaf_count,
        "leaf_size_min": int(sizes[0]),
        "leaf_size_mean": size_sum / leaf_count,
        "leaf_size_max": int(sizes[-1]),
        "leaf_size_histogram": histogram.tolist(),
        "triangles": int(result.prim_index.shape[0]),
        "options": options.to_dict(),
    }

def plain_json(value: Any) -> Any:
    """Statistics as strict JSON values: numpy scalars/arrays to Python, non-finite floats
    to None (the CLI's --json, the service's answers and the wire format all use it)."""
    if isinstance(value, dict):
        return {str(k): plain_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return plain_json(value.tolist())
    if isinstance(value, np.generic):
        return plain_json(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
