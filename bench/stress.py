"""Stress scenes: degenerate, extreme and adversarial triangle soups, and how they are checked.

The scene list is shared: ``tests/test_stress.py`` loads this module by path and runs the
small sizes in CI; run as a script it builds the bigger sizes, also traces every scene with
Embree 4, and writes the "Stress" section of ``docs/ACCURACY.md``::

    python bench/stress.py [--size bench|test] [--rays N] [--no-embree] [--out docs/ACCURACY.md]

Every scene is built four ways (``method`` binned and sweep, ``subtree_threshold`` 0 and
the default) and each tree is checked for:

* the tree invariants (``tests/invariants.py`` ``check_tree``);
* the device's float32 cost sums against the float64 recomputation
  (``stats["sah_cost_relative_error"]`` at most :data:`COST_RTOL`);
* closest hits of a ray set (:func:`make_rays`: rays aimed at triangle centroids from random
  directions and distances, plus random rays) against the float64 brute force
  (``clbvh.client.intersect.brute_force_closest_hit``): twice, once with the float64 twin
  of the traversal over the engine's tree (it must equal the brute force exactly: that
  checks the tree), once with the float32 device ray query (:func:`compare_hits`).

Float32 and float64 may legitimately disagree on a ray that passes within rounding distance
of a triangle's edge. :func:`edge_functions` evaluates the watertight test's edge functions
U, V, W in float64 in the kernel's frame together with a bound on the error a float32
evaluation can make (:data:`EDGE_ERROR_ULPS` units of roundoff on the magnitudes of the
products). A (ray, triangle) pair is *decided* when all three values are farther from 0
than their bounds, *ambiguous* otherwise; a disagreement is excused only when every
triangle involved in it is ambiguous for that ray. Overflow and underflow are not rounding:
the bound is relative, so a scene whose products leave float32's range is not excused.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (  # bench/ is on sys.path
    REPO,
    corpus_dir,
    load_mesh,
    markdown_table,
    portable_path,
    write_text,
)

#: Largest accepted relative difference of a device hit distance from the brute force's.
T_RTOL = 1e-5
#: The float64 traversal over the engine's tree against the float64 brute force: coplanar
#: overlapping triangles give plane distances an ulp apart, and a float64 box entry that
#: ties the best hit to the ulp may cull the box.
TWIN_T_RTOL = 1e-12
#: Largest accepted ``stats["sah_cost_relative_error"]`` (float32 device sums vs float64).
COST_RTOL = 1e-5
#: Scaled copies of a mesh must cost what the unit-scale mesh costs, within this.
SCALE_COST_RTOL = 1e-5
#: Units of float32 roundoff (2^-24) per product magnitude in the edge-function error bound
#: (the first-order analysis in :func:`edge_functions` gives 10).
EDGE_ERROR_ULPS = 16.0
_U32 = 2.0**-24
_FLT_MIN = float(np.finfo(np.float32).tiny)

#: The four (method, subtree_threshold) builds of every scene (``--size test`` and ``bench``).
CONFIGS: tuple[tuple[str, int], ...] = (("binned", 256), ("binned", 0), ("sweep", 256),
                                        ("sweep", 0))


def have_sweep() -> bool:
    """Whether the sweep builder (``clbvh.service.engine.sweep``) exists yet."""
    import importlib.util

    return importlib.util.find_spec("clbvh.service.engine.sweep") is not None


# --------------------------------------------------------------------------- scenes


@dataclass(frozen=True)
class Scene:
    name: str
    #: (T, 3, 3) float32, every coordinate finite and within meshio's ±2^100.
    triangles: np.ndarray
    description: str
    #: Name of the scene this one is a scaled or shifted copy of: the SAH cost must match
    #: it within SCALE_COST_RTOL (only for exact-shape copies, i.e. scalings).
    same_cost_as: str | None = None
    #: The ray set must hit at least this fraction of its rays (a sanity check that the
    #: comparison compared something); 0 where nothing can be hit.
    min_hit_fraction: float = 0.1


def icosphere(subdivisions: int) -> np.ndarray:
    """A unit icosphere as a (T,3,3) float32 soup (20·4^s triangles)."""
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.ascontiguousarray(mesh.vertices[mesh.faces], dtype=np.float32)


def box_shell(half: float) -> np.ndarray:
    """The 12 triangles of the surface of the cube [-half, half]^3."""
    import trimesh

    mesh = trimesh.creation.box(extents=(2 * half, 2 * half, 2 * half))
    return np.ascontiguousarray(mesh.vertices[mesh.faces], dtype=np.float32)


def flat_grid(n: int, z: float = 0.75) -> np.ndarray:
    """2·n² triangles of a unit grid in the plane z = ``z``."""
    xs, ys = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64))
    x0, y0 = xs.ravel(), ys.ravel()
    zz = np.full_like(x0, z)
    a = np.stack([x0, y0, zz], -1)
    b = np.stack([x0 + 1, y0, zz], -1)
    c = np.stack([x0 + 1, y0 + 1, zz], -1)
    d = np.stack([x0, y0 + 1, zz], -1)
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.float32)


def _unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _perpendicular(rng: np.random.Generator, axis: np.ndarray) -> np.ndarray:
    p = np.cross(axis, rng.standard_normal(axis.shape))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def flat_scene(n_grid: int, n_random: int, seed: int) -> np.ndarray:
    """A grid plus random triangles, every vertex at z = 0.75."""
    rng = np.random.default_rng(seed)
    grid = flat_grid(n_grid)
    centers = rng.uniform(0, n_grid, (n_random, 1, 2))
    xy = centers + rng.standard_normal((n_random, 3, 2)) * 0.7
    loose = np.concatenate([xy, np.full((n_random, 3, 1), 0.75)], axis=2)
    return np.concatenate([grid, loose.astype(np.float32)])


def collinear_line(n: int, seed: int) -> np.ndarray:
    """Zero-area triangles: every vertex of every triangle on the x axis."""
    rng = np.random.default_rng(seed)
    x = np.sort(rng.uniform(-10, 10, (n, 3)), axis=1)
    tri = np.zeros((n, 3, 3))
    tri[:, :, 0] = x
    return tri.astype(np.float32)


def centroid_row(n: int, seed: int) -> np.ndarray:
    """Proper triangles in a single row: every centroid on one line (y = z = 0)."""
    rng = np.random.default_rng(seed)
    offsets = rng.standard_normal((n, 3, 3)) * 0.3
    offsets -= offsets.mean(axis=1, keepdims=True)  # centroid exactly at the row point
    tri = offsets + np.stack([np.linspace(0, n / 4, n), np.zeros(n), np.zeros(n)], -1)[:, None]
    return tri.astype(np.float32)


def needles(n: int, seed: int, widths: tuple[float, float] = (1e-6, 1e-2)) -> np.ndarray:
    """Long thin triangles: one edge of length ~1e-6..1e-2 against two of length 0.5."""
    rng = np.random.default_rng(seed)
    a = rng.random((n, 3)) * 4
    axis = _unit_vectors(rng, n)
    w = 10.0 ** rng.uniform(np.log10(widths[0]), np.log10(widths[1]), (n, 1))
    b = a + _perpendicular(rng, axis) * w
    c = a + axis * 0.5
    return np.stack([a, b, c], 1).astype(np.float32)


def slivers(n: int, seed: int, heights: tuple[float, float] = (1e-6, 1e-2)) -> np.ndarray:
    """Flat obtuse triangles: the third vertex 1e-6..1e-2 off the middle of the opposite edge."""
    rng = np.random.default_rng(seed)
    a = rng.random((n, 3)) * 4
    axis = _unit_vectors(rng, n)
    b = a + axis * 0.5
    h = 10.0 ** rng.uniform(np.log10(heights[0]), np.log10(heights[1]), (n, 1))
    c = 0.5 * (a + b) + _perpendicular(rng, axis) * h
    return np.stack([a, b, c], 1).astype(np.float32)


def size_span(per_decade: int, seed: int, decades: range = range(-4, 5)) -> np.ndarray:
    """Triangles of sizes 1e-4 .. 1e4 (eight orders of magnitude) in one scene, each decade
    nested around the origin at its own scale (so float32 resolves every triangle)."""
    rng = np.random.default_rng(seed)
    parts = []
    for k in decades:
        size = 10.0**k
        centers = rng.uniform(-5, 5, (per_decade, 1, 3)) * size
        parts.append(centers + rng.standard_normal((per_decade, 3, 3)) * size)
    return np.concatenate(parts).astype(np.float32)


def tiny_in_huge(subdivisions: int) -> np.ndarray:
    """A sphere of radius 1e-3 inside a cube shell of half-size 1e6."""
    sphere = icosphere(subdivisions).astype(np.float64) * 1e-3 + np.array([2e-3, -1e-3, 5e-4])
    return np.concatenate([box_shell(1e6), sphere.astype(np.float32)])


def degenerate_third(triangles: np.ndarray, seed: int) -> np.ndarray:
    """A copy with a third of the triangles made degenerate: half of those get a repeated
    vertex (v1 = v0), the other half a collinear one (v2 on the segment v0-v1)."""
    rng = np.random.default_rng(seed)
    tri = np.array(triangles, dtype=np.float64)
    chosen = rng.permutation(tri.shape[0])[: tri.shape[0] // 3]
    repeated, collinear = chosen[: chosen.size // 2], chosen[chosen.size // 2:]
    tri[repeated, 1] = tri[repeated, 0]
    s = rng.random((collinear.size, 1))
    tri[collinear, 2] = tri[collinear, 0] + s * (tri[collinear, 1] - tri[collinear, 0])
    return tri.astype(np.float32)


def corpus_triangles(name: str) -> np.ndarray | None:
    """A corpus mesh's triangle soup, or None when the corpus or the mesh is missing."""
    path = corpus_dir() / name
    return load_mesh(path).triangles if path.is_file() else None


