"""The exact sweep's subtree kernel (kernels/sweep_subtree.cl) and its presort.

``sweep_subtrees`` finishes every node of at most ``subtree_threshold`` primitives depth
first in one launch, by the level kernels' rules: every threshold must give the tree that
the level-by-level build (``subtree_threshold=0``) gives, node for node, up to numbering.
``sorted_lists`` sorts 64-bit keys instead of calling a stable argsort: the same order.
"""

from __future__ import annotations

import numpy as np
import pytest
from clbvh.service.engine import build
from clbvh.service.engine.options import BuildOptions
from clbvh.service.engine.sweep import sorted_lists
from invariants import check_tree, node_records
from test_engine import peeling_chains

F32 = np.float32


def tied_soup(n: int, seed: int) -> np.ndarray:
    """Triangles on a coarse grid, so many centroids tie on every axis."""
    rng = np.random.default_rng(seed)
    corner = rng.integers(-6, 7, size=(n, 1, 3)).astype(np.float64)
    return (corner + rng.integers(0, 3, size=(n, 3, 3)) / 4).astype(F32)


SCENES = {
    "tied_soup": lambda: tied_soup(6000, 3),
    "identical": lambda: np.repeat(tied_soup(1, 5), 700, axis=0),
    "peeling_chains": peeling_chains,  # deep: 53 levels
    "mixed": lambda: np.concatenate([tied_soup(3000, 7), np.repeat(tied_soup(1, 8), 300, 0)]),
}
OPTIONS = [
    pytest.param(BuildOptions(method="sweep"), id="default-costs"),
    pytest.param(BuildOptions(method="sweep", c_trav=1.0, c_isect=1.0, max_leaf_size=1),
                 id="leaf1"),
    pytest.param(BuildOptions(method="sweep", c_trav=0.05, max_leaf_size=16), id="leaf16"),
]


@pytest.mark.parametrize("options", OPTIONS)
@pytest.mark.parametrize("scene", list(SCENES))
def test_every_threshold_builds_the_level_tree(scene: str, options: BuildOptions) -> None:
    tri = SCENES[scene]()
    level = build(tri, options.replace(subtree_threshold=0))
    assert level.stats["small_subtrees"] == 0
    level_records = node_records(level)
    for threshold in (16, 64, 4096):
        result = build(tri, options.replace(subtree_threshold=threshold))
        assert result.stats["small_subtrees"] > 0, threshold
        check_tree(result, tri, options)
        assert np.array_equal(result.prim_index, level.prim_index), threshold
        assert node_records(result) == level_records, threshold
        assert result.stats["sah_cost"] == pytest.approx(level.stats["sah_cost"], rel=1e-12)


def test_sorted_lists_is_the_stable_argsort() -> None:
    """Ties (by index), negative values, -0.0 against +0.0, tiny and huge magnitudes."""
    rng = np.random.default_rng(11)
    values = np.concatenate([rng.integers(-3, 4, 4000).astype(F32) * F32(0.5),
                             np.array([-0.0, 0.0, -0.0, 1e-38, -1e-38, 3e38, -3e38], F32),
                             rng.standard_normal(3000).astype(F32) * F32(1e20)])
    rng.shuffle(values)
    tri = np.repeat(values.reshape(-1, 1, 1), 3, axis=1).repeat(3, axis=2)
    tri[:, :, 1] = -tri[:, :, 1]
    tri[:, :, 2] = 0.0
    centroids = F32(0.5) * tri.min(axis=1) + F32(0.5) * tri.max(axis=1)
    lists = sorted_lists(tri)
    for axis in range(3):
        assert np.array_equal(lists[axis], np.argsort(centroids[:, axis], kind="stable")), axis
