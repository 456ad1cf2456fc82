"""The optimiser (``service/engine/optimize.py``, ``kernels/optimize.cl``): treelet
restructuring after the greedy build, against its numpy twin, on the real device."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from clbvh.client.intersect import brute_force_closest_hit, closest_hit
from clbvh.service.engine import build
from clbvh.service.engine.errors import OptionError
from clbvh.service.engine.optimize_twin import optimize_numpy
from clbvh.service.engine.options import (
    QUALITY_WORST_OVERHEAD,
    SWEEP_SUBTREE_THRESHOLD,
    BuildOptions,
    parse_optimize,
    resolve_options,
)
from clbvh.service.engine.stats import cost_statistics
from conftest import load_corpus_triangles, random_soup, sphere_triangles
from invariants import assert_same_arrays, check_tree

pytest.importorskip("pyopencl")


SCENES = {"sphere": sphere_triangles(3), "soup": random_soup(3000, seed=4)}


def _optimised(triangles: np.ndarray, options: BuildOptions) -> tuple[object, object]:
    """(greedy tree without statistics, the optimised build with them)."""
    greedy = build(triangles, options.replace(optimize=0), statistics=False)
    return greedy, build(triangles, options)


@pytest.mark.parametrize("scene", sorted(SCENES))
@pytest.mark.parametrize("options", [
    BuildOptions(method="sweep", optimize="auto"),
    BuildOptions(optimize=2, max_leaf_size=2, c_trav=1.0),
    BuildOptions(optimize=1, subtree_threshold=0, max_leaf_size=1),
], ids=["sweep-auto", "binned-2-leaf2", "binned-1-leaf1"])
def test_optimised_tree_is_valid_cheaper_and_the_twins(scene: str, options: BuildOptions) -> None:
    triangles = SCENES[scene]
    greedy, tree = _optimised(triangles, options)
    check_tree(tree, triangles, options)
    stats = tree.stats
    before = cost_statistics(greedy, options)["sah_cost"]
    assert stats["sah_cost_before_optimize"] == before
    assert stats["sah_cost"] < before  # every accepted rewrite lowers the exact cost
    assert 1 <= stats["optimize_passes"] <= (16 if options.optimize == "auto"
                                             else options.optimize)
    assert len(stats["optimize_treelets"]) == stats["optimize_passes"]
    assert stats["optimize_treelets"][0] > 0
    assert stats["optimize_seconds"] > 0
    assert stats["sah_cost_relative_error"] < 1e-5  # the device's sums of the new tree
    assert_same_arrays(tree, optimize_numpy(greedy, triangles, options))


def _leaf_sets(tree: object) -> set[frozenset[int]]:
    leaves = np.flatnonzero(tree.left < 0)
    return {frozenset(tree.prim_index[tree.first[n]:tree.first[n] + tree.count[n]].tolist())
            for n in leaves}


def test_primitives_regroup_across_the_greedy_leaves() -> None:
    """The optimiser starts from leaves of one primitive and collapses its own leaves, so a
    leaf of the optimised tree may take primitives of several greedy leaves."""
    triangles = SCENES["soup"]
    options = BuildOptions(method="sweep", optimize="auto", c_trav=1.0)
    greedy, tree = _optimised(triangles, options)
    greedy_leaf = np.empty(triangles.shape[0], dtype=np.int64)
    for index, prims in enumerate(_leaf_sets(greedy)):
        greedy_leaf[list(prims)] = index
    mixed = [prims for prims in _leaf_sets(tree)
             if len({greedy_leaf[p] for p in prims}) > 1]
    assert mixed
    assert max(len(prims) for prims in _leaf_sets(tree)) <= options.max_leaf_size


def test_kept_costs_are_the_subtree_costs_and_dirty_passes_equal_full_ones(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """After every pass each node's kept count and cost are those recomputed bottom-up (the
    final collapse reads them), and passes over the dirty roots only give the tree that
    passes over every root give."""
    from clbvh.service.engine import optimize
    from clbvh.service.engine.optimize_twin import numpy_pass

    triangles = SCENES["soup"]
    options = BuildOptions(method="sweep", optimize=6, c_trav=1.0)
    greedy = build(triangles, options.replace(optimize=0), statistics=False)
    scale = optimize.tree_scale(greedy)
    plain = numpy_pass(scale, options)
    checked: list[int] = []

    def checking(roots: list[np.ndarray], *tree: np.ndarray) -> int:
        changed = plain(roots, *tree)
        lo, hi, left, right, count, cost = tree
        ones = np.where(left < 0, 0, -1)
        again = optimize.subtree_costs(lo, hi, left, right, ones, options, scale)
        np.testing.assert_array_equal(count, again[0])
        np.testing.assert_array_equal(cost, again[1])
        checked.append(sum(level.size for level in roots))
        return changed

    dirty, _ = optimize.optimize_tree(greedy, triangles, options, checking)
    assert len(checked) >= 3 and checked[1] < checked[0]  # later passes take fewer roots
    monkeypatch.setattr(optimize, "dirty_roots",
                        lambda levels, left, *_: np.ones(left.shape[0], dtype=bool))
    full, _ = optimize.optimize_tree(greedy, triangles, options, plain)
    assert_same_arrays(dirty, full)


def test_the_optimiser_is_deterministic() -> None:
    triangles = SCENES["soup"]
    options = BuildOptions(optimize="auto")
    first = build(triangles, options)
    for _ in range(2):
        assert_same_arrays(first, build(triangles, options))


def test_corpus_mesh_matches_the_twin(corpus: Path) -> None:
    triangles = load_corpus_triangles(corpus / "suzanne.ply")
    options = resolve_options("max")
    greedy, tree = _optimised(triangles, options)
    check_tree(tree, triangles, options)
    assert tree.stats["sah_cost"] < tree.stats["sah_cost_before_optimize"]
    assert_same_arrays(tree, optimize_numpy(greedy, triangles, options))


@pytest.mark.parametrize("triangles", [
    np.repeat(sphere_triangles(1)[:1], 600, axis=0),  # identical: every area equal
    np.zeros((50, 3, 3), np.float32),  # points: a zero-area root
    sphere_triangles(0)[:1], sphere_triangles(0)[:2],
], ids=["identical", "points", "one", "two"])
def test_degenerate_meshes_stay_valid(triangles: np.ndarray) -> None:
    options = BuildOptions(optimize="auto")
    greedy, tree = _optimised(triangles, options)
    check_tree(tree, triangles, options)
    assert tree.stats["sah_cost"] <= tree.stats["sah_cost_before_optimize"]
    assert_same_arrays(tree, optimize_numpy(greedy, triangles, options))


def test_optimised_tree_finds_the_closest_hits() -> None:
    triangles = SCENES["sphere"]
    tree = build(triangles, BuildOptions(optimize="auto"))
    rng = np.random.default_rng(7)
    origins = (rng.standard_normal((400, 3)) * 2.0).astype(np.float32)
    directions = (rng.random((400, 3)) - 0.5 - origins).astype(np.float32)
    hits = closest_hit(*tree.arrays().values(), triangles, origins, directions)
    reference = brute_force_closest_hit(triangles, origins, directions)
    assert np.count_nonzero(np.isfinite(reference["t"])) > 100
    np.testing.assert_array_equal(hits["t"], reference["t"])


def test_optimize_option_validation() -> None:
    for bad in (-1, 17, True, "x", 1.5):
        with pytest.raises(OptionError):
            BuildOptions(optimize=bad)  # type: ignore[arg-type]
    assert parse_optimize("auto") == "auto" and parse_optimize("3") == 3
    assert parse_optimize(None) is None
    with pytest.raises(OptionError):
        parse_optimize("many")


def test_quality_max_and_negative_overheads() -> None:
    assert resolve_options("max") == BuildOptions(
        method="sweep", subtree_threshold=SWEEP_SUBTREE_THRESHOLD, optimize="auto")
    assert resolve_options(max_cost_overhead=QUALITY_WORST_OVERHEAD["max"]).optimize == "auto"
    assert resolve_options(max_cost_overhead=0.0).optimize == 0
    with pytest.raises(OptionError):
        resolve_options(max_cost_overhead=QUALITY_WORST_OVERHEAD["max"] - 0.01)


@pytest.mark.slow
def test_service_takes_optimize_and_quality_max() -> None:
    import httpx
    from clbvh.client import Client
    from test_service import running_server

    triangles = SCENES["soup"]
    expected = build(triangles, resolve_options("max"))
    with running_server(cache_bytes="0") as server, Client(server.url, timeout=120.0) as client:
        tree = client.build(triangles, quality="max")
        assert_same_arrays(tree, expected)
        stats = client.stats(triangles, optimize="2")
        assert stats["optimize_passes"] <= 2 and stats["options"]["optimize"] == 2
        assert stats["sah_cost"] < stats["sah_cost_before_optimize"]
        picked = client.stats(triangles, max_cost_overhead=QUALITY_WORST_OVERHEAD["max"])
        assert picked["options"]["optimize"] == "auto"
        for query in ("optimize=many", "optimize=99", "quality=best"):
            answer = httpx.post(f"{server.url}/v1/bvh?{query}", content=triangles.tobytes(),
                                headers={"Content-Type": "application/x-clbvh-triangles"},
                                timeout=60.0)
            assert answer.status_code in (400, 422), (query, answer.status_code)
            assert "optimize" in answer.text or "quality" in answer.text


def test_the_same_tree_on_one_device_and_a_shared_pool_of_two(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A forced shared build (another node order, the same decisions) optimises to the
    one-device bytes: the layout is canonical and no decision depends on node indices."""
    from clbvh.service.engine import multidevice
    from clbvh.service.engine.device import select_devices

    mesh = np.concatenate([random_soup(3000, seed=9), sphere_triangles(3)])
    monkeypatch.setattr(multidevice, "SHARED_MIN_TRIANGLES", mesh.shape[0] - 1)
    monkeypatch.setattr(multidevice, "TASK_DIVISOR", 16)
    monkeypatch.setattr(multidevice, "SHARE", "always")
    options = BuildOptions(method="sweep", optimize="auto")
    one, two = select_devices("1"), select_devices("2")
    single = build(mesh, options, device=one[0])
    shared = build(mesh, options, devices=two)
    assert shared.stats["devices_used"] == 2 and shared.stats["shared_tasks"] > 1
    plain = build(mesh, options.replace(optimize=0), devices=two)
    assert plain.left.tobytes() != build(mesh, options.replace(optimize=0),
                                         device=one[0]).left.tobytes()  # another order
    assert_same_arrays(shared, single)
    check_tree(shared, mesh, options)
