"""The float64 statistics (service/stats.py) against a plain reference, bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from clbvh.service.engine import build, stats
from clbvh.service.engine.options import BuildOptions
from clbvh.service.engine.twin import area_scale, half_area
from conftest import random_soup, sphere_triangles


def reference_statistics(result, options: BuildOptions) -> dict[str, object]:
    """The statistics the obvious way: the leaves' entries copied out, one loop of chunks
    summed in order, depths from the tree walk."""
    is_leaf = result.left < 0
    sizes = result.count[is_leaf].astype(np.int64)
    depth = stats.node_depths(result.left)
    lo, hi = result.node_min, result.node_max
    scale = area_scale(lo[0].astype(np.float64), hi[0].astype(np.float64))
    root = float(half_area(lo[:1], hi[:1], scale)[0])
    interior = leaf = 0.0
    for begin in range(0, result.left.shape[0], stats.AREA_CHUNK):
        part = slice(begin, begin + stats.AREA_CHUNK)
        area = (np.ones(is_leaf[part].shape[0]) if root == 0.0
                else half_area(lo[part], hi[part], scale))
        interior += float(np.sum(area, where=~is_leaf[part]))
        leaf += float(np.sum(area * result.count[part]))
    root = root or 1.0
    return {
        "sah_cost": options.c_trav * interior / root + options.c_isect * leaf / root,
        "interior_area_sum": interior / root, "leaf_area_count_sum": leaf / root,
        "node_count": int(result.left.shape[0]), "leaf_count": int(is_leaf.sum()),
        "max_depth": int(depth.max()), "mean_leaf_depth": float(depth[is_leaf].mean()),
        "leaf_size_min": int(sizes.min()), "leaf_size_mean": float(sizes.mean()),
        "leaf_size_max": int(sizes.max()),
        "leaf_size_histogram": np.bincount(sizes).tolist(),
    }


def zero_area_soup() -> np.ndarray:
    """Every triangle on one line: a root of zero area, the unit-area cost."""
    x = np.random.default_rng(4).random((900, 3, 1), dtype=np.float32)
    return np.concatenate([x, np.zeros((900, 3, 2), np.float32)], axis=2)


@pytest.mark.parametrize("parallel_nodes", [stats.PARALLEL_AREA_NODES, 1])
@pytest.mark.parametrize(("triangles", "options"), [
    pytest.param(random_soup(60_000, seed=3), BuildOptions(), id="soup"),
    pytest.param(random_soup(20_000, seed=4), BuildOptions(max_leaf_size=1), id="leaf1"),
    pytest.param(sphere_triangles(3), BuildOptions(c_trav=2.0, max_leaf_size=16), id="sphere"),
    pytest.param(zero_area_soup(), BuildOptions(), id="zero_area"),
    pytest.param(random_soup(6, seed=5), BuildOptions(), id="host_path"),
])
def test_statistics_equal_the_plain_reference_bit_for_bit(triangles, options,
                                                          parallel_nodes, monkeypatch):
    """Whole-tree passes instead of copies of the leaves, chunks summed by two threads
    (forced on small trees with ``parallel_nodes=1``): the very same numbers."""
    monkeypatch.setattr(stats, "PARALLEL_AREA_NODES", parallel_nodes)
    result = build(triangles, options, statistics=False)
    computed = stats.tree_statistics(result, options)
    expected = reference_statistics(result, options)
    serial = stats.tree_statistics(result, options, parallel=False)
    for key, value in expected.items():
        assert computed[key] == value, key
        assert type(computed[key]) is type(value), key
        assert serial[key] == value, key
    assert math.isfinite(computed["sah_cost"]) and computed["sah_cost"] > 0
