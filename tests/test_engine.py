"""The engine end to end: ``engine.build`` on generated and corpus meshes, checked against
the tree invariants (``invariants.check_tree``) and against the float64 twin
(``twin.build_twin``), which applies the same rules in float64.

Every build here is compared with something computed independently in the test: the
twin's tree, the float64 statistics, a second build, a build in a fresh process.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import trimesh
from clbvh.service.engine import build, build_batch, errors
from clbvh.service.engine.builder import CHUNK, build_on_device
from clbvh.service.engine.device import default_device
from clbvh.service.engine.geometry import bin_scale, bins_for
from clbvh.service.engine.options import MAX_DEPTH, SAH_DEPTH_LIMIT, BuildOptions
from clbvh.service.engine.result import ARRAY_NAMES, BuildResult
from clbvh.service.engine.stats import node_depths
from clbvh.service.engine.twin import build_twin
from clbvh.service.input.meshio import load_triangles
from conftest import (
    corpus_files,
    flat_grid,
    load_corpus_triangles,
    random_soup,
    sphere_triangles,
)
from invariants import assert_same_arrays, check_tree, node_records, renamed_to_kept


def _module_exists(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


HAVE_SWEEP = _module_exists("clbvh.service.engine.sweep")
needs_sweep = pytest.mark.skipif(
    not HAVE_SWEEP, reason="clbvh.service.engine.sweep (the sweep builder) is not written yet")

#: Cost of a device build relative to the twin's on the same options (float32 vs float64
#: decisions may differ at bin boundaries and near-ties).
TWIN_COST_RTOL = 1e-4
#: Device float32 (Kahan) sums vs the float64 recomputation.
DEVICE_SUM_RTOL = 1e-5
#: subtree_threshold 0 vs default: the same rules, so the same tree.
THRESHOLD_RTOL = 1e-6
#: Corpus meshes small enough for the twin (a per-node Python loop, ~30 µs a node).
TWIN_CORPUS_LIMIT = 15_000


# -- generated meshes ---------------------------------------------------------------------

def one_triangle() -> np.ndarray:
    return np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0.5]]], dtype=np.float32)


def two_triangles() -> np.ndarray:
    return np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]],
                     [[3, 0, 1], [4, 0, 1], [3, 1, 2]]], dtype=np.float32)


def coincident(copies: int = 40) -> np.ndarray:
    """Many copies of one triangle: every centroid coincides, so only index splits apply."""
    return np.repeat(one_triangle(), copies, axis=0)


def collinear_centroids(n: int = 60) -> np.ndarray:
    """Small upright triangles in a row along x: centroids on a line, a flat root box."""
    x = np.arange(n, dtype=np.float32)
    tri = np.zeros((n, 3, 3), dtype=np.float32)
    tri[:, 0, 0], tri[:, 1, 0], tri[:, 2, 0] = x, x + 0.75, x + 0.25
    tri[:, 2, 1] = 1.0
    return tri


def segment_line(n: int = 40) -> np.ndarray:
    """Degenerate triangles whose vertices all lie on the x axis: a root of zero area."""
    x = np.arange(n, dtype=np.float32)
    tri = np.zeros((n, 3, 3), dtype=np.float32)
    tri[:, 0, 0], tri[:, 1, 0], tri[:, 2, 0] = x, x + 0.5, x + 1.0
    return tri


def zero_area(n: int = 300, seed: int = 3) -> np.ndarray:
    """Zero-area triangles scattered in a cube: points (3 equal vertices) and needles
    (3 collinear vertices)."""
    rng = np.random.default_rng(seed)
    a = rng.random((n, 3))
    d = 0.05 * rng.standard_normal((n, 3))
    t = np.stack([np.zeros(n), np.full(n, 0.5), np.ones(n)], axis=1)
    tri = a[:, None, :] + t[:, :, None] * d[:, None, :]
    tri[: n // 3] = a[: n // 3, None, :]  # points
    return tri.astype(np.float32)


def lattice(n: int = 6) -> np.ndarray:
    """Small triangles on an integer 3-D lattice: every coordinate, centroid, bin position
    and area is exact in float32, so float32 and float64 take identical decisions."""
    g = np.arange(n, dtype=np.float32)
    x, y, z = (a.ravel() for a in np.meshgrid(g, g, g, indexing="ij"))
    base = np.stack([x, y, z], axis=-1) * 4.0
    offsets = np.array([[0, 0, 0], [2, 0, 0], [0, 1, 1]], dtype=np.float32)
    return (base[:, None, :] + offsets[None]).astype(np.float32)


MESHES: dict[str, Callable[[], np.ndarray]] = {
    "one": one_triangle,
    "two": two_triangles,
    "sphere": lambda: sphere_triangles(2),  # 320: a level split, then small subtrees
    "soup": lambda: random_soup(1500, seed=1),  # a root of two chunks
    "flat_grid": lambda: flat_grid(12),
    "coincident": coincident,
    "collinear": collinear_centroids,
    "segment_line": segment_line,
    "zero_area": zero_area,
}

#: Exactly representable meshes (see ``lattice``): the device tree must equal the twin's.
EXACT_MESHES: dict[str, Callable[[], np.ndarray]] = {
    "flat_grid": lambda: flat_grid(12),
    "lattice": lattice,
    "coincident": coincident,
    "collinear": collinear_centroids,
}

METHODS = [
    pytest.param(BuildOptions(bins=2), id="binned2"),
    pytest.param(BuildOptions(bins=4), id="binned4"),
    pytest.param(BuildOptions(bins=16), id="binned16"),
    pytest.param(BuildOptions(bins=16, adaptive_bins=False), id="binned16fixed"),
    pytest.param(BuildOptions(bins=64), id="binned64"),
    pytest.param(BuildOptions(method="sweep"), id="sweep", marks=needs_sweep),
]
#: Power-of-two bin counts on every node (adaptive bins give 4 + n//16, e.g. 5, 7, 9, for
#: which float32 and float64 bin positions may differ at boundaries), and the sweep.
EXACT_METHODS = [
    pytest.param(BuildOptions(bins=2, adaptive_bins=False), id="binned2"),
    pytest.param(BuildOptions(bins=4, adaptive_bins=False), id="binned4"),
    pytest.param(BuildOptions(bins=16, adaptive_bins=False), id="binned16"),
    pytest.param(BuildOptions(bins=64, adaptive_bins=False), id="binned64"),
    pytest.param(BuildOptions(method="sweep"), id="sweep", marks=needs_sweep),
]
THRESHOLDS = [pytest.param(0, id="t0"), pytest.param(BuildOptions().subtree_threshold, id="tdef")]

_mesh_cache: dict[str, np.ndarray] = {}


def mesh(name: str) -> np.ndarray:
    if name not in _mesh_cache:
        _mesh_cache[name] = (MESHES | EXACT_MESHES)[name]()
    return _mesh_cache[name]


def relative(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


# -- generated meshes: invariants, twin, device sums, thresholds --------------------------

@pytest.mark.parametrize("threshold", THRESHOLDS)
@pytest.mark.parametrize("base", METHODS)
@pytest.mark.parametrize("name", list(MESHES))
def test_generated_mesh_against_twin(name: str, base: BuildOptions, threshold: int) -> None:
    """check_tree, SAH cost within 1e-4 of the twin's, device sums within 1e-5."""
    tri = mesh(name)
    options = base.replace(subtree_threshold=threshold)
    result = build(tri, options)
    twin = build_twin(tri, options)
    check_tree(result, tri, options)
    assert result.stats["sah_cost_relative_error"] < DEVICE_SUM_RTOL, result.stats
    check_tree(twin, tri, options)
    assert result.stats["options"] == options.to_dict()
    assert relative(result.stats["sah_cost"], twin.stats["sah_cost"]) < TWIN_COST_RTOL, \
        (result.stats["sah_cost"], twin.stats["sah_cost"])