def _scaled(triangles: np.ndarray, scale: float, shift: float = 0.0) -> np.ndarray:
    return (triangles.astype(np.float64) * scale + shift).astype(np.float32)


#: Sizes of the two scene lists.
SIZES: dict[str, dict[str, int]] = {
    "test": {"identical": 3000, "copies_sub": 2, "copies": 4, "grid": 20, "loose": 200,
             "line": 400, "thin": 400, "sphere": 3, "span": 40, "tiny_sub": 2},
    "bench": {"identical": 100_000, "copies_sub": 4, "copies": 8, "grid": 100, "loose": 5000,
              "line": 20_000, "thin": 20_000, "sphere": 5, "span": 2000, "tiny_sub": 5},
}


def stress_scenes(size: str = "test", *, corpus_mesh: str = "bunny.ply") -> list[Scene]:
    """The stress scenes at ``size`` ("test" for CI, "bench" for the report). The scales
    1e-19, 1e-25 and 2^99 are beyond the brief's 1e-18 .. 1e18: they are where the float32
    ray query used to fail (docs/ACCURACY.md, Findings)."""
    n = SIZES[size]
    base = icosphere(n["sphere"])
    tri1 = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5]]], dtype=np.float32)
    quad = np.array([[[0, 0, 0], [1, 0, 0], [1, 1, 0]], [[0, 0, 0], [1, 1, 0], [0, 1, 0]]],
                    dtype=np.float32)
    scenes = [
        Scene("one_triangle", tri1, "a single triangle"),
        Scene("two_triangles", quad, "two triangles sharing an edge (a unit square)"),
        Scene("identical", np.repeat(tri1, n["identical"], axis=0),
              f"{n['identical']} copies of one triangle"),
        Scene("coplanar_copies", np.concatenate([icosphere(n["copies_sub"])] * n["copies"]),
              f"an icosphere duplicated {n['copies']} times (coincident triangles)"),
        Scene("flat", flat_scene(n["grid"], n["loose"], seed=1),
              "a grid and random triangles, every z equal"),
        Scene("collinear_line", collinear_line(n["line"], seed=2),
              "zero-area triangles, every vertex on the x axis", min_hit_fraction=0.0),
        Scene("centroid_row", centroid_row(n["line"], seed=3),
              "proper triangles whose centroids all lie on one line"),
        Scene("needles", needles(n["thin"], seed=4),
              "needles: edge 1e-6..1e-2 against two edges of 0.5"),
        Scene("slivers", slivers(n["thin"], seed=5),
              "slivers: height 1e-6..1e-2 over an edge of 0.5"),
        Scene("unit_sphere", base, "icosphere at unit scale (reference of the scaled ones)"),
    ]
    for scale, label in ((1e-18, "1e-18"), (1e-6, "1e-6"), (1e6, "1e6"), (1e18, "1e18")):
        scenes.append(Scene(f"sphere_x{label}", _scaled(base, scale),
                            f"the icosphere scaled by {label}", same_cost_as="unit_sphere"))
    scenes.append(Scene("sphere_x2^99", _scaled(base, 2.0**99),
                        "the icosphere scaled by 2^99 (meshio's limit is 2^100)",
                        same_cost_as="unit_sphere"))
    for scale, label in ((1e-19, "1e-19"), (1e-25, "1e-25")):
        scenes.append(Scene(f"sphere_x{label}", _scaled(base, scale),
                            f"the icosphere scaled by {label}", same_cost_as="unit_sphere"))
    for shift, label in ((1e4, "1e4"), (1e5, "1e5"), (1e6, "1e6"), (1e7, "1e7")):
        scenes.append(Scene(f"sphere_at_{label}", _scaled(base, 1.0, shift),
                            f"the unit icosphere moved to ({label}, {label}, {label})"))
    scenes.append(Scene("size_span", size_span(n["span"], seed=6),
                        "triangle sizes 1e-4 .. 1e4 (eight decades) in one scene"))
    scenes.append(Scene("tiny_in_huge", tiny_in_huge(n["tiny_sub"]),
                        "a 1e-3 sphere inside a cube shell of half-size 1e6"))
    real = corpus_triangles(corpus_mesh)
    if real is not None:
        scenes.append(Scene(f"degenerate_{Path(corpus_mesh).stem}", degenerate_third(real, 7),
                            f"{corpus_mesh} with a third of its triangles degenerate"))
    else:
        scenes.append(Scene("degenerate_icosphere", degenerate_third(icosphere(5), 7),
                            f"icosphere(5) with a third of its triangles degenerate "
                            f"({corpus_mesh} not in {portable_path(corpus_dir())})"))
    return scenes


