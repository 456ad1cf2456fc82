"""The numpy closest-hit traversal (``clbvh.client.intersect``) against float64 brute force.

The module also holds the helpers the device tests (``test_raycast.py``) load by path: a
small median-split BVH builder in the engine's node layout, test meshes and ray sets.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from clbvh.client.intersect import (
    brute_force_closest_hit,
    closest_hit,
    frame_scale,
    prepare_rays,
    relative_vertices,
    watertight,
    zero_area,
)
from hypothesis import given, settings
from hypothesis import strategies as st

REPO = Path(__file__).resolve().parents[1]


def meshes_dir() -> Path:
    """The corpus folder: ``$CLBVH_MESHES``, else ``<repo>/../shared/meshes``."""
    value = os.environ.get("CLBVH_MESHES")
    path = Path(value) if value else REPO.parent / "shared" / "meshes"
    return path if path.is_absolute() else (REPO / path).resolve()


# --------------------------------------------------------------------------- test BVH builder


def median_bvh(triangles: np.ndarray, max_leaf: int = 4) -> dict[str, np.ndarray]:
    """A median-split BVH in the layout of ``clbvh.service.engine.result`` (for tests only).

    Level by level: every node with more than ``max_leaf`` triangles is split at the
    median centroid along its widest centroid axis; children are numbered breadth-first and
    adjacent (``right == left + 1``), root 0, leaves ``left = right = -1``, ``count >= 1``,
    interior ``count = 0`` with ``first`` the first slot of the subtree. Boxes are the exact
    float32 unions of the triangle boxes.
    """
    tris = np.asarray(triangles, dtype=np.float32).reshape(-1, 3, 3)
    n = tris.shape[0]
    tri_lo, tri_hi = tris.min(axis=1), tris.max(axis=1)
    centroid = (tri_lo.astype(np.float64) + tri_hi) * 0.5
    order = np.arange(n)

    starts, ends, lefts = [0], [n], []
    level = np.array([0])  # node ids of the current level (consecutive, breadth-first)
    depth = 0
    while level.size:
        s = np.array([starts[i] for i in level])
        e = np.array([ends[i] for i in level])
        split = (e - s > max_leaf) & (depth < 64)
        # Sort each splitting node's range by centroid along its widest centroid axis.
        members = np.concatenate([np.arange(a, b) for a, b in zip(s[split], e[split],
                                                                   strict=True)] or
                                 [np.empty(0, dtype=np.int64)])
        seg = np.repeat(np.arange(split.sum()), (e - s)[split])
        if members.size:
            c = centroid[order[members]]
            seg_start = np.cumsum((e - s)[split]) - (e - s)[split]
            c_lo = np.minimum.reduceat(c, seg_start, axis=0)
            c_hi = np.maximum.reduceat(c, seg_start, axis=0)
            axis = np.argmax(c_hi - c_lo, axis=1)
            key = c[np.arange(members.size), axis[seg]]
            sorted_members = members[np.lexsort((key, seg))]
            order[members] = order[sorted_members]
        next_ids = []
        next_id = len(starts)
        for node, a, b, do_split in zip(level, s, e, split, strict=True):
            if not do_split:
                lefts.append((node, -1))
                continue
            mid = a + (b - a) // 2
            lefts.append((node, next_id))
            starts += [a, mid]
            ends += [mid, b]
            next_ids += [next_id, next_id + 1]
            next_id += 2
        level = np.array(next_ids, dtype=np.int64)
        depth += 1

    n_nodes = len(starts)
    left = np.full(n_nodes, -1, dtype=np.int32)
    for node, child in lefts:
        left[node] = child
    start = np.array(starts)
    end = np.array(ends)
    leaf = left < 0
    # Boxes: reduce the triangle boxes over each node's slot range.
    lo_sorted = np.vstack([tri_lo[order], np.zeros((1, 3), np.float32)])
    hi_sorted = np.vstack([tri_hi[order], np.zeros((1, 3), np.float32)])
    bounds = np.stack([start, end], axis=1).ravel()
    node_min = np.minimum.reduceat(lo_sorted, bounds, axis=0)[::2]
    node_max = np.maximum.reduceat(hi_sorted, bounds, axis=0)[::2]
    return {
        "node_min": node_min.astype(np.float32),
        "node_max": node_max.astype(np.float32),
        "left": left,
        "right": np.where(leaf, -1, left + 1).astype(np.int32),
        "first": start.astype(np.int32),
        "count": np.where(leaf, end - start, 0).astype(np.int32),
        "prim_index": order.astype(np.int32),
    }


def check_layout(bvh: dict[str, np.ndarray], n_triangles: int) -> None:
    """The invariants of the node layout that the traversals rely on."""
    left, right, count, first = bvh["left"], bvh["right"], bvh["count"], bvh["first"]
    leaf = left < 0
    assert (right[leaf] == -1).all() and (count[leaf] >= 1).all()
    assert (right[~leaf] == left[~leaf] + 1).all() and (count[~leaf] == 0).all()
    assert (left[~leaf] > np.flatnonzero(~leaf)).all()  # breadth-first: children later
    assert np.array_equal(np.sort(bvh["prim_index"]), np.arange(n_triangles))
    slots = np.concatenate([np.arange(f, f + c) for f, c in zip(first[leaf], count[leaf],
                                                                 strict=True)])
    assert np.array_equal(np.sort(slots), np.arange(n_triangles))


def twin(bvh: dict[str, np.ndarray], triangles: np.ndarray, origins: np.ndarray,
         directions: np.ndarray, **kw: object) -> dict[str, np.ndarray]:
    return closest_hit(bvh["node_min"], bvh["node_max"], bvh["left"], bvh["right"],
                       bvh["first"], bvh["count"], bvh["prim_index"], triangles, origins,
                       directions, **kw)


# --------------------------------------------------------------------------- meshes and rays


def icosphere(subdivisions: int = 3) -> np.ndarray:
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    return mesh.vertices[mesh.faces].astype(np.float32)


def soup(n: int = 600, seed: int = 1) -> np.ndarray:
    """Random triangles of sizes spanning three orders of magnitude in a unit cube."""
    rng = np.random.default_rng(seed)
    centre = rng.uniform(-1, 1, (n, 1, 3))
    size = 10.0 ** rng.uniform(-3, 0, (n, 1, 1))
    return (centre + size * rng.normal(size=(n, 3, 3))).astype(np.float32)


def grid(cells: int = 16, z: float = 0.0) -> np.ndarray:
    """A flat axis-aligned square of 2*cells^2 triangles in the plane ``z``."""
    xs = np.linspace(-1.0, 1.0, cells + 1, dtype=np.float32)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    p = np.stack([gx, gy, np.full_like(gx, z)], axis=-1)
    a, b, c, d = p[:-1, :-1], p[1:, :-1], p[1:, 1:], p[:-1, 1:]
    first = np.stack([a, b, c], axis=-2).reshape(-1, 3, 3)
    second = np.stack([a, c, d], axis=-2).reshape(-1, 3, 3)
    return np.concatenate([first, second]).astype(np.float32)


def single_triangle() -> np.ndarray:
    return np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]], dtype=np.float32)


AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                dtype=np.float64)


def ray_set(triangles: np.ndarray, n: int = 400, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Rays of every kind a scene sees, as float32-representable float64 arrays.

    * from a sphere around the box towards random points inside it (all directions);
    * axis-aligned rays (direction components exactly 0), also through vertex coordinates;
    * rays starting inside the box, in random and in axis directions.
    """
    rng = np.random.default_rng(seed)
    verts = triangles.reshape(-1, 3).astype(np.float64)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    centre, radius = (lo + hi) / 2, max(np.linalg.norm(hi - lo), 1e-3)
    extent = np.maximum(hi - lo, 1e-3)

    def unit(k: int) -> np.ndarray:
        v = rng.normal(size=(k, 3))
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    o1 = centre + 1.5 * radius * unit(n)
    d1 = lo + rng.uniform(size=(n, 3)) * extent - o1
    # Axis rays: start outside on one axis, other coordinates at random or vertex positions.
    k = n // 2
    axis = AXES[rng.integers(0, 6, k)]
    base = np.where(rng.uniform(size=(k, 1)) < 0.5, verts[rng.integers(0, len(verts), k)],
                    lo + rng.uniform(size=(k, 3)) * extent)
    o2 = np.where(axis != 0, centre - axis * 2 * radius, base)
    d2 = axis * rng.uniform(0.5, 2.0, (k, 1))
    # Inside the box.
    o3 = lo + rng.uniform(size=(n, 3)) * extent
    d3 = np.concatenate([unit(n - k), AXES[rng.integers(0, 6, k)]])
    o = np.concatenate([o1, o2, o3]).astype(np.float32).astype(np.float64)
    d = np.concatenate([d1, d2, d3]).astype(np.float32).astype(np.float64)
    return o, d