@pytest.mark.parametrize("base", METHODS)
@pytest.mark.parametrize("name", list(MESHES))
def test_subtree_threshold_gives_the_same_tree(name: str, base: BuildOptions) -> None:
    """subtree_threshold only moves work between kernels: same cost (1e-6), same
    primitive order, and the same multiset of nodes up to numbering."""
    tri = mesh(name)
    level = build(tri, base.replace(subtree_threshold=0))
    mixed = build(tri, base.replace(subtree_threshold=BuildOptions().subtree_threshold))
    assert relative(level.stats["sah_cost"], mixed.stats["sah_cost"]) < THRESHOLD_RTOL
    assert np.array_equal(level.prim_index, mixed.prim_index)
    assert level.node_count == mixed.node_count
    assert node_records(level) == node_records(mixed)


@pytest.mark.parametrize("threshold", THRESHOLDS)
@pytest.mark.parametrize("base", EXACT_METHODS)
@pytest.mark.parametrize("name", list(EXACT_MESHES))
def test_exact_inputs_give_the_twin_tree(name: str, base: BuildOptions, threshold: int) -> None:
    """On inputs where float32 is exact (integer coordinates, power-of-two bins on every
    node), the device and the float64 twin take every decision alike: byte-identical
    arrays (the same nodes, numbered depth first in small subtrees)."""
    tri = mesh(name)
    options = base.replace(subtree_threshold=threshold)
    result = build(tri, options)
    twin = build_twin(tri, options)
    if threshold == 0:
        assert_same_arrays(result, twin)
    else:  # small subtrees are numbered depth first: compare without the numbering
        assert np.array_equal(result.prim_index, twin.prim_index)
        assert node_records(result) == node_records(twin)
    assert result.stats["sah_cost"] == twin.stats["sah_cost"]