# --------------------------------------------------------------------------- rays


def _diameter(triangles: np.ndarray) -> float:
    v = triangles.reshape(-1, 3).astype(np.float64)
    return float(np.linalg.norm(v.max(0) - v.min(0)))


def make_rays(triangles: np.ndarray, n_centroid: int, n_random: int, seed: int = 0
              ) -> tuple[np.ndarray, np.ndarray]:
    """float32 (origins, directions): rays aimed at random triangles' centroids from random
    directions, at distances log-uniform between twice the triangle's size and twice the
    scene's diameter (the hit is near t = 1), then random rays: origins in the scene's box
    grown by 20 %, directions uniform, of length the diameter.

    The rays are float32 values, so the device and the float64 references trace the same
    rays.
    """
    rng = np.random.default_rng(seed)
    tri = triangles.astype(np.float64)
    lo, hi = tri.min(axis=(0, 1)), tri.max(axis=(0, 1))
    diameter = _diameter(triangles) or max(float(np.abs(lo).max()) * 1e-6, 1e-30)
    pick = rng.integers(0, tri.shape[0], n_centroid)
    target = tri[pick].mean(axis=1)
    size = np.linalg.norm(tri[pick].max(axis=1) - tri[pick].min(axis=1), axis=1)
    size = np.where(size > 0, size, diameter)
    log_near, log_far = np.log10(2 * size), np.log10(2 * diameter) + 1e-9
    dist = 10.0 ** rng.uniform(np.minimum(log_near, log_far), log_far)
    origin = (target - _unit_vectors(rng, n_centroid) * dist[:, None]).astype(np.float32)
    direction = (target - origin.astype(np.float64)).astype(np.float32)
    pad = 0.2 * diameter
    o2 = rng.uniform(lo - pad, hi + pad, (n_random, 3)).astype(np.float32)
    d2 = (_unit_vectors(rng, n_random) * diameter).astype(np.float32)
    return np.concatenate([origin, o2]), np.concatenate([direction, d2])


