"""Refit (``service/refit.py``, ``kernels/refit.cl``, ``POST /v1/bvh/{id}/refit``).

In-process: the device kernel against its numpy twin bit for bit, the original positions
against the build's boxes, moved vertices against ``check_tree``, the order keys and the
refit plan, the tree store's TTL and byte bound. Then a real ``clbvh serve`` with the real
clients: refits by id, wrong triangle counts, unknown and expired ids, stored trees of
cached answers, a disabled store.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from clbvh.client import AsyncClient, Client, MeshRejected, TreeNotFound
from clbvh.service.engine import build
from clbvh.service.engine.device import default_device
from clbvh.service.engine.options import BuildOptions
from clbvh.service.engine.refit import (
    Topology,
    from_order_keys,
    order_keys,
    plan_refit,
    refit_numpy,
    refit_on_device,
    refit_statistics,
)
from clbvh.service.engine.stats import node_depths, tree_statistics
from clbvh.service.http.store import TreeStore
from conftest import flat_grid, load_corpus_triangles, random_soup, sphere_triangles
from invariants import RECOMPUTED_KEYS, assert_same_arrays, check_tree, renamed_to_kept
from test_service import Server, _metrics, running_server

RAW = "application/x-clbvh-triangles"


def _rigid_motion(triangles: np.ndarray, seed: int, noise: float = 0.0) -> np.ndarray:
    """A random rotation and translation of ``triangles``, plus Gaussian noise per vertex."""
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    rotation = q * np.sign(np.diag(r))  # a uniformly random orthogonal matrix
    if np.linalg.det(rotation) < 0:
        rotation[:, 0] = -rotation[:, 0]
    moved = triangles.astype(np.float64) @ rotation.T + rng.uniform(-5, 5, 3)
    moved += noise * rng.standard_normal(moved.shape)
    return moved.astype(np.float32)


def _signed_zero_grid() -> np.ndarray:
    """A flat grid at z = ±0.0 (both signs in most boxes) and x = ±0.0 on one edge."""
    grid = flat_grid(8)
    rng = np.random.default_rng(1)
    grid[..., 2] = np.where(rng.random(grid.shape[:2]) < 0.5, np.float32(-0.0), np.float32(0))
    grid[..., 0] = np.where(grid[..., 0] == 0, np.float32(-0.0), grid[..., 0])
    return grid


MESHES = {
    "soup": lambda: random_soup(5000, seed=3),
    "sphere": lambda: sphere_triangles(3),
    "grid": lambda: flat_grid(12),  # zero extent in z
    "one": lambda: random_soup(1, seed=4),
    "two": lambda: random_soup(2, seed=5),
    "signed-zeros": _signed_zero_grid,
}
OPTIONS = {
    "default": BuildOptions(),
    "big-leaves": BuildOptions(max_leaf_size=32, bins=8),
    "sweep": BuildOptions(method="sweep"),
    "levels-only": BuildOptions(subtree_threshold=0, max_leaf_size=1),
}


def _built(name: str, options: BuildOptions | None = None) -> tuple[np.ndarray, object]:
    triangles = MESHES[name]()
    return triangles, build(triangles, options or BuildOptions())


# ------------------------------------------------------------------------------ order keys


def test_order_keys_order_floats_totally_and_invert_exactly() -> None:
    rng = np.random.default_rng(0)
    special = np.array([0.0, -0.0, 1e-45, -1e-45, 1.17e-38, -1.17e-38, 3.4e38, -3.4e38, 1.0,
                        -1.0, 2.0**100, -(2.0**100)], dtype=np.float32)
    values = np.concatenate([special, rng.standard_normal(5000).astype(np.float32),
                             (rng.standard_normal(500) * 1e30).astype(np.float32)])
    keys = order_keys(values)
    assert keys.dtype == np.int32
    assert from_order_keys(keys).tobytes() == values.tobytes()  # its own inverse, bit exact
    by_key = values[np.argsort(keys, kind="stable")]
    assert np.all(np.diff(by_key.astype(np.float64)) >= 0)  # increasing with the value
    # -0.0 is just below +0.0, so min/max of a box touching both are determined.
    assert order_keys(np.float32([-0.0]))[0] == -1 and order_keys(np.float32([0.0]))[0] == 0
    assert np.signbit(from_order_keys(np.minimum(order_keys(np.float32([0.0])),
                                                 order_keys(np.float32([-0.0])))))[0]


def test_the_plan_puts_children_before_parents() -> None:
    _, result = _built("soup")
    plan = plan_refit(result.left)
    interior = np.flatnonzero(result.left >= 0)
    assert np.array_equal(np.sort(plan.order), interior)  # every interior node, once
    assert np.array_equal(plan.leaves, np.flatnonzero(result.left < 0))
    assert plan.levels[0] == 0 and plan.levels[-1] == interior.size
    assert np.all(np.diff(plan.levels) > 0)
    depth = node_depths(result.left)
    done = np.zeros(result.node_count, dtype=bool)
    done[plan.leaves] = True
    previous_depth = None
    for begin, end in zip(plan.levels[:-1], plan.levels[1:], strict=True):
        nodes = plan.order[begin:end]
        assert np.unique(depth[nodes]).size == 1  # one level per launch
        if previous_depth is not None:
            assert depth[nodes[0]] < previous_depth  # deepest first
        previous_depth = depth[nodes[0]]
        kids = result.left[nodes]
        assert done[kids].all() and done[kids + 1].all()
        done[nodes] = True
    assert done.all()


# ------------------------------------------------------------------------------ kernel vs twin


@pytest.mark.parametrize("mesh", sorted(MESHES))
@pytest.mark.parametrize("option_name", sorted(OPTIONS))
def test_kernel_equals_the_numpy_twin_bit_for_bit(mesh: str, option_name: str) -> None:
    triangles, result = _built(mesh, OPTIONS[option_name])
    topology = Topology.of(result)
    device = default_device()
    for positions in (triangles, _rigid_motion(triangles, seed=7, noise=0.01),
                      triangles * np.float32(-1.0)):  # mirrored: every zero flips its sign
        out = refit_on_device(topology, positions, device)
        lo, hi = refit_numpy(topology, positions)
        assert out.node_min.dtype == np.float32 and out.node_min.shape == (result.node_count, 3)
        assert out.node_min.tobytes() == lo.tobytes(), "node_min differs from the twin"
        assert out.node_max.tobytes() == hi.tobytes(), "node_max differs from the twin"
        assert out.launches == 1 + plan_refit(result.left).levels.size - 1
        assert out.seconds > 0 and set(out.phase_seconds) == {"upload", "leaves", "interior",
                                                              "download"}


def test_signed_zeros_give_the_lowest_and_highest_zero() -> None:
    triangles, result = _built("signed-zeros")
    topology = Topology.of(result)
    out = refit_on_device(topology, triangles, default_device())
    # The root touches both -0.0 and +0.0 in z: min is -0.0, max is +0.0.
    assert np.signbit(out.node_min[0, 2]) and not np.signbit(out.node_max[0, 2])
    # By value the boxes are the build's (the builder's fmin may pick either zero).
    assert np.array_equal(out.node_min, result.node_min)
    assert np.array_equal(out.node_max, result.node_max)
    check_tree(topology.result(out.node_min, out.node_max), triangles)


@pytest.mark.parametrize("option_name", sorted(OPTIONS))
@pytest.mark.parametrize("mesh", ["soup", "sphere", "grid", "one", "two"])
def test_the_original_positions_give_exactly_the_built_boxes(mesh: str,
                                                             option_name: str) -> None:
    triangles, result = _built(mesh, OPTIONS[option_name])
    out = refit_on_device(Topology.of(result), triangles, default_device())
    assert out.node_min.tobytes() == result.node_min.tobytes()
    assert out.node_max.tobytes() == result.node_max.tobytes()


@pytest.mark.parametrize("noise", [0.0, 0.002, 0.05])
@pytest.mark.parametrize("mesh", ["soup", "sphere", "grid"])
def test_moved_vertices_give_a_valid_tree_and_its_costs(mesh: str, noise: float) -> None:
    triangles, result = _built(mesh)
    topology = Topology.of(result)
    moved = _rigid_motion(triangles, seed=11, noise=noise)
    out = refit_on_device(topology, moved, default_device())
    refit = topology.result(out.node_min, out.node_max)
    refit.stats = refit_statistics(refit, BuildOptions(), result.stats, out)
    # Conservative, exact unions, the same topology, and statistics equal to a recompute.
    check_tree(refit, moved, BuildOptions())
    host = tree_statistics(refit, BuildOptions())
    assert all(refit.stats[key] == host[key] for key in RECOMPUTED_KEYS)
    assert refit.stats["build_sah_cost"] == result.stats["sah_cost"]
    assert refit.stats["sah_cost_ratio"] == refit.stats["sah_cost"] / result.stats["sah_cost"]
    for name in ("left", "first", "count", "prim_index"):
        assert np.array_equal(getattr(refit, name), getattr(result, name))


def test_a_scrambled_mesh_reports_a_cost_ratio_that_calls_for_a_rebuild() -> None:
    triangles, result = _built("soup")
    topology = Topology.of(result)
    # Every triangle moves to where another one was: the tree's groups are now scattered.
    scrambled = triangles[np.random.default_rng(12).permutation(len(triangles))]
    out = refit_on_device(topology, scrambled, default_device())
    refit = topology.result(out.node_min, out.node_max)
    stats = refit_statistics(refit, BuildOptions(), result.stats, out)
    check_tree(refit, scrambled, BuildOptions())
    rebuilt = build(scrambled, BuildOptions())
    assert stats["sah_cost_ratio"] > 3.0
    assert stats["sah_cost"] > 3.0 * rebuilt.stats["sah_cost"]


def test_refit_refuses_another_triangle_count() -> None:
    triangles, result = _built("soup")
    topology = Topology.of(result)
    with pytest.raises(ValueError, match="5000 triangles, got 4999"):
        refit_numpy(topology, triangles[:-1])
    with pytest.raises(ValueError, match="5000 triangles, got 5001"):
        refit_on_device(topology, np.concatenate([triangles, triangles[:1]]), default_device())


@pytest.mark.corpus
def test_a_corpus_mesh_refit_matches_the_twin_and_the_build(corpus: Path) -> None:
    triangles = load_corpus_triangles(corpus / "bunny.ply")
    result = build(triangles)
    topology = Topology.of(result)
    same = refit_on_device(topology, triangles, default_device())
    assert same.node_min.tobytes() == result.node_min.tobytes()
    assert same.node_max.tobytes() == result.node_max.tobytes()
    moved = _rigid_motion(triangles, seed=2, noise=1e-4)
    out = refit_on_device(topology, moved, default_device())
    lo, hi = refit_numpy(topology, moved)
    assert out.node_min.tobytes() == lo.tobytes() and out.node_max.tobytes() == hi.tobytes()
    check_tree(topology.result(out.node_min, out.node_max), moved, BuildOptions())


# ------------------------------------------------------------------------------ the store


class _Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _topology(n: int, seed: int = 0) -> Topology:
    return Topology.of(build(random_soup(n, seed=seed)))


def test_store_ttl_restarts_on_use_and_expires_idle_trees() -> None:
    clock = _Clock()
    store = TreeStore(max_bytes=10 << 20, ttl_seconds=10.0, clock=clock)
    a = store.put(_topology(50), BuildOptions(), {"sah_cost": 1.0})
    b = store.put(_topology(60, 1), BuildOptions(), {"sah_cost": 2.0})
    assert a and b and a != b and len(store) == 2
    clock.now += 8
    assert store.get(a) is not None  # used: its TTL restarts
    clock.now += 5  # b idle for 13 s, a for 5 s
    assert store.get(b) is None and store.get(a) is not None
    assert store.evictions == {"lru": 0, "ttl": 1}
    clock.now += 10.5
    assert not store.touch(a) and len(store) == 0 and store.bytes == 0
    assert store.get("no-such-id") is None


def test_store_byte_bound_evicts_least_recently_used() -> None:
    topologies = [_topology(200, seed) for seed in range(3)]
    size = max(t.nbytes for t in topologies)
    store = TreeStore(max_bytes=int(size * 2.5), ttl_seconds=3600)
    a, b = (store.put(t, BuildOptions(), {"sah_cost": 1.0}) for t in topologies[:2])
    assert store.get(a) is not None  # b is now the least recently used
    c = store.put(topologies[2], BuildOptions(), {"sah_cost": 1.0})
    assert store.get(b) is None and store.get(a) is not None and store.get(c) is not None
    assert store.evictions["lru"] == 1 and store.bytes <= store.max_bytes
    assert TreeStore(0, 60).put(topologies[0], BuildOptions(), {}) is None  # disabled
    assert TreeStore(100, 60).put(topologies[0], BuildOptions(), {}) is None  # too large


# ------------------------------------------------------------------------------ the service


@pytest.fixture(scope="module")
def server() -> Iterator[Server]:
    with running_server() as srv:
        yield srv


def _refit_raw(url: str, tree_id: str, body: bytes, **params: str) -> httpx.Response:
    return httpx.post(f"{url}/v1/bvh/{tree_id}/refit", content=body, params=params,
                      headers={"Content-Type": RAW}, timeout=120)


def test_refit_through_the_client(server: Server) -> None:
    triangles = random_soup(8000, seed=21)
    before = _metrics(server.url)
    with Client(server.url, timeout=120.0) as client:
        built = client.build(triangles, max_leaf_size=4)
        assert built.tree_id
        same = client.refit(built.tree_id, triangles)
        moved = _rigid_motion(triangles, seed=22, noise=0.02)
        refit = client.refit(built, moved)  # a BVH stands for its id
    # The original positions: exactly the build's tree and cost.
    assert_same_arrays(same, built)
    assert same.tree_id == built.tree_id
    assert same.stats["sah_cost"] == built.stats["sah_cost"] == same.stats["build_sah_cost"]
    assert same.stats["sah_cost_ratio"] == 1.0 and same.stats["refit"] is True
    # Moved: a valid tree over the new positions, with its statistics and the build's cost.
    check_tree(refit, moved)
    assert refit.stats["build_sah_cost"] == built.stats["sah_cost"]
    assert refit.stats["sah_cost_ratio"] == pytest.approx(
        refit.stats["sah_cost"] / built.stats["sah_cost"], rel=1e-15)
    assert refit.stats["refit_seconds"] > 0 and refit.stats["tree_id"] == built.tree_id
    for name in ("left", "right", "first", "count", "prim_index"):
        assert np.array_equal(getattr(refit, name), getattr(built, name))
    assert _metrics(server.url)[("clbvh_refits_total", ())] - before.get(
        ("clbvh_refits_total", ()), 0) == 2


def test_refit_through_the_async_client(server: Server) -> None:
    triangles = sphere_triangles(3)
    moved = _rigid_motion(triangles, seed=23, noise=0.001)

    async def run() -> tuple:
        async with AsyncClient(server.url, timeout=120.0) as client:
            built = await client.build(triangles)
            return built, await client.refit(built.tree_id, moved)

    built, refit = asyncio.run(run())
    check_tree(refit, moved)
    assert refit.tree_id == built.tree_id
    assert refit.stats["build_sah_cost"] == built.stats["sah_cost"]


def test_stats_only_refit(server: Server) -> None:
    triangles = random_soup(3000, seed=24)
    with Client(server.url, timeout=120.0) as client:
        built = client.build(triangles)
    moved = _rigid_motion(triangles, seed=25)
    response = _refit_raw(server.url, built.tree_id, moved.tobytes(), stats_only="true")
    assert response.status_code == 200
    assert response.headers["content-type"] == "application/json"
    stats = response.json()
    assert stats["build_sah_cost"] == built.stats["sah_cost"]
    assert stats["triangles"] == 3000 and stats["refit_launches"] >= 2
    assert float(response.headers["X-Clbvh-Server-Seconds"]) > 0
    assert response.headers["X-Clbvh-Tree-Id"] == built.tree_id


def test_a_wrong_triangle_count_is_a_400_naming_both_counts(server: Server) -> None:
    triangles = random_soup(1000, seed=26)
    with Client(server.url, timeout=120.0) as client:
        built = client.build(triangles)
        with pytest.raises(MeshRejected, match="1000 triangles") as caught:
            client.refit(built.tree_id, triangles[:-1])
    assert caught.value.kind == "topology_mismatch"
    assert caught.value.details["expected_triangles"] == 1000
    assert caught.value.details["triangles"] == 999
    for body, got in ((np.concatenate([triangles, triangles]).tobytes(), "2000 triangles"),
                      (triangles.tobytes()[:-4], "35996 bytes, not a whole number")):
        response = _refit_raw(server.url, built.tree_id, body)
        assert response.status_code == 400, response.text
        assert response.json()["error"] == "topology_mismatch"
        assert "1000 triangles" in response.json()["message"] and got in response.json()[
            "message"]
    # Invalid coordinates are refused like a build's.
    bad = triangles.copy()
    bad[7, 2, 1] = np.inf
    response = _refit_raw(server.url, built.tree_id, bad.tobytes())
    assert response.status_code == 400 and response.json()["error"] == "non_finite_coordinates"
    # Not raw triangles, an unknown parameter.
    response = httpx.post(f"{server.url}/v1/bvh/{built.tree_id}/refit",
                          content=triangles.tobytes(), headers={"Content-Type": "model/ply"})
    assert response.status_code == 400 and response.json()["error"] == "unsupported_format"
    response = _refit_raw(server.url, built.tree_id, triangles.tobytes(), bins="8")
    assert response.status_code == 422 and response.json()["option"] == "bins"
    # After all that, the tree still refits.
    assert _refit_raw(server.url, built.tree_id, triangles.tobytes()).status_code == 200


def test_an_unknown_id_is_a_json_404(server: Server) -> None:
    body = random_soup(10).tobytes()
    response = _refit_raw(server.url, "0123456789abcdef0123456789abcdef", body)
    assert response.status_code == 404
    assert response.headers["content-type"] == "application/json"
    assert response.json()["error"] == "tree_not_found"
    assert response.json()["tree_id"] == "0123456789abcdef0123456789abcdef"
    with Client(server.url) as client, pytest.raises(TreeNotFound) as caught:
        client.refit("no-such-tree", random_soup(10))
    assert caught.value.status == 404


def test_an_expired_tree_is_a_404() -> None:
    triangles = random_soup(500, seed=27)
    with running_server(tree_ttl_seconds="1.5") as srv, Client(srv.url, timeout=60) as client:
        built = client.build(triangles)
        assert client.refit(built.tree_id, triangles).tree_id == built.tree_id
        time.sleep(2.0)
        with pytest.raises(TreeNotFound):
            client.refit(built.tree_id, triangles)
        assert _metrics(srv.url)[("clbvh_tree_evictions_total", (("reason", "ttl"),))] == 1
        # A cached answer of an expired tree comes back with its tree kept again.
        again = client.build(triangles)
        assert again.tree_id and again.tree_id != built.tree_id
        check_tree(client.refit(again, triangles * 2), triangles * 2)


def test_a_cached_answer_whose_tree_was_evicted_gets_a_new_tree() -> None:
    a, b = random_soup(3000, seed=28), random_soup(3000, seed=29)
    room = int(1.5 * Topology.of(build(a)).nbytes)  # one tree at a time
    with running_server(tree_store_bytes=str(room)) as srv, \
            Client(srv.url, timeout=60) as client:
        first = client.build(a)
        client.build(b)  # evicts a's tree, a's answer stays cached
        with pytest.raises(TreeNotFound):
            client.refit(first.tree_id, a)
        hit = httpx.post(f"{srv.url}/v1/bvh", content=a.tobytes(),
                         headers={"Content-Type": RAW}, timeout=60)
        assert hit.headers["X-Clbvh-Cache"] == "hit" and hit.content == first.to_bytes()
        tree_id = hit.headers["X-Clbvh-Tree-Id"]
        assert tree_id != first.tree_id
        moved = _rigid_motion(a, seed=30, noise=0.01)
        refit = client.refit(tree_id, moved)
        check_tree(refit, moved)
        assert refit.stats["build_sah_cost"] == first.stats["sah_cost"]
        assert _metrics(srv.url)[("clbvh_tree_evictions_total", (("reason", "lru"),))] >= 1


def test_a_build_that_dropped_triangles_names_and_refits_the_source_ones(
        server: Server) -> None:
    triangles = random_soup(400, seed=31)
    triangles[[5, 50], 0, 0] = np.nan
    kept = np.delete(np.arange(400), [5, 50])
    with Client(server.url, timeout=60) as client:
        built = client.build(triangles, drop_invalid=True)
        # prim_index names the caller's own triangles: T = 400 > M = 398.
        assert built.triangle_count == 400 and built.prim_index.shape[0] == 398
        assert np.array_equal(np.sort(built.prim_index), kept)
        with pytest.raises(MeshRejected, match="400 triangles"):
            client.refit(built, triangles[kept])
        # The next frame: the dropped triangles are still NaN, and are not read.
        moved = triangles + np.float32(0.5)
        refit = client.refit(built, moved)
        check_tree(renamed_to_kept(refit, kept), moved[kept])
        # Rays at kept triangles' centroids hit triangles named by source index.
        targets = moved[kept[::20]].mean(axis=1)
        origins = targets - np.float32(100.0) * np.array([0, 0, 1], np.float32)
        hits = refit.intersect(origins, np.tile(np.float32([0, 0, 1]), (len(targets), 1)),
                               moved)
        assert np.all(hits["prim"] >= 0) and np.all(np.isin(hits["prim"], kept))
        # A triangle the tree refers to must be valid, and the error names it.
        broken = moved.copy()
        broken[7, 1, 2] = np.inf
        with pytest.raises(MeshRejected) as info:
            client.refit(built, broken)
        assert info.value.details["triangles"] == [7]


def test_a_disabled_store_gives_no_tree_ids() -> None:
    triangles = random_soup(300, seed=32)
    with running_server(tree_store_bytes="0") as srv, Client(srv.url, timeout=60) as client:
        built = client.build(triangles)
        assert built.tree_id is None
        raw = httpx.post(f"{srv.url}/v1/bvh", content=triangles.tobytes(),
                         headers={"Content-Type": RAW}, timeout=60)
        assert raw.status_code == 200 and "X-Clbvh-Tree-Id" not in raw.headers
        with pytest.raises(ValueError, match="tree id"):
            client.refit(built, triangles)
        assert _refit_raw(srv.url, "anything", triangles.tobytes()).status_code == 404