@pytest.mark.parametrize("threshold", [0, 8])
def test_children_of_an_index_split_are_binned_by_their_own_pass(threshold: int) -> None:
    """A centroid extent of ~2e-38: 16 bins overflow the bin scale (the root has no plane
    and splits by index), the 6 bins of its 32-primitive children do not, so the children
    are binned although no partition binned them (bin_chunks at a later level, fresh
    slots): the tree equals the twin's, array for array."""
    rng = np.random.default_rng(1)
    corner = rng.integers(0, 8, size=(64, 1, 3)).astype(np.float64)
    unit = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float64)
    tri = ((corner + unit) * 2.0 ** -128).astype(np.float32)
    cen = np.float32(0.5) * tri.min(1) + np.float32(0.5) * tri.max(1)
    extent = float((cen.max(0) - cen.min(0)).max())
    assert bin_scale(extent, bins_for(64, 16, True)) == 0.0
    assert bin_scale(extent, bins_for(32, 16, True)) > 0.0
    options = BuildOptions(subtree_threshold=threshold)
    result, twin = build(tri, options), build_twin(tri, options)
    assert result.stats["levels"] >= 3
    if threshold == 0:
        assert_same_arrays(result, twin)
    else:
        assert node_records(result) == node_records(twin)
    assert np.array_equal(result.prim_index, twin.prim_index)


def test_zero_area_root_device_statistics_are_finite() -> None:
    """All vertices on one line: every area is 0, and both the float64 statistics and the
    device sums count nodes instead (area 1 each), so the cost stays finite."""
    tri = segment_line()
    result = build(tri)
    assert np.isfinite(result.stats["sah_cost_device"]), result.stats["sah_cost_device"]
    assert result.stats["sah_cost_relative_error"] < DEVICE_SUM_RTOL


@pytest.mark.parametrize("name", ["triangle_1e-39", "sphere_2^-135"])
def test_tiny_scene_device_statistics_are_finite(name: str) -> None:
    """Coordinates of 1e-39 (float32 subnormals) are accepted by meshio; the float64
    statistics handle them, the device sums must too."""
    if name == "triangle_1e-39":
        tri = np.array([[[0, 0, 0], [1e-39, 0, 0], [0, 1e-39, 0]]], dtype=np.float32)
    else:
        tri = np.ldexp(sphere_triangles(2).astype(np.float64) + 1.0, -135).astype(np.float32)
    loaded = load_triangles(tri)
    assert loaded.count == tri.shape[0]
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        result = build(loaded)
    assert np.isfinite(result.stats["sah_cost"])
    assert np.isfinite(result.stats["sah_cost_device"]), result.stats["sah_cost_device"]
    assert result.stats["sah_cost_relative_error"] < DEVICE_SUM_RTOL


# -- structure of special cases -----------------------------------------------------------

def test_single_triangle_is_a_root_leaf() -> None:
    tri = one_triangle()
    result = build(tri)
    check_tree(result, tri)
    assert result.node_count == 1
    assert result.left.tolist() == [-1] and result.count.tolist() == [1]
    assert result.stats["sah_cost"] == pytest.approx(BuildOptions().c_isect)