def ray_count(triangles: int, budget_pairs: float = 1.2e7, most: int = 500,
              least: int = 150) -> int:
    """Rays per scene so that the brute force's rays x triangles stays near ``budget_pairs``."""
    return int(min(most, max(least, budget_pairs // max(triangles, 1))))


# --------------------------------------------------------------------------- float32 ambiguity


def edge_functions(triangles: np.ndarray, origins: np.ndarray, directions: np.ndarray
                   ) -> dict[str, np.ndarray]:
    """The watertight test of each (ray, triangle) pair in float64, with float32 error bounds.

    ``triangles`` (K, 3, 3), ``origins``/``directions`` (K, 3) or (3,) (broadcast to K
    pairs). Same frame as ``kernels/raycast.cl``: components below FLT_MIN flushed, ``kz``
    the axis of the largest |d| (first on ties), ``kx``/``ky`` cyclic and swapped when
    d[kz] < 0.

    Bounds, to first order in the float32 unit roundoff u: with r = vertex - origin, the
    sheared X = r_x - s_x r_z carries at most 4u(|r_x| + |s_x||r_z|) =: 4u·M (one rounding
    each of r, s_x, the product and the difference), Y likewise with N; then
    U = X_c Y_b - Y_c X_b errs by at most 10u(M_c N_b + N_c M_b) (:data:`EDGE_ERROR_ULPS`
    u is used), V and W likewise. The distance t = Σ U_i z_i / Σ U_i (z_i = r_iz / d_z) is a
    weighted mean of the z_i, so errors E_i in the weights move it by at most
    Σ E_i |z_i - t| / (|det| - Σ E_i) (unbounded when |det| <= Σ E_i), and the roundings of
    the z_i, the sum and the division add 6u max |z_i| + 2u |t|.

    Returns ``uvw`` and ``bound`` (K, 3); ``t`` (K,) (the float64 plane distance where the
    float64 test hits, inf where it misses), ``t_bound`` (K,); ``status`` (K,) int8: 1 decided
    hit (U, V, W all beyond their bounds, same sign), -1 decided miss (two beyond their
    bounds with opposite signs, or an invalid ray), 0 ambiguous.
    """
    tri = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    k = np.arange(tri.shape[0])
    o = np.broadcast_to(np.asarray(origins, dtype=np.float64).reshape(-1, 3), (k.size, 3))
    d = np.array(np.broadcast_to(np.asarray(directions, dtype=np.float64).reshape(-1, 3),
                                 (k.size, 3)))
    d[np.abs(d) < _FLT_MIN] = 0.0
    kz = np.argmax(np.abs(d), axis=1)
    kx, ky = (kz + 1) % 3, (kz + 2) % 3
    flip = d[k, kz] < 0
    kx, ky = np.where(flip, ky, kx), np.where(flip, kx, ky)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        dz = d[k, kz]
        sx, sy, sz = d[k, kx] / dz, d[k, ky] / dz, 1.0 / dz
        rel = tri - o[:, None, :]  # (K, vertex, axis)
        rx, ry, rz = (np.take_along_axis(rel, np.broadcast_to(axis[:, None, None],
                                                              (k.size, 3, 1)), axis=2)[:, :, 0]
                      for axis in (kx, ky, kz))
        x = rx - sx[:, None] * rz
        y = ry - sy[:, None] * rz
        m = np.abs(rx) + np.abs(sx)[:, None] * np.abs(rz)
        n = np.abs(ry) + np.abs(sy)[:, None] * np.abs(rz)
        pairs = ((2, 1), (0, 2), (1, 0))  # U from (c, b), V from (a, c), W from (b, a)
        uvw = np.stack([x[:, i] * y[:, j] - y[:, i] * x[:, j] for i, j in pairs], axis=1)
        bound = EDGE_ERROR_ULPS * _U32 * np.stack(
            [m[:, i] * n[:, j] + n[:, i] * m[:, j] for i, j in pairs], axis=1)
        det = uvw.sum(axis=1)
        z = rz * sz[:, None]
        t = (uvw * z).sum(axis=1) / det
        slack = np.abs(det) - bound.sum(axis=1)
        t_bound = np.where(slack > 0, (bound * np.abs(z - t[:, None])).sum(axis=1) / slack,
                           np.inf) + 6 * _U32 * np.abs(z).max(axis=1) + 2 * _U32 * np.abs(t)
    inside64 = ~((uvw < 0).any(axis=1) & (uvw > 0).any(axis=1)) & (det != 0)
    t = np.where(inside64 & np.isfinite(t), t, np.inf)
    pos, neg = uvw > bound, uvw < -bound
    status = np.zeros(k.size, dtype=np.int8)
    status[(pos.all(axis=1) | neg.all(axis=1)) & (det != 0)] = 1
    status[pos.any(axis=1) & neg.any(axis=1)] = -1
    valid = np.isfinite(o).all(axis=1) & np.isfinite(d).all(axis=1) & (dz != 0)
    status[~valid] = -1
    return {"uvw": uvw, "bound": bound, "t": t, "t_bound": np.where(valid, t_bound, np.inf),
            "status": status}


def point_triangle_distance(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Euclidean distance of each point (K, 3) to its triangle (K, 3, 3), float64; zero-area
    triangles (segments, points) included."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tri = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    best = np.full(p.shape[0], np.inf)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        a, e = tri[:, i], tri[:, j] - tri[:, i]
        length2 = (e * e).sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.clip(((p - a) * e).sum(axis=1) / length2, 0.0, 1.0)
        s = np.where(length2 > 0, s, 0.0)
        best = np.minimum(best, np.linalg.norm(p - (a + s[:, None] * e), axis=1))
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    normal = np.cross(b - a, c - a)
    norm2 = (normal * normal).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        height = ((p - a) * normal).sum(axis=1) / np.sqrt(norm2)
        foot = p - (height / np.sqrt(norm2))[:, None] * normal
        inside = np.ones(p.shape[0], dtype=bool)
        for u, v in ((a, b), (b, c), (c, a)):
            inside &= (np.cross(v - u, foot - u) * normal).sum(axis=1) >= 0
    plane = np.where((norm2 > 0) & inside, np.abs(height), np.inf)
    return np.minimum(best, plane)


#: A reported hit must lie within this fraction of the ray length t·|d| of its triangle.
#: A gross check: float32 rounding moves hit points by ~1e-7 of it, and by ~1e-3 on a
#: needle 1e-6 wide seen at an angle (its plane is ill-conditioned); a hit on nothing is
#: off by ~1.
ON_TRIANGLE_RTOL = 1e-2


def on_triangle(triangles: np.ndarray, prim: np.ndarray, origins: np.ndarray,
                directions: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Whether each hit point o + t·d lies on triangle ``prim`` (within ON_TRIANGLE_RTOL)."""
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(t, dtype=np.float64)
    point = o + t[:, None] * d
    length = np.abs(t) * np.linalg.norm(d, axis=1)
    return point_triangle_distance(point, triangles[prim]) <= ON_TRIANGLE_RTOL * length


@dataclass
class HitComparison:
    """A float32 ray query against the float64 brute force, ray by ray (boolean masks)."""

    rays: int
    #: rays the (corrected) reference hits
    hits: int
    #: the reference hits and the result misses, or hits farther, although a triangle that
    #: float64 decides is hit lies nearer than the result (beyond the float32 t bound)
    lost: np.ndarray
    #: the result hits nearer than the reference (or where it misses) a triangle float64
    #: decides is missed, or at a distance off by more than the float32 t bound, or at a
    #: point that is not on the triangle at all
    phantom: np.ndarray
    #: disagreements explained by float32 rounding: every triangle involved is ambiguous
    #: for the ray, or the distance is within the float32 t bound of the triangle
    ambiguous: np.ndarray
    #: result hits whose point is not on the hit triangle (counted in ``phantom`` too)
    off_triangle: np.ndarray
    #: reference hits whose point is not on the hit triangle (the float64 brute force's own
    #: false hits, on zero-area triangles); replaced by the nearest genuine hit
    ref_false: np.ndarray
    #: max |t - t_ref| / t_ref over rays where both hit the same triangle (no excuses)
    max_rel_t_error: float
    #: the corrected reference
    ref_t: np.ndarray
    ref_prim: np.ndarray

    @property
    def failures(self) -> int:
        return int(self.lost.sum() + self.phantom.sum())

    def describe(self, got: dict[str, np.ndarray], limit: int = 5) -> str:
        bad = np.flatnonzero(self.lost | self.phantom)[:limit]
        return "; ".join(
            f"ray {i} {'lost' if self.lost[i] else 'false hit'}: expected t={self.ref_t[i]:.9g}"
            f" (prim {self.ref_prim[i]}), got t={got['t'][i]:.9g} (prim {got['prim'][i]})"
            for i in bad)


def _genuine_hits(tri: np.ndarray, origin: np.ndarray, direction: np.ndarray
                  ) -> dict[str, np.ndarray]:
    """Every triangle's float64 test for one ray, with ``genuine``: a hit at t > 0 whose
    point lies on the triangle."""
    every = edge_functions(tri, origin, direction)
    hit = np.isfinite(every["t"]) & (every["t"] > 0)
    genuine = np.zeros(tri.shape[0], dtype=bool)
    idx = np.flatnonzero(hit)
    n = idx.size
    genuine[idx] = on_triangle(tri, idx, np.broadcast_to(origin, (n, 3)),
                               np.broadcast_to(direction, (n, 3)), every["t"][idx])
    return {**every, "genuine": genuine}


def correct_reference(triangles: np.ndarray, origins: np.ndarray, directions: np.ndarray,
                      ref: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The brute force's result with its false hits (a hit point not on the hit triangle:
    rounding noise taken for a hit on a zero-area triangle) replaced by the nearest genuine
    float64 hit; ``false`` marks the rays that were corrected."""
    tri = np.asarray(triangles, dtype=np.float32).reshape(-1, 3, 3)
    o, d = np.asarray(origins), np.asarray(directions)
    t_ref = np.array(ref["t"], dtype=np.float64)
    p_ref = np.array(ref["prim"], dtype=np.int64)
    false = np.zeros(t_ref.shape[0], dtype=bool)
    hit = np.flatnonzero(np.isfinite(t_ref))
    false[hit] = ~on_triangle(tri, p_ref[hit], o[hit], d[hit], t_ref[hit])
    for r in np.flatnonzero(false):
        every = _genuine_hits(tri, o[r], d[r])
        t = np.where(every["genuine"], every["t"], np.inf)
        j = int(np.argmin(t))
        t_ref[r], p_ref[r] = (t[j], j) if np.isfinite(t[j]) else (np.inf, -1)
    return {"t": t_ref, "prim": p_ref.astype(np.int32), "false": false}


def compare_hits(triangles: np.ndarray, origins: np.ndarray, directions: np.ndarray,
                 got: dict[str, np.ndarray], ref: dict[str, np.ndarray],
                 rtol: float = T_RTOL) -> HitComparison:
    """Classify every ray of the float32 query ``got`` against the float64 brute force
    ``ref`` (see :class:`HitComparison` and the module docstring)."""
    tri = np.asarray(triangles, dtype=np.float32).reshape(-1, 3, 3)
    o, d = np.asarray(origins), np.asarray(directions)
    n = o.shape[0]
    t_got = np.asarray(got["t"], dtype=np.float64)
    p_got = np.asarray(got["prim"], dtype=np.int64)

    if "false" not in ref:
        ref = correct_reference(tri, o, d, ref)
    t_ref = np.asarray(ref["t"], dtype=np.float64)
    p_ref = np.asarray(ref["prim"], dtype=np.int64)
    ref_false = np.asarray(ref["false"])
    hit_ref, hit_got = np.isfinite(t_ref), np.isfinite(t_got)
    with np.errstate(invalid="ignore"):
        close = hit_ref & hit_got & (np.abs(t_got - t_ref) <= rtol * t_ref)
    got_off = np.zeros(n, dtype=bool)
    hit = np.flatnonzero(hit_got)
    got_off[hit] = ~on_triangle(tri, p_got[hit], o[hit], d[hit], t_got[hit])
    lost = np.zeros(n, dtype=bool)
    phantom = got_off.copy()
    ambiguous = np.zeros(n, dtype=bool)
    for r in np.flatnonzero(~close & ~got_off & (hit_ref | hit_got)):
        if hit_got[r]:
            own = edge_functions(tri[p_got[r]][None], o[r], d[r])
            t_own_ok = abs(t_got[r] - own["t"][0]) <= max(own["t_bound"][0], rtol * t_got[r])
        if hit_got[r] and (not hit_ref[r] or t_got[r] < t_ref[r]):
            # A nearer hit than the reference: float32 must have rounded its way into it.
            if own["status"][0] == 0 or (own["status"][0] == 1 and t_own_ok):
                ambiguous[r] = True
            else:
                phantom[r] = True
            continue
        # The result misses or hits farther: every genuine float64 hit nearer than the
        # result must be ambiguous, or within its t bound of the result.
        every = _genuine_hits(tri, o[r], d[r])
        limit = t_got[r] if hit_got[r] else np.inf
        decided = (every["genuine"] & (every["status"] == 1)
                   & (every["t"] + every["t_bound"] < limit * (1 - rtol)))
        if decided.any():
            lost[r] = True
        else:
            ambiguous[r] = True
    same = hit_ref & hit_got & (p_got == p_ref)
    with np.errstate(invalid="ignore"):
        rel = np.abs(t_got[same] - t_ref[same]) / t_ref[same]
    return HitComparison(rays=n, hits=int(hit_ref.sum()), lost=lost, phantom=phantom,
                         ambiguous=ambiguous, off_triangle=got_off, ref_false=ref_false,
                         max_rel_t_error=float(rel.max()) if rel.size else 0.0,
                         ref_t=t_ref, ref_prim=p_ref.astype(np.int32))


def twin_traversal(result: Any, triangles: np.ndarray, origins: np.ndarray,
                   directions: np.ndarray) -> dict[str, np.ndarray]:
    """The float64 twin of the device traversal (``clbvh.client.intersect.closest_hit``) over
    the engine's tree."""
    from clbvh.client.intersect import closest_hit
    from clbvh.service.engine.result import ARRAY_NAMES

    return closest_hit(*(getattr(result, name) for name in ARRAY_NAMES), triangles,
                       origins, directions)


# --------------------------------------------------------------------------- the tree checker


def _invariants() -> Any:
    """``tests/invariants.py`` (the shared tree checker), imported by path."""
    import importlib.util

    name = "_clbvh_tests_invariants"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, REPO / "tests" / "invariants.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def check_tree(result: Any, triangles: np.ndarray, options: Any) -> None:
    """``invariants.check_tree`` (raises AssertionError on the first broken invariant)."""
    _invariants().check_tree(result, triangles, options)


# --------------------------------------------------------------------------- Embree


def embree_hits(triangles: np.ndarray, origins: np.ndarray, directions: np.ndarray
                ) -> dict[str, np.ndarray]:
    """Closest hits with Embree 4 (robust scene flag) through ``bench/embree_ctypes.py``."""
    from embree_ctypes import embree_closest_hit

    vertices = triangles.reshape(-1, 3)
    faces = np.arange(vertices.shape[0], dtype=np.uint32).reshape(-1, 3)
    return embree_closest_hit(vertices, faces, origins, directions, threads=2, robust=True)


# --------------------------------------------------------------------------- the report


@dataclass
class SceneReport:
    scene: Scene
    rays: int = 0
    hits: int = 0
    invariants: list[str] = field(default_factory=list)  # one entry per failed build
    builds: int = 0
    lost: int = 0
    phantom: int = 0
    ambiguous: int = 0
    twin_failures: int = 0
    #: false hits (hit point off the triangle) of the float64 brute force / traversal
    ref_false: int = 0
    twin_false: int = 0
    max_rel_t_error: float = 0.0
    cost: dict[str, float] = field(default_factory=dict)
    cost_error: float = 0.0
    scale_cost_error: float | None = None
    embree: str = "not run"
    seconds: float = 0.0
    examples: list[str] = field(default_factory=list)


def run_scene(scene: Scene, n_rays: int | None, device: Any, embree: bool,
              unit_costs: dict[str, float], budget: float = 1.2e7, most: int = 500,
              least: int = 150) -> SceneReport:
    from clbvh.client.intersect import brute_force_closest_hit
    from clbvh.service.engine import build
    from clbvh.service.engine.options import BuildOptions
    from clbvh.service.engine.raycast import closest_hit_device

    start = time.perf_counter()
    tri = scene.triangles
    report = SceneReport(scene)
    count = n_rays if n_rays is not None else ray_count(tri.shape[0], budget, most, least)
    o, d = make_rays(tri, count - count * 2 // 5, count * 2 // 5)
    ref = correct_reference(tri, o, d, brute_force_closest_hit(tri, o, d))
    report.rays, report.hits = int(o.shape[0]), int(np.isfinite(ref["t"]).sum())
    report.ref_false = int(ref["false"].sum())
    for method, threshold in CONFIGS:
        if method == "sweep" and not have_sweep():
            continue
        options = BuildOptions(method=method, subtree_threshold=threshold)  # type: ignore[arg-type]
        label = f"{method}/st{threshold}"
        result = build(tri, options, device)
        report.builds += 1
        try:
            check_tree(result, tri, options)
        except AssertionError as exc:
            report.invariants.append(f"{label}: {exc}")
        report.cost[label] = float(result.stats["sah_cost"])
        report.cost_error = max(report.cost_error,
                                float(result.stats.get("sah_cost_relative_error", math.nan)))
        if f"{scene.same_cost_as}:{label}" in unit_costs:
            reference = unit_costs[f"{scene.same_cost_as}:{label}"]
            error = abs(report.cost[label] - reference) / reference
            report.scale_cost_error = max(report.scale_cost_error or 0.0, error)
        twin = twin_traversal(result, tri, o, d)
        tw = compare_hits(tri, o, d, twin, ref, rtol=TWIN_T_RTOL)
        report.twin_failures += int((tw.lost | (tw.phantom & ~tw.off_triangle)).sum())
        report.twin_false = max(report.twin_false, int(tw.off_triangle.sum()))
        got = closest_hit_device(result, tri, o, d, device=device)
        cmp = compare_hits(tri, o, d, got, ref)
        report.lost = max(report.lost, int(cmp.lost.sum()))
        report.phantom = max(report.phantom, int(cmp.phantom.sum()))
        report.ambiguous = max(report.ambiguous, int(cmp.ambiguous.sum()))
        report.max_rel_t_error = max(report.max_rel_t_error, cmp.max_rel_t_error)
        if cmp.failures and len(report.examples) < 2:
            report.examples.append(f"{label}: {cmp.describe(got, 2)}")
    for label, cost in report.cost.items():
        unit_costs[f"{scene.name}:{label}"] = cost
    if embree:
        try:
            hits = embree_hits(tri, o, d)
            cmp = compare_hits(tri, o, d, hits, ref)
            report.embree = (f"{int(cmp.lost.sum())} lost, {int(cmp.phantom.sum())} false, "
                             f"{int(cmp.ambiguous.sum())} ambiguous")
        except Exception as exc:  # Embree refusing a scene is a result, not a crash
            report.embree = f"refused: {type(exc).__name__}: {exc}"[:120]
    report.seconds = time.perf_counter() - start
    return report


#: Scales of the range probe: the unit icosphere times each.
PROBE_SCALES: tuple[tuple[float, str], ...] = (
    (1e-25, "1e-25"), (1e-21, "1e-21"), (1e-20, "1e-20"), (1e-19, "1e-19"), (1e-18, "1e-18"),
    (1e-15, "1e-15"), (1e-12, "1e-12"), (1e-9, "1e-9"), (1.0, "1"), (1e9, "1e9"),
    (1e12, "1e12"), (1e13, "1e13"), (1e14, "1e14"), (1e15, "1e15"), (1e18, "1e18"),
    (2.0**64, "2^64"), (2.0**66, "2^66"), (2.0**80, "2^80"), (2.0**99, "2^99"))


def range_probe(device: Any, embree: bool, subdivisions: int = 3, n_rays: int = 300
                ) -> str:
    """Where each ray query works: the icosphere at every scale of PROBE_SCALES, rays aimed
    at centroids (direction length ~ the scene's size), for the clbvh device query and for
    Embree (also with unit-length directions, which Embree needs at small scales)."""
    from clbvh.client.intersect import brute_force_closest_hit
    from clbvh.service.engine import build
    from clbvh.service.engine.raycast import closest_hit_device

    base = icosphere(subdivisions)
    rows = []
    for scale, label in PROBE_SCALES:
        tri = _scaled(base, scale)
        o, d = make_rays(tri, n_rays, 0, seed=3)
        ref = correct_reference(tri, o, d, brute_force_closest_hit(tri, o, d))
        result = build(tri, None, device)
        ours = compare_hits(tri, o, d, closest_hit_device(result, tri, o, d, device=device), ref)
        row: list[object] = [label, ours.hits, int(ours.lost.sum()), int(ours.phantom.sum()),
                             f"{ours.max_rel_t_error:.1e}"]
        if embree:
            unit = (d / np.linalg.norm(d.astype(np.float64), axis=1, keepdims=True)
                    ).astype(np.float32)
            for dirs in (d, unit):
                # Rescaling the direction rescales t; compare in the reference's units.
                factor = np.linalg.norm(dirs.astype(np.float64), axis=1) / np.linalg.norm(
                    d.astype(np.float64), axis=1)
                hits = embree_hits(tri, o, dirs)
                hits = {"t": hits["t"] * factor, "prim": hits["prim"]}
                theirs = compare_hits(tri, o, d, hits, ref)
                row += [int(theirs.lost.sum()), int(theirs.phantom.sum())]
        rows.append(row)
    header = ["scale", "rays hit (brute force)", "clbvh lost", "clbvh false",
              "clbvh max rel t error"]
    if embree:
        header += ["Embree lost", "Embree false", "Embree lost (unit dirs)",
                   "Embree false (unit dirs)"]
    return markdown_table(header, rows)


def _fmt(x: float) -> str:
    return "0" if x == 0 else f"{x:.1e}"


def stress_section(reports: list[SceneReport], size: str, elapsed: float) -> str:
    rows = []
    for r in reports:
        binned = r.cost.get("binned/st256", math.nan)
        sweep = r.cost.get("sweep/st256", math.nan)
        ok = "yes" if not r.invariants else f"**no** ({len(r.invariants)}/{r.builds})"
        misses = f"{r.lost}" if r.lost == 0 else f"**{r.lost}**"
        rows.append([r.scene.name, f"{r.scene.triangles.shape[0]:,}", ok, r.rays, r.hits,
                     misses, r.phantom, r.ambiguous, _fmt(r.max_rel_t_error),
                     f"{binned:.4f}", f"{sweep:.4f}", _fmt(r.cost_error),
                     "" if r.scale_cost_error is None else _fmt(r.scale_cost_error),
                     r.twin_failures, r.embree])
    header = ["scene", "triangles", "invariants ok", "rays", "hits", "misses", "false hits",
              "ambiguous", "max rel t error (raw)", "SAH binned", "SAH sweep",
              "cost sum error", "cost vs unit", "float64 traversal ≠ brute force",
              "Embree (lost, false, ambiguous)"]
    lines = [f"Generated by `python bench/stress.py --size {size}` "
             f"({time.strftime('%Y-%m-%d')}, {elapsed:.0f} s). Each scene is built four ways "
             "(binned and sweep, `subtree_threshold` 0 and 256); the counts are the worst of "
             "the four. *misses*: the brute force hits, the device does not (or farther), "
             "not explained by float32 rounding; *false hits*: the device hits nearer or "
             "where the brute force misses, or off the triangle; *ambiguous*: disagreements "
             "within the float32 error bounds (module docstring of bench/stress.py); "
             "*max rel t error (raw)*: over rays where both hit the same triangle, the "
             "ambiguous ones included (without them it is at most 1e-5 wherever misses and "
             "false hits are 0); *cost sum error*: `stats['sah_cost_relative_error']`; "
             "*cost vs unit*: SAH cost against the unit-scale mesh. Embree's counts use "
             "the same classification, whose float32 bounds model clbvh's kernel, not "
             "Embree's arithmetic.", "",
             markdown_table(header, rows, "l" + "r" * 13 + "l"), "",
             "Descriptions:", ""]
    lines += [f"* `{r.scene.name}`: {r.scene.description}." for r in reports]
    failures = [r for r in reports if r.examples or r.invariants]
    if failures:
        lines += ["", "Failures (expected vs got):", ""]
        for r in failures:
            for text in r.invariants[:2] + r.examples:
                lines.append(f"* `{r.scene.name}` {text}")
    return "\n".join(lines) + "\n"


def replace_section(path: Path, name: str, body: str) -> None:
    """Replace the text between ``<!-- name:begin -->`` and ``<!-- name:end -->`` in
    ``path`` (appending the markers when missing), keeping everything else."""
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    text = path.read_text(encoding="utf-8") if path.exists() else ""
    block = f"{begin}\n{body.rstrip()}\n{end}"
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + block + rest.split(end, 1)[1]
    else:
        text = text.rstrip() + ("\n\n" if text else "") + block + "\n"
    write_text(path, text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", choices=sorted(SIZES), default="bench")
    parser.add_argument("--rays", type=int, default=None,
                        help="rays per scene (default: by triangle count, see --ray-budget)")
    parser.add_argument("--ray-budget", type=float, default=4e7,
                        help="brute-force ray x triangle pairs per scene (default 4e7; the "
                             "rays are clamped to 300..2000)")
    parser.add_argument("--no-probe", action="store_true", help="skip the range probe")
    parser.add_argument("--no-embree", action="store_true")
    parser.add_argument("--scenes", default="", help="comma-separated scene names")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "ACCURACY.md")
    args = parser.parse_args(argv)

    from clbvh.service.engine.device import default_device

    device = default_device()
    scenes = stress_scenes(args.size)
    wanted = {s for s in args.scenes.split(",") if s}
    if wanted:
        keep = wanted | {s.same_cost_as for s in scenes if s.name in wanted and s.same_cost_as}
        scenes = [s for s in scenes if s.name in keep]
    start = time.perf_counter()
    reports: list[SceneReport] = []
    unit_costs: dict[str, float] = {}
    for scene in scenes:
        report = run_scene(scene, args.rays, device, not args.no_embree, unit_costs,
                           args.ray_budget, 2000, 300)
        reports.append(report)
        print(f"{scene.name:22s} T={scene.triangles.shape[0]:7d} rays={report.rays} "
              f"hits={report.hits} lost={report.lost} false={report.phantom} "
              f"ambiguous={report.ambiguous} t_err={report.max_rel_t_error:.1e} "
              f"inv={'ok' if not report.invariants else report.invariants[0][:80]} "
              f"twin={report.twin_failures} false64={report.ref_false}/{report.twin_false} "
              f"embree={report.embree} "
              f"{report.seconds:.1f}s", flush=True)
    section = stress_section(reports, args.size, time.perf_counter() - start)
    replace_section(args.out, "stress", section)
    if not args.no_probe:
        probe = range_probe(device, not args.no_embree)
        print(probe)
        replace_section(args.out, "range", probe)
    print(f"wrote the stress section of {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