def grazing_rays(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For a closed, star-shaped mesh around the origin: rays aimed from outside straight at
    each vertex and at each edge midpoint (they cross the surface exactly on an edge or a
    vertex, so they must hit)."""
    verts = np.unique(triangles.reshape(-1, 3).astype(np.float64), axis=0)
    e = triangles.astype(np.float64)
    mids = np.concatenate([(e[:, 0] + e[:, 1]) / 2, (e[:, 1] + e[:, 2]) / 2,
                           (e[:, 2] + e[:, 0]) / 2])
    targets = np.concatenate([verts, mids])
    return 3.0 * targets, -2.0 * targets


def tangent_rays(triangles: np.ndarray, n: int = 200, seed: int = 3
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Rays through a vertex of a convex mesh within its tangent plane: they touch the
    surface only at that vertex (genuine grazing: hit or miss is a matter of rounding)."""
    rng = np.random.default_rng(seed)
    verts = np.unique(triangles.reshape(-1, 3).astype(np.float64), axis=0)
    v = verts[rng.integers(0, len(verts), n)]
    normal = v / np.linalg.norm(v, axis=1, keepdims=True)
    tangent = np.cross(normal, rng.normal(size=(n, 3)))
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return v - 2.0 * tangent, tangent


def zero_area_scene(n: int = 150, seed: int = 3) -> np.ndarray:
    """Triangles without area, of every kind: segments on the x axis (the stress suite's
    collinear line), exactly collinear lattice triangles in general directions
    (a, a + e, a - 2e), coincident vertex pairs and single points."""
    rng = np.random.default_rng(seed)
    line = np.zeros((n, 3, 3))
    line[:, :, 0] = np.sort(rng.uniform(-10, 10, (n, 3)), axis=1)
    a = rng.integers(-50, 50, (n, 3)).astype(np.float64)
    e = rng.integers(-6, 7, (n, 3)).astype(np.float64)
    lattice = np.stack([a, a + e, a - 2 * e], axis=1) / 4
    pair = rng.uniform(-10, 10, (n, 3, 3))
    pair[:, 2] = pair[:, 0]
    point = np.repeat(rng.uniform(-10, 10, (n // 4, 1, 3)), 3, axis=1)
    return np.concatenate([line, lattice, pair, point]).astype(np.float32)


def centroid_rays(triangles: np.ndarray, n: int, seed: int = 0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """float32-representable rays aimed from random directions at random triangles'
    centroids: on a zero-area triangle they cross its supporting line (up to rounding),
    where the sign test alone sees noise."""
    rng = np.random.default_rng(seed)
    target = triangles[rng.integers(0, len(triangles), n)].astype(np.float64).mean(axis=1)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = (target - u * rng.uniform(1, 30, (n, 1))).astype(np.float32).astype(np.float64)
    d = (target - o).astype(np.float32).astype(np.float64)
    return o, d


def with_zero_area_third(triangles: np.ndarray, seed: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """A copy of a mesh with a third of its triangles made exactly zero-area (a repeated
    vertex, or all three at one point); returns (triangles, mask of the degenerate ones)."""
    rng = np.random.default_rng(seed)
    tri = np.array(triangles, dtype=np.float32)
    chosen = rng.permutation(len(tri))[: len(tri) // 3]
    tri[chosen[::2], 1] = tri[chosen[::2], 0]
    tri[chosen[1::2], 1:] = tri[chosen[1::2], :1]
    flat = np.zeros(len(tri), dtype=bool)
    flat[chosen] = True
    return tri, flat


# --------------------------------------------------------------------------- comparisons


def hits_within(triangles: np.ndarray, origins: np.ndarray, directions: np.ndarray,
                t_limit: np.ndarray) -> np.ndarray:
    """Per ray, how many triangles the float64 watertight test hits with 0 < t <= t_limit."""
    rays = prepare_rays(origins, directions)
    tris = np.asarray(triangles, dtype=np.float64)
    counts = np.zeros(len(origins), dtype=np.int64)
    step = max(1, (1 << 18) // max(1, len(origins)))
    for s in range(0, len(tris), step):
        rel = relative_vertices(tris[None, s:s + step], rays["o"][:, None, None],
                                 rays["perm"][:, None, None])
        t = watertight(rel, rays["sx"][:, None], rays["sy"][:, None], rays["sz"][:, None],
                        tris[None, s:s + step])
        counts += ((t > 0) & (t <= t_limit[:, None])).sum(axis=1)
    return np.where(rays["valid"], counts, 0)


def unique_nearest(triangles: np.ndarray, origins: np.ndarray, directions: np.ndarray,
                   t: np.ndarray, rtol: float = 1e-7) -> np.ndarray:
    """Rays that hit and whose nearest hit is unique: one triangle within ``rtol`` of ``t``."""
    limit = np.where(np.isfinite(t), t * (1 + rtol), -1.0)
    return np.isfinite(t) & (hits_within(triangles, origins, directions, limit) == 1)


def ray_edge_distance(triangles: np.ndarray, prim: np.ndarray, origins: np.ndarray,
                      directions: np.ndarray) -> np.ndarray:
    """Distance from each ray's line to the nearest edge (segment) of triangle ``prim``.

    A small value relative to the scene means the ray grazes that triangle's boundary, so
    whether it hits is decided by rounding (float32 vs float64, Embree vs us).
    """
    tri = np.asarray(triangles, dtype=np.float64)[prim]
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    best = np.full(len(prim), np.inf)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        a, e = tri[:, i], tri[:, j] - tri[:, i]
        w0 = o - a
        dd, de, ee = (d * d).sum(1), (d * e).sum(1), (e * e).sum(1)
        dw, ew = (d * w0).sum(1), (e * w0).sum(1)
        denom = dd * ee - de * de
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(denom > 1e-300, (dd * ew - de * dw) / denom, 0.0)
        u = np.clip(u, 0.0, 1.0)
        s = (u * de - dw) / dd
        gap = o + s[:, None] * d - (a + u[:, None] * e)
        best = np.minimum(best, np.linalg.norm(gap, axis=1))
    return best


def grazing(triangles: np.ndarray, prim: np.ndarray, origins: np.ndarray,
            directions: np.ndarray, rtol: float) -> np.ndarray:
    """Rays passing within ``rtol`` x (scene diameter + |origin|) of an edge of ``prim``."""
    verts = np.asarray(triangles, dtype=np.float64).reshape(-1, 3)
    scale = np.linalg.norm(verts.max(0) - verts.min(0)) + np.linalg.norm(origins, axis=1)
    return ray_edge_distance(triangles, prim, origins, directions) <= rtol * scale


def t_close(t: np.ndarray, t_ref: np.ndarray, directions: np.ndarray, diameter: float,
            rtol: float) -> np.ndarray:
    """|t - t_ref| <= rtol * max(t_ref, diameter / |d|): relative, except for hits much
    nearer the origin than the scene size, where float32 t carries an absolute error of
    the order of the coordinates (the distance then is compared in scene units)."""
    scale = np.maximum(t_ref, diameter / np.linalg.norm(directions, axis=1))
    with np.errstate(invalid="ignore"):  # inf - inf where either misses: not close
        return np.abs(t - t_ref) <= rtol * scale


def diameter_of(triangles: np.ndarray) -> float:
    verts = np.asarray(triangles, dtype=np.float64).reshape(-1, 3)
    return float(np.linalg.norm(verts.max(0) - verts.min(0)))


# =========================================================================== tests

MESHES = {
    "icosphere": icosphere,
    "soup": soup,
    "grid": grid,
    "single_triangle": single_triangle,
}


@pytest.fixture(scope="module", params=sorted(MESHES))
def scene(request: pytest.FixtureRequest) -> tuple[str, np.ndarray, dict[str, np.ndarray]]:
    tris = MESHES[request.param]()
    return request.param, tris, median_bvh(tris)


def test_test_builder_layout(scene: tuple[str, np.ndarray, dict[str, np.ndarray]]) -> None:
    _, tris, bvh = scene
    check_layout(bvh, len(tris))
    # Every node's box contains the boxes of the triangles in its slot range.
    for node in range(len(bvh["left"])):
        size = bvh["count"][node] if bvh["left"][node] < 0 else None
        if size is None:
            continue
        slots = bvh["prim_index"][bvh["first"][node]:bvh["first"][node] + size]
        assert (tris[slots].min(axis=(0, 1)) >= bvh["node_min"][node]).all()
        assert (tris[slots].max(axis=(0, 1)) <= bvh["node_max"][node]).all()


def test_twin_matches_brute_force(scene: tuple[str, np.ndarray, dict[str, np.ndarray]]
                                  ) -> None:
    """All ray kinds of ``ray_set``: same hit/miss, t to 1e-9, same triangle where unique."""
    _, tris, bvh = scene
    o, d = ray_set(tris, n=300)
    got = twin(bvh, tris, o, d)
    ref = brute_force_closest_hit(tris, o, d)
    hit = np.isfinite(ref["t"])
    assert hit.any() and (~hit).any()
    np.testing.assert_array_equal(np.isfinite(got["t"]), hit)
    np.testing.assert_array_equal(got["prim"] >= 0, hit)
    np.testing.assert_allclose(got["t"][hit], ref["t"][hit], rtol=1e-9, atol=0)
    unique = unique_nearest(tris, o, d, ref["t"])
    assert unique.sum() > 0.5 * hit.sum()
    np.testing.assert_array_equal(got["prim"][unique], ref["prim"][unique])
    # The traversal did real culling: far fewer triangle tests than brute force.
    if len(tris) > 100:
        assert got["tri_tests"].mean() < 0.1 * len(tris)


def test_rays_through_vertices_and_edges_of_a_closed_mesh_hit() -> None:
    """Watertightness: a ray crossing a closed surface exactly at an edge or a vertex
    belongs to no triangle's interior, yet must hit one of the triangles around it."""
    tris = icosphere()
    bvh = median_bvh(tris)
    o, d = grazing_rays(tris)
    ref = brute_force_closest_hit(tris, o, d)
    got = twin(bvh, tris, o, d)
    assert np.isfinite(ref["t"]).all()
    assert np.isfinite(got["t"]).all()
    np.testing.assert_allclose(got["t"], ref["t"], rtol=1e-9)
    # They cross the surface at the target, i.e. at t = 1 (origin 3x, direction -2x).
    np.testing.assert_allclose(got["t"], 1.0, rtol=1e-9)


def test_axis_rays_through_grid_vertices_and_in_plane() -> None:
    """A flat grid (a zero-thickness box): axis-aligned rays through every vertex and edge
    midpoint hit it (zero direction components, origins on slab planes); rays lying in the
    plane of the grid hit nothing (det = 0)."""
    tris = grid(cells=8)
    bvh = median_bvh(tris, max_leaf=2)
    pts = np.unique(np.concatenate([tris.reshape(-1, 3),
                                    (tris[:, 0] + tris[:, 1]) / 2]).astype(np.float64), axis=0)
    for sign in (1.0, -1.0):
        o = pts + np.array([0.0, 0.0, 2.0 * sign])
        d = np.tile([0.0, 0.0, -sign], (len(pts), 1))
        got = twin(bvh, tris, o, d)
        assert np.isfinite(got["t"]).all()
        np.testing.assert_array_equal(got["t"], 2.0)
    # In the plane z = 0, along x and along a diagonal: parallel to every triangle.
    o = np.array([[-2.0, 0.1, 0.0], [-2.0, -2.0, 0.0], [0.3, -2.0, 0.0]])
    d = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, -0.0]])
    got = twin(bvh, tris, o, d)
    assert not np.isfinite(got["t"]).any()
    assert (got["node_visits"] > 1).all()  # the flat boxes were entered, not culled


def test_zero_direction_component_on_a_slab_plane() -> None:
    """Origin exactly on the box's x = 0 plane with d_x = +0 and -0: the naive slab test
    computes 0 * inf = NaN there; the ray runs along the triangle's edge x = 0 and hits."""
    tris = single_triangle()
    bvh = median_bvh(tris)
    o = np.array([[0.0, 0.5, -1.0], [0.0, 0.5, 1.0], [-0.0, 0.25, -3.0]])
    d = np.array([[0.0, 0.0, 1.0], [-0.0, 0.0, -1.0], [-0.0, -0.0, 0.5]])
    got = twin(bvh, tris, o, d)
    np.testing.assert_array_equal(got["t"], [1.0, 1.0, 6.0])
    np.testing.assert_array_equal(got["prim"], 0)
    # Just outside the slab: a miss decided by the exact comparison, no triangle test.
    got = twin(bvh, tris, np.array([[-1e-30, 0.5, -1.0]]), np.array([[0.0, 0.0, 1.0]]))
    assert got["prim"][0] == -1 and got["tri_tests"][0] == 0


def test_tangent_rays_agree_with_brute_force() -> None:
    """Rays touching a convex mesh at one vertex only (genuinely degenerate): the twin's
    answer is the brute force's, because the BVH never culls what the brute force hits."""
    tris = icosphere()
    bvh = median_bvh(tris)
    o, d = tangent_rays(tris)
    got = twin(bvh, tris, o, d)
    ref = brute_force_closest_hit(tris, o, d)
    np.testing.assert_array_equal(np.isfinite(got["t"]), np.isfinite(ref["t"]))
    hit = np.isfinite(ref["t"])
    np.testing.assert_allclose(got["t"][hit], ref["t"][hit], rtol=1e-9)


def test_t_max_limits_the_segment() -> None:
    """Per-ray and scalar t_max: a hit counts only for t < t_max."""
    tris = icosphere()
    bvh = median_bvh(tris)
    o, d = ray_set(tris, n=200)
    ref = brute_force_closest_hit(tris, o, d)
    hit = np.isfinite(ref["t"])
    # Just beyond the nearest hit: the same hits. Just before it: nothing at all.
    got = twin(bvh, tris, o, d, t_max=np.where(hit, ref["t"] * 1.001, np.inf))
    np.testing.assert_array_equal(got["t"], ref["t"])
    got = twin(bvh, tris, o, d, t_max=np.where(hit, ref["t"] * 0.999, np.inf))
    assert not np.isfinite(got["t"]).any() and (got["prim"] == -1).all()
    # A scalar t_max: nothing at or beyond it, everything nearer kept.
    got = twin(bvh, tris, o, d, t_max=2.0)
    np.testing.assert_array_equal(np.isfinite(got["t"]), ref["t"] < 2.0)
    np.testing.assert_array_equal(got["t"][ref["t"] < 2.0], ref["t"][ref["t"] < 2.0])
    np.testing.assert_array_equal(
        got["t"], brute_force_closest_hit(tris, o, d, t_max=2.0)["t"])


def test_invalid_rays_miss_without_visits() -> None:
    tris = icosphere()
    bvh = median_bvh(tris)
    o = np.array([[0.0, 0.0, -5.0], [np.nan, 0.0, -5.0], [0.0, 0.0, -5.0], [0, 0, -5.0]])
    d = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [0, np.inf, 1.0]])
    got = twin(bvh, tris, o, d)
    assert np.isfinite(got["t"][0]) and got["node_visits"][0] >= 1
    np.testing.assert_array_equal(got["prim"][1:], -1)
    np.testing.assert_array_equal(got["node_visits"][1:], 0)
    np.testing.assert_array_equal(got["tri_tests"][1:], 0)
    empty = twin(bvh, tris, np.empty((0, 3)), np.empty((0, 3)))
    assert empty["t"].shape == (0,) and empty["prim"].dtype == np.int32


def test_counters_follow_the_traversal() -> None:
    """Root box + two boxes per interior node reached: visits are odd; tests are sums of
    leaf sizes; a one-leaf tree tests its whole leaf whenever the root box is hit."""
    tris = soup(200)
    bvh = median_bvh(tris)
    o, d = ray_set(tris, n=200)
    got = twin(bvh, tris, o, d)
    assert ((got["node_visits"] % 2) == 1).all()
    assert (got["node_visits"] <= len(bvh["left"])).all()
    leaf_sizes = set(bvh["count"][bvh["left"] < 0].tolist())
    assert (got["tri_tests"][got["node_visits"] == 1] == 0).all() or 1 in leaf_sizes
    one_leaf = median_bvh(tris, max_leaf=len(tris))
    assert len(one_leaf["left"]) == 1
    flat = twin(one_leaf, tris, o, d)
    np.testing.assert_array_equal(flat["node_visits"], 1)
    assert set(np.unique(flat["tri_tests"])) <= {0, len(tris)}
    np.testing.assert_array_equal(flat["t"], brute_force_closest_hit(tris, o, d)["t"])


def test_deep_trees_grow_the_twin_stack() -> None:
    """A 100-level caterpillar (the far child is a leaf at every level) needs 100 stack
    entries; the twin grows its stacks and still finds the nearest of all the leaves."""
    depth = 100
    tris = np.stack([single_triangle()[0] + [0, 0, z] for z in range(depth + 1)])
    bvh = caterpillar(tris)
    got = twin(bvh, tris, np.array([[0.2, 0.2, -1.0]]), np.array([[0.0, 0.0, 1.0]]))
    assert got["prim"][0] == 0 and got["t"][0] == 1.0


def caterpillar(tris: np.ndarray) -> dict[str, np.ndarray]:
    """Node 2k is interior with children 2k+1 (interior, near) and 2k+2 (leaf of triangle
    k, far); all boxes are the whole scene, so every level pushes one entry."""
    depth = len(tris) - 1
    n = 2 * depth + 1
    lo, hi = tris.min(axis=(0, 1)), tris.max(axis=(0, 1))
    left = np.full(n, -1, np.int32)
    first = np.zeros(n, np.int32)
    count = np.zeros(n, np.int32)
    interior = [0] + [2 * k + 1 for k in range(depth - 1)]
    for level, node in enumerate(interior):
        left[node] = 2 * level + 1
        first[node] = level
        leaf = 2 * level + 2
        first[leaf], count[leaf] = level, 1
    last = 2 * depth - 1  # the deepest interior's near child is the last leaf
    first[last], count[last] = depth, 1
    return {"node_min": np.tile(lo, (n, 1)), "node_max": np.tile(hi, (n, 1)), "left": left,
            "right": np.where(left >= 0, left + 1, -1).astype(np.int32), "first": first,
            "count": count, "prim_index": np.arange(depth + 1, dtype=np.int32)}


def test_ten_thousand_rays_on_a_large_mesh_take_seconds() -> None:
    import time

    tris = soup(100_000, seed=7)
    bvh = median_bvh(tris)
    o, d = ray_set(tris, n=4000, seed=5)
    assert len(o) == 10_000
    start = time.perf_counter()
    got = twin(bvh, tris, o, d)
    elapsed = time.perf_counter() - start
    assert np.isfinite(got["t"]).mean() > 0.3
    assert elapsed < 30.0, f"10k rays took {elapsed:.1f} s"


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 60), leaf=st.integers(1, 5))
def test_twin_matches_brute_force_on_random_scenes(seed: int, n: int, leaf: int) -> None:
    tris = soup(n, seed=seed)
    bvh = median_bvh(tris, max_leaf=leaf)
    o, d = ray_set(tris, n=40, seed=seed)
    got = twin(bvh, tris, o, d)
    ref = brute_force_closest_hit(tris, o, d)
    np.testing.assert_array_equal(np.isfinite(got["t"]), np.isfinite(ref["t"]))
    hit = np.isfinite(ref["t"])
    np.testing.assert_allclose(got["t"][hit], ref["t"][hit], rtol=1e-9)


def test_float32_mode_is_float32_and_close_to_float64() -> None:
    """``dtype=np.float32`` (the kernel's arithmetic, for device comparisons) really rounds
    to float32, stays within float32 error of the float64 result, and only float32/64 are
    accepted."""
    tris = soup(400)
    bvh = median_bvh(tris)
    o, d = ray_set(tris, n=200)
    f64 = twin(bvh, tris, o, d)
    f32 = twin(bvh, tris, o, d, dtype=np.float32)
    both = np.isfinite(f64["t"]) & np.isfinite(f32["t"])
    assert both.sum() > 100
    np.testing.assert_array_equal(f32["t"][both].astype(np.float32), f32["t"][both])
    assert (f32["t"][both] != f64["t"][both]).mean() > 0.5  # not secretly float64
    assert t_close(f32["t"][both], f64["t"][both], d[both], diameter_of(tris), 1e-5).all()
    with pytest.raises(ValueError, match="dtype"):
        twin(bvh, tris, o, d, dtype=np.float16)


# --------------------------------------------------------------------------- zero-area triangles


def exact_zero_area(tri: np.ndarray) -> bool:
    """The reference: (b - a) x (c - a) == 0 in rational arithmetic."""
    from fractions import Fraction

    a, b, c = ([Fraction(float(x)) for x in v] for v in tri)
    e1 = [b[i] - a[i] for i in range(3)]
    e2 = [c[i] - a[i] for i in range(3)]
    return all(e1[i] * e2[j] - e1[j] * e2[i] == 0 for i, j in ((1, 2), (2, 0), (0, 1)))


def test_zero_area_is_exact() -> None:
    """``zero_area`` against rational arithmetic: coincident and collinear vertices at every
    exponent (each axis its own, 2^-140 .. 2^100), the same triangles nudged by one ulp
    (tiny but non-zero area), random triangles, and float64 coordinates beyond float32."""
    rng = np.random.default_rng(11)
    n = 120
    # Exactly collinear: a + k e with per-axis exponents far apart (a, e, c exact in float32).
    exp = rng.integers(-140, 100, (n, 1, 3)).astype(np.float64)
    m = rng.integers(-1000, 1000, (n, 1, 3))
    step = rng.integers(-1000, 1000, (n, 1, 3))
    k = np.array([0.0, 1.0, -3.0])[None, :, None]
    collinear = ((m + k * step) * 2.0**exp).astype(np.float32)
    nudged = collinear.copy()
    axis = rng.integers(0, 3, n)
    nudged[np.arange(n), 2, axis] = np.nextafter(nudged[np.arange(n), 2, axis], np.float32(1e30))
    random = rng.normal(size=(n, 3, 3)).astype(np.float32) * np.float32(2.0**rng.integers(-60, 60))
    sets = {"zero_area_scene": zero_area_scene(40), "collinear": collinear, "nudged": nudged,
            "random": random}
    # float64 coordinates (the float64 paths take them): 50-bit lattices and their nudges.
    m64 = rng.integers(-(2**45), 2**45, (n, 1, 3))
    step64 = rng.integers(-(2**45), 2**45, (n, 1, 3))
    c64 = (m64 + k * step64) * 2.0**exp
    n64 = c64.copy()
    n64[np.arange(n), 1, axis] = np.nextafter(n64[np.arange(n), 1, axis], np.inf)
    sets |= {"collinear64": c64, "nudged64": n64, "random64": rng.normal(size=(n, 3, 3))}
    for name, tris in sets.items():
        expected = np.array([exact_zero_area(t) for t in tris])
        np.testing.assert_array_equal(zero_area(tris), expected, err_msg=name)
    assert zero_area(collinear).all() and zero_area(c64).all()
    # One ulp gives area (except where a = b already): the predicate is not a tolerance.
    assert not zero_area(random).any() and zero_area(nudged).mean() < 0.1
    assert zero_area(zero_area_scene(10)).all()
    assert zero_area(np.stack([collinear[:6], nudged[:6]])).shape == (2, 6)


def test_zero_area_triangles_never_hit() -> None:
    """Rays through the supporting lines of zero-area triangles: the sign test alone sees
    noise of one sign on hundreds of (ray, triangle) pairs; no traversal, no mode and no
    brute force reports a hit."""
    tris = zero_area_scene()
    o, d = centroid_rays(tris, 400)
    # Without the zero-area test (a stand-in triangle of area 1/2), noise passes the test.
    for dtype in (np.float64, np.float32):
        rays = prepare_rays(o, d, dtype)
        rel = relative_vertices(tris[None].astype(dtype), rays["o"][:, None, None],
                                 rays["perm"][:, None, None])
        sx, sy, sz = (rays[key][:, None] for key in ("sx", "sy", "sz"))
        stand_in = np.broadcast_to(single_triangle()[0], (1, len(tris), 3, 3))
        noise = watertight(rel, sx, sy, sz, stand_in)
        assert (np.isfinite(noise) & (noise > 0)).sum() > 300, dtype
        assert not np.isfinite(watertight(rel, sx, sy, sz, tris[None])).any(), dtype
    assert (brute_force_closest_hit(tris, o, d)["prim"] == -1).all()
    bvh = median_bvh(tris)
    for dtype in (np.float64, np.float32):
        got = twin(bvh, tris, o, d, dtype=dtype)
        assert (got["prim"] == -1).all() and not np.isfinite(got["t"]).any(), dtype
        assert got["tri_tests"].sum() > len(o)  # the leaves were reached and tested


def test_zero_area_third_of_a_sphere() -> None:
    """A closed sphere with a third of its triangles collapsed (a repeated vertex or a
    point; the mesh now has holes). Rays at the collapsed triangles' centroids (on the rims
    of the holes) and at the others': hits land only on triangles with area, the twin equals
    the brute force, and the float32 mode agrees with it on the rays at proper triangles."""
    tris, flat = with_zero_area_third(icosphere())
    np.testing.assert_array_equal(zero_area(tris), flat)
    bvh = median_bvh(tris)
    for rays_at in (flat, ~flat):
        o, d = centroid_rays(tris[rays_at], 300, seed=2)
        ref = brute_force_closest_hit(tris, o, d)
        f64 = twin(bvh, tris, o, d)
        f32 = twin(bvh, tris, o, d, dtype=np.float32)
        for got in (ref, f64, f32):
            hit = got["prim"] >= 0
            assert hit.mean() > 0.3 and not flat[got["prim"][hit]].any()
        hit = np.isfinite(ref["t"])
        np.testing.assert_array_equal(f64["prim"] >= 0, hit)
        np.testing.assert_allclose(f64["t"][hit], ref["t"][hit], rtol=1e-9)
    close = t_close(f32["t"], ref["t"], d, diameter_of(tris), 1e-5)
    assert hit.all() and close.mean() > 0.99


# --------------------------------------------------------------------------- the float32 frame


def test_frame_scale_is_the_area_scale() -> None:
    """The frame's power of two is the builder's area scale (``twin.area_scale``) over
    meshio's whole range, and clamps at 2^±126 beyond it."""
    from clbvh.service.engine.twin import area_scale

    for extent in [2.0**-149, 1e-40, 1e-25, 2.0**-83, 0.75, 1.0, 3.0, 1e18, 2.0**99, 2.0**101]:
        lo, hi = np.array([0.0, -extent / 4, 5.0]), np.array([extent, extent / 3, 5.0])
        s = frame_scale(lo, hi)
        assert s == area_scale(lo, hi), extent
        assert 0.5 <= extent * s < 1.0 or extent < 2.0**-126
    assert frame_scale(np.zeros(3), np.full(3, 2.0**127)) == 2.0**-126
    assert frame_scale(np.zeros(3), np.zeros(3)) == 1.0
    assert frame_scale(np.zeros(3), np.array([np.inf, 0, 0])) == 1.0


@pytest.mark.parametrize("exponent", [-83, -60, 60, 99])
def test_float32_mode_is_scale_free(exponent: int) -> None:
    """The soup scaled by 2^k (k = -83: ~1e-25, where float32 products of coordinates fall
    under FLT_MIN; k = 99: ~6e29, where they overflow), origins too, directions not: the
    float32 mode traces the same frame, so prims and counters are those at unit scale and t
    is scaled by exactly 2^k; the float64 mode scales exactly too (its range suffices)."""
    k = 2.0**exponent
    tris = soup(300)
    big = (tris.astype(np.float64) * k).astype(np.float32)
    np.testing.assert_array_equal(big.astype(np.float64), tris.astype(np.float64) * k)
    bvh, big_bvh = median_bvh(tris), median_bvh(big)
    for key in ("left", "first", "count", "prim_index"):
        np.testing.assert_array_equal(big_bvh[key], bvh[key])
    np.testing.assert_array_equal(big_bvh["node_min"], bvh["node_min"] * np.float32(k))
    o, d = ray_set(tris, n=200, seed=8)
    for dtype in (np.float32, np.float64):
        for t_max in (np.inf, 1.5):
            unit = twin(bvh, tris, o, d, dtype=dtype, t_max=t_max)
            got = twin(big_bvh, big, o * k, d, dtype=dtype, t_max=t_max * k)
            assert (unit["prim"] >= 0).sum() > 100
            for key in ("prim", "node_visits", "tri_tests"):
                np.testing.assert_array_equal(got[key], unit[key], err_msg=f"{dtype} {key}")
            np.testing.assert_array_equal(got["t"], unit["t"] * k)
    ref = brute_force_closest_hit(big, o * k, d)
    np.testing.assert_array_equal(ref["prim"], brute_force_closest_hit(tris, o, d)["prim"])