@pytest.mark.parametrize("max_leaf", [1, 3, 8])
def test_coincident_centroids_split_by_index(max_leaf: int) -> None:
    """No plane separates coincident centroids: index splits (first n//2 left) until
    every leaf fits, so leaves are within one of each other in size."""
    tri = coincident(37)
    options = BuildOptions(max_leaf_size=max_leaf, subtree_threshold=0)
    result = build(tri, options)
    check_tree(result, tri, options)
    leaf_sizes = result.count[result.left < 0]
    assert leaf_sizes.max() <= max_leaf
    assert leaf_sizes.max() - leaf_sizes.min() <= 1
    # Index splits keep the input order: the leaves read 0..n-1 in slot order.
    assert np.array_equal(result.prim_index, np.arange(tri.shape[0]))


def peeling_chains(per_axis: int = 60) -> np.ndarray:
    """Three chains of flat triangles, at 4^-k on x, y and z (centroids 0 on the other
    axes): with 2 bins the only plane of an axis cuts at the middle of the centroid range,
    which holds one triangle above it, so every SAH split peels off a single triangle."""
    k = np.arange(per_axis)
    pos = np.ldexp(1.0, -2 * k)
    tris = []
    for axis in range(3):
        u, v = (axis + 1) % 3, (axis + 2) % 3
        tri = np.zeros((per_axis, 3, 3))
        tri[:, :, axis] = pos[:, None]
        tri[:, 0, u], tri[:, 0, v] = -1.0, -1.0
        tri[:, 1, u], tri[:, 1, v] = 1.0, -1.0
        tri[:, 2, u], tri[:, 2, v] = 0.0, 1.0
        tris.append(tri)
    return np.concatenate(tris).astype(np.float32)


@pytest.mark.parametrize("threshold", THRESHOLDS)
def test_deep_chain_is_split_by_index_past_the_sah_depth_limit(threshold: int) -> None:
    """SAH alone would need one level per triangle (180); past SAH_DEPTH_LIMIT the builder
    splits by index and ends within MAX_DEPTH, exactly as the twin does."""
    tri = peeling_chains()
    options = BuildOptions(bins=2, max_leaf_size=1, subtree_threshold=threshold)
    result = build(tri, options)
    depth = int(check_tree(result, tri, options)["depth"].max())
    assert SAH_DEPTH_LIMIT < depth <= MAX_DEPTH, depth
    twin = build_twin(tri, options)
    assert relative(result.stats["sah_cost"], twin.stats["sah_cost"]) < TWIN_COST_RTOL
    assert np.array_equal(result.prim_index, twin.prim_index)


@pytest.mark.parametrize("exponent", [-60, 60])
def test_power_of_two_scaling_changes_only_the_boxes(exponent: int) -> None:
    """area_scale makes the build scale free: scaling the mesh by 2^k (exact) scales the
    boxes by 2^k and leaves every decision, hence every other array, identical."""
    tri = random_soup(800, seed=5)
    scaled = np.ldexp(tri, exponent).astype(np.float32)
    a, b = build(tri), build(scaled)
    for name in ("left", "right", "first", "count", "prim_index"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(np.ldexp(a.node_min, exponent), b.node_min)
    assert np.array_equal(np.ldexp(a.node_max, exponent), b.node_max)
    assert a.stats["sah_cost"] == b.stats["sah_cost"]
    check_tree(b, scaled)


@pytest.mark.parametrize("extra", [1, CHUNK + 1])
@pytest.mark.parametrize("options", [
    pytest.param(BuildOptions(bins=256, subtree_threshold=0), id="levels-256bins"),
    pytest.param(BuildOptions(max_leaf_size=1, subtree_threshold=4096), id="subtree-4096"),
])
def test_chunk_boundaries_against_twin(extra: int, options: BuildOptions) -> None:
    """Nodes just over one and two chunks (a chunk of one primitive), every seventh
    triangle a copy of the first; the level path with the most bins, and the subtree
    kernel on its largest node."""
    tri = random_soup(CHUNK + extra, seed=extra, size=0.01)
    tri[::7] = tri[0]
    result = build(tri, options)
    check_tree(result, tri, options)
    assert result.stats["sah_cost_relative_error"] < DEVICE_SUM_RTOL
    twin = build_twin(tri, options)
    assert relative(result.stats["sah_cost"], twin.stats["sah_cost"]) < TWIN_COST_RTOL


TINY_MESHES: dict[str, Callable[[], np.ndarray]] = {
    "one": one_triangle,
    "two": two_triangles,
    "coincident8": lambda: coincident(8),
    "soup8": lambda: random_soup(8, seed=21),
    "soup5_line": lambda: segment_line(5),
}


@pytest.mark.parametrize("base", [
    pytest.param(BuildOptions(), id="default"),
    pytest.param(BuildOptions(bins=4, adaptive_bins=False, max_leaf_size=1), id="bins4-leaf1"),
    pytest.param(BuildOptions(c_trav=4.0, max_leaf_size=3), id="dear-trav"),
])
@pytest.mark.parametrize("name", list(TINY_MESHES))
def test_tiny_meshes_host_port_equals_device(name: str, base: BuildOptions) -> None:
    """Meshes the engine builds on the host (hostbuild) give the device's bytes: compare
    engine.build with builder.build_on_device on the same options."""
    from clbvh.service.engine import finish_statistics, on_host
    from clbvh.service.engine.builder import build_on_device
    from clbvh.service.engine.device import default_device

    tri = TINY_MESHES[name]()
    assert on_host(tri.shape[0], base), "this mesh is no longer built on the host"
    engine_result = build(tri, base)
    device_result = build_on_device(tri, base, default_device())
    finish_statistics(device_result, base)
    check_tree(engine_result, tri, base)
    check_tree(device_result, tri, base)
    assert_same_arrays(engine_result, device_result)
    assert engine_result.stats["sah_cost"] == device_result.stats["sah_cost"]
    assert engine_result.stats["sah_cost_device"] == pytest.approx(
        device_result.stats["sah_cost_device"], rel=1e-6)


# -- determinism --------------------------------------------------------------------------

@pytest.mark.parametrize("threshold", THRESHOLDS)
@pytest.mark.parametrize("name", ["sphere", "soup", "zero_area"])
def test_same_input_twice_gives_identical_arrays(name: str, threshold: int) -> None:
    tri = mesh(name)
    options = BuildOptions(subtree_threshold=threshold)
    assert_same_arrays(build(tri, options), build(tri.copy(), options))


def test_multi_chunk_build_is_deterministic() -> None:
    """Big enough for several chunks per node (CHUNK = 1024) at the top levels."""
    tri = random_soup(6 * CHUNK + 123, seed=11)
    first = build(tri)
    check_tree(first, tri)
    for _ in range(2):
        assert_same_arrays(first, build(tri))


FRESH_PROCESS_SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np
    from clbvh.service.engine.device import default_device
    from clbvh.service.engine import build
    from clbvh.service.engine.options import BuildOptions
    tri = np.load(sys.argv[1])
    for i, threshold in enumerate((0, 256)):
        result = build(tri, BuildOptions(bins=int(sys.argv[3]), subtree_threshold=threshold))
        np.savez(sys.argv[2] + f"{i}.npz", **result.arrays())
    print(default_device().compute_units)
""")


@pytest.mark.parametrize("threads", [None, 1], ids=["default", "one_thread"])
def test_fresh_process_gives_identical_arrays(tmp_path: Path, threads: int | None) -> None:
    """A build in another process, optionally with PoCL on one worker thread (one compute
    unit), gives the same bytes: no result depends on scheduling."""
    tri = np.concatenate([random_soup(3000, seed=7), sphere_triangles(2)])
    np.save(tmp_path / "tri.npy", tri)
    bins = 32
    env = dict(os.environ)
    if threads is not None:
        env["POCL_MAX_PTHREAD_COUNT"] = str(threads)
    done = subprocess.run([sys.executable, "-c", FRESH_PROCESS_SCRIPT, str(tmp_path / "tri.npy"),
                           str(tmp_path / "out"), str(bins)], timeout=120, env=env,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    if threads is not None:
        assert int(done.stdout.split()[-1]) == threads
    for i, threshold in enumerate((0, 256)):
        here = build(tri, BuildOptions(bins=bins, subtree_threshold=threshold))
        with np.load(tmp_path / f"out{i}.npz") as there:
            assert sorted(there.files) == sorted(ARRAY_NAMES)
            assert_same_arrays(here, there)


# -- options ------------------------------------------------------------------------------

def test_higher_traversal_cost_gives_shallower_trees_and_bigger_leaves() -> None:
    tri = sphere_triangles(3)
    cheap = build(tri, BuildOptions(c_trav=0.1))
    dear = build(tri, BuildOptions(c_trav=4.0))
    check_tree(dear, tri)
    assert dear.stats["leaf_size_mean"] > cheap.stats["leaf_size_mean"]
    assert dear.node_count < cheap.node_count
    assert dear.stats["mean_leaf_depth"] < cheap.stats["mean_leaf_depth"]
    assert dear.stats["max_depth"] <= cheap.stats["max_depth"]


def test_higher_intersection_cost_gives_smaller_leaves() -> None:
    tri = sphere_triangles(3)
    base = build(tri, BuildOptions(c_trav=2.0))
    dear = build(tri, BuildOptions(c_trav=2.0, c_isect=8.0))
    assert dear.stats["leaf_size_mean"] < base.stats["leaf_size_mean"]
    assert dear.node_count > base.node_count


def test_cost_constants_scale_the_cost_as_documented() -> None:
    """sah_cost = c_trav·interior_area_sum + c_isect·leaf_area_count_sum."""
    tri = random_soup(1000, seed=2)
    options = BuildOptions(c_trav=1.25, c_isect=3.0)
    stats = build(tri, options).stats
    expected = 1.25 * stats["interior_area_sum"] + 3.0 * stats["leaf_area_count_sum"]
    assert stats["sah_cost"] == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("threshold", THRESHOLDS)
def test_max_leaf_size_one_gives_single_triangle_leaves(threshold: int) -> None:
    tri = np.concatenate([sphere_triangles(2), coincident(9)])
    options = BuildOptions(max_leaf_size=1, subtree_threshold=threshold)
    result = build(tri, options)
    check_tree(result, tri, options)
    assert np.all(result.count[result.left < 0] == 1)
    assert result.node_count == 2 * tri.shape[0] - 1


def test_bigger_max_leaf_size_allows_bigger_leaves() -> None:
    tri = sphere_triangles(3)
    small = build(tri, BuildOptions(c_trav=8.0, max_leaf_size=4))
    big = build(tri, BuildOptions(c_trav=8.0, max_leaf_size=64))
    check_tree(big, tri, BuildOptions(c_trav=8.0, max_leaf_size=64))
    assert small.stats["leaf_size_max"] <= 4
    assert big.stats["leaf_size_max"] > 4
    assert big.node_count < small.node_count


def test_adaptive_bins_change_the_tree() -> None:
    """With adaptive bins, nodes under (bins - 4)·16 primitives get fewer bins."""
    tri = sphere_triangles(3)
    fixed = build(tri, BuildOptions(bins=64, adaptive_bins=False))
    adaptive = build(tri, BuildOptions(bins=64, adaptive_bins=True))
    check_tree(adaptive, tri, BuildOptions(bins=64, adaptive_bins=True))
    assert fixed.stats["sah_cost"] != adaptive.stats["sah_cost"]
    with pytest.raises(AssertionError):
        assert_same_arrays(fixed, adaptive)
    # A node over (64 - 4)·16 = 960 primitives gets all 64 bins either way: the root split.
    assert fixed.left[0] == adaptive.left[0] == 1
    assert fixed.count[1] == adaptive.count[1]


def test_bins_change_the_tree() -> None:
    tri = random_soup(2000, seed=4)
    trees = {bins: build(tri, BuildOptions(bins=bins)) for bins in (2, 16, 64)}
    costs = {bins: tree.stats["sah_cost"] for bins, tree in trees.items()}
    assert len(set(costs.values())) == 3, costs
    with pytest.raises(AssertionError):
        assert_same_arrays(trees[2], trees[64])


@needs_sweep
def test_sweep_is_not_worse_than_two_bins() -> None:
    tri = random_soup(1500, seed=1)
    sweep = build(tri, BuildOptions(method="sweep"))
    binned = build(tri, BuildOptions(bins=2))
    check_tree(sweep, tri, BuildOptions(method="sweep"))
    assert sweep.stats["sah_cost"] < binned.stats["sah_cost"]


def test_level_by_level_to_the_leaves_holds_no_bins_per_node() -> None:
    # subtree_threshold=0 puts every small node on a level: they are binned from their
    # primitives, so the device memory stays a small multiple of the default build's
    # (a run of bins per child, 3 KB each, made it 22x on 40k triangles).
    triangles = random_soup(40_000, seed=5)
    device = default_device()
    default = build_on_device(triangles, BuildOptions(), device)
    level_by_level = build_on_device(triangles, BuildOptions(subtree_threshold=0), device)
    assert (level_by_level.stats["peak_device_bytes"]
            < 3 * default.stats["peak_device_bytes"])
    assert level_by_level.stats["small_subtrees"] == 0
    check_tree(level_by_level, triangles)


def test_dropped_triangles_are_reported() -> None:
    tri = random_soup(50, seed=9)
    tri[[3, 17]] = np.nan
    loaded = load_triangles(tri, drop_invalid=True)
    result = build(loaded, BuildOptions(drop_invalid=True))
    assert result.stats["dropped_triangles"] == 2
    # prim_index names the source's triangles: every one but the two dropped.
    kept = np.setdiff1d(np.arange(50), [3, 17])
    assert np.array_equal(np.sort(result.prim_index), kept)
    check_tree(renamed_to_kept(result, kept), tri[kept])
    # The same tree as a build of the kept triangles alone, but for the naming.
    alone = build(tri[kept])
    assert np.array_equal(kept[alone.prim_index], result.prim_index)
    assert np.array_equal(alone.node_min, result.node_min)


@pytest.mark.parametrize(("option", "value"), [
    ("bins", 1), ("bins", 257), ("bins", 0), ("bins", 16.0), ("bins", "16"),
    ("method", "sah"), ("method", None), ("adaptive_bins", 1), ("adaptive_bins", "yes"),
    ("c_trav", 0.0), ("c_trav", -1.0), ("c_trav", 1e6), ("c_trav", float("nan")),
    ("c_trav", float("inf")), ("c_trav", "0.5"),
    ("c_isect", 0), ("c_isect", float("nan")), ("c_isect", 2e6),
    ("max_leaf_size", 0), ("max_leaf_size", 256), ("max_leaf_size", 2.0),
    ("subtree_threshold", -1), ("subtree_threshold", 4097), ("subtree_threshold", 1.5),
])
def test_invalid_options_raise_option_error(option: str, value: object) -> None:
    with pytest.raises(errors.OptionError) as info:
        BuildOptions(**{option: value})
    assert info.value.details.get("option") == option
    assert info.value.kind == "invalid_option"
    with pytest.raises(errors.OptionError):
        BuildOptions().replace(**{option: value})


@pytest.mark.parametrize("bad", [
    np.zeros((0, 3, 3), dtype=np.float32),
    np.zeros((4, 3), dtype=np.float32),
    np.zeros((4, 3, 2), dtype=np.float32),
])
def test_bad_triangle_arrays_raise_mesh_error(bad: np.ndarray) -> None:
    with pytest.raises(errors.MeshError):
        build(bad)


def test_a_mesh_object_is_refused_with_a_typed_error_naming_load_triangles() -> None:
    with pytest.raises(errors.MeshError, match=r"not Trimesh.*load_triangles"):
        build(trimesh.creation.icosphere(subdivisions=1))
    with pytest.raises(errors.MeshError, match="not list"):
        build_batch([[[0, 0, 0], [1, 0]]])


# -- check_tree itself catches broken trees -----------------------------------------------

def _corrupt(result: BuildResult, how: str) -> BuildResult:
    arrays = {name: array.copy() for name, array in result.arrays().items()}
    interior = np.flatnonzero(arrays["left"] >= 0)
    leaves = np.flatnonzero(arrays["left"] < 0)
    if how == "swap_prims":
        arrays["prim_index"][[0, 1]] = arrays["prim_index"][[0, 0]]
    elif how == "shrink_leaf_box":
        leaf = leaves[np.argmax(arrays["count"][leaves])]
        arrays["node_max"][leaf] = np.nextafter(arrays["node_max"][leaf], -np.inf)
    elif how == "grow_parent_box":
        arrays["node_min"][interior[-1]] -= 1.0
    elif how == "leaf_count":
        arrays["count"][leaves[0]] += 1
    elif how == "right_link":
        arrays["right"][interior[0]] += 2
    elif how == "interior_first":
        arrays["first"][interior[-1]] += 1
    return BuildResult(**arrays, stats={})


@pytest.mark.parametrize("how", ["swap_prims", "shrink_leaf_box", "grow_parent_box",
                                 "leaf_count", "right_link", "interior_first"])
def test_check_tree_rejects_corrupted_trees(how: str) -> None:
    tri = sphere_triangles(2)
    result = build(tri)
    check_tree(result, tri)
    with pytest.raises(AssertionError):
        check_tree(_corrupt(result, how), tri)


def test_check_tree_rejects_oversized_leaves_and_wrong_stats() -> None:
    tri = sphere_triangles(2)
    result = build(tri, BuildOptions(c_trav=8.0, max_leaf_size=16))
    assert result.stats["leaf_size_max"] > 4
    with pytest.raises(AssertionError, match="max_leaf_size"):
        check_tree(result, tri, BuildOptions(max_leaf_size=4))
    wrong = BuildResult(**result.arrays(), stats={**result.stats,
                                                 "sah_cost": result.stats["sah_cost"] * 1.01})
    with pytest.raises(AssertionError, match="sah_cost"):
        check_tree(wrong, tri)


# -- corpus -------------------------------------------------------------------------------

CORPUS = corpus_files()


@pytest.mark.corpus
@pytest.mark.parametrize("path", CORPUS, ids=[p.stem for p in CORPUS])
def test_corpus_default_build(corpus: Path, path: Path) -> None:
    """check_tree of the default build of every corpus mesh; the twin's cost too for the
    meshes it can build quickly."""
    tri = load_corpus_triangles(path)
    result = build(tri)
    check_tree(result, tri)
    assert result.stats["sah_cost_relative_error"] < DEVICE_SUM_RTOL
    if tri.shape[0] <= TWIN_CORPUS_LIMIT:
        twin = build_twin(tri)
        assert relative(result.stats["sah_cost"], twin.stats["sah_cost"]) < TWIN_COST_RTOL, \
            (result.stats["sah_cost"], twin.stats["sah_cost"])


SMALL_CORPUS = [p for p in CORPUS if p.stem in ("suzanne", "spot")]


@pytest.mark.corpus
@pytest.mark.parametrize("path", SMALL_CORPUS, ids=[p.stem for p in SMALL_CORPUS])
@pytest.mark.parametrize("options", [
    pytest.param(BuildOptions(bins=4, subtree_threshold=0), id="binned4-t0"),
    pytest.param(BuildOptions(bins=64), id="binned64"),
    pytest.param(BuildOptions(method="sweep"), id="sweep", marks=needs_sweep),
])
def test_corpus_options_against_twin(corpus: Path, path: Path, options: BuildOptions) -> None:
    tri = load_corpus_triangles(path)
    result = build(tri, options)
    check_tree(result, tri, options)
    twin = build_twin(tri, options)
    assert relative(result.stats["sah_cost"], twin.stats["sah_cost"]) < TWIN_COST_RTOL


def test_statistics_left_for_later_are_the_same_statistics():
    """``build(statistics=False)`` + ``finish_statistics`` (the service's streamed answers)
    gives the statistics of ``build``, keys in the same order; only timings differ."""
    from clbvh.service.engine import build, finish_statistics

    triangles = np.random.default_rng(11).random((6000, 3, 3), dtype=np.float32)
    options = BuildOptions(max_leaf_size=6)
    whole = build(triangles, options)
    later = build(triangles, options, statistics=False)
    assert "sah_cost" not in later.stats
    finish_statistics(later, options)
    assert list(later.stats) == list(whole.stats)
    timing = {"build_seconds", "phase_seconds"}
    assert {k: v for k, v in later.stats.items() if k not in timing} == {
        k: v for k, v in whole.stats.items() if k not in timing}


@pytest.mark.parametrize("options", [
    BuildOptions(),
    BuildOptions(subtree_threshold=0),  # every node from the level loop
    BuildOptions(subtree_threshold=4096, max_leaf_size=1),  # nearly all from subtrees
    BuildOptions(method="sweep"),
    BuildOptions(adaptive_bins=False, bins=4),
])
def test_device_depths_match_the_tree_walk(options):
    """The builder's depths (level ranges + pack_subtrees) against their numpy twin,
    ``stats.node_depths``; the statistics use them instead of walking the tree."""
    from clbvh.service.engine import build

    rng = np.random.default_rng(21)
    for triangles in (rng.random((20_000, 3, 3), dtype=np.float32),
                      np.repeat(rng.random((1, 3, 3), dtype=np.float32), 3000, axis=0)):
        result = build(triangles, options)
        assert result.depth is not None and result.depth.dtype == np.int32
        np.testing.assert_array_equal(result.depth, node_depths(result.left))
        assert result.stats["max_depth"] == int(node_depths(result.left).max())
