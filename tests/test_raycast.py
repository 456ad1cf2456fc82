"""The OpenCL closest-hit kernel (``service/raycast.py``, ``kernels/raycast.cl``) against the
float64 brute force, the numpy twin, and Embree 4 on the corpus meshes.

Tolerances (float32 device vs float64 references):

* hit/miss: every ray the brute force hits must hit on the device, and vice versa, unless
  the ray *grazes* the triangle in question: its line passes within ``GRAZE`` x (scene
  diameter + |origin|) of one of the triangle's edges, where float32 rounding of the ray
  and the edge functions decides (a genuine tie, not a traversal error);
* ``t``: within ``1e-5`` relative (``1e-4`` against Embree), measured against
  ``max(t, diameter / |d|)`` so that hits much nearer the origin than the scene size are
  compared in scene units (float32 t then carries an error of the size of the coordinates).
"""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from clbvh.client.intersect import brute_force_closest_hit
from clbvh.service.engine.errors import DeviceError
from clbvh.service.engine.options import MAX_DEPTH

cl = pytest.importorskip("pyopencl")
from clbvh.service.engine.device import default_device  # noqa: E402
from clbvh.service.engine.raycast import closest_hit_device  # noqa: E402


def _load(name: str, path: Path) -> object:
    """Import a helper module by path (independent of pytest's import mode)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


H = _load("_clbvh_test_intersect_helpers", Path(__file__).with_name("test_intersect.py"))
REPO = Path(__file__).resolve().parents[1]

#: Relative distance of a ray to a triangle edge below which hit/miss is a rounding tie.
GRAZE = 1e-5


@pytest.fixture(scope="module")
def device() -> object:
    try:
        return default_device()
    except DeviceError as exc:  # pragma: no cover - machine without PoCL
        pytest.skip(f"no OpenCL CPU device: {exc}")


def engine_build() -> object:
    from clbvh.service.engine import build

    return build


# --------------------------------------------------------------------------- comparisons


def compare_hits(tris: np.ndarray, o: np.ndarray, d: np.ndarray, got: dict, ref: dict,
                 rtol: float) -> dict[str, np.ndarray]:
    """Assert the device result ``got`` matches the reference ``ref`` up to grazing ties;
    returns the masks of the tie cases for further checks."""
    diameter = H.diameter_of(tris)
    hit_ref, hit_got = np.isfinite(ref["t"]), np.isfinite(got["t"])
    np.testing.assert_array_equal(hit_got, got["prim"] >= 0)
    lost = hit_ref & ~hit_got
    extra = hit_got & ~hit_ref
    # A ray the reference hits may only be lost at the silhouette of its triangle.
    if lost.any():
        assert H.grazing(tris, ref["prim"][lost], o[lost], d[lost], GRAZE).all(), (
            f"{lost.sum()} hits lost, not grazing: rays {np.flatnonzero(lost)[:10]}")
    if extra.any():
        assert H.grazing(tris, got["prim"][extra], o[extra], d[extra], GRAZE).all(), (
            f"{extra.sum()} extra hits, not grazing: rays {np.flatnonzero(extra)[:10]}")
    both = hit_ref & hit_got
    close = H.t_close(got["t"], ref["t"], d, diameter, rtol)
    far = both & ~close
    # A t mismatch means a different triangle was nearest: one of the two was grazed.
    if far.any():
        tie = (H.grazing(tris, ref["prim"][far], o[far], d[far], GRAZE)
               | H.grazing(tris, got["prim"][far], o[far], d[far], GRAZE))
        assert tie.all(), (f"t differs beyond {rtol} on rays {np.flatnonzero(far)[~tie][:10]}: "
                           f"{got['t'][far][~tie][:5]} vs {ref['t'][far][~tie][:5]}")
    return {"lost": lost, "extra": extra, "far": far, "both": both}


def assert_bitwise_equal(got: dict, mirror: dict) -> None:
    """The device and the float32 twin: identical t, prim and counters on every ray."""
    for key in ("t", "prim", "node_visits", "tri_tests"):
        differ = np.flatnonzero(got[key] != mirror[key])
        assert differ.size == 0, f"{key} differs on rays {differ[:10]}"


def generated_scenes() -> dict[str, np.ndarray]:
    return {name: make() for name, make in H.MESHES.items()}


# --------------------------------------------------------------------------- generated meshes


@pytest.mark.parametrize("name", sorted(H.MESHES))
def test_device_matches_brute_force(device: object, name: str) -> None:
    tris = H.MESHES[name]()
    bvh = H.median_bvh(tris)
    o, d = H.ray_set(tris, n=400, seed=2)
    got = closest_hit_device(bvh, tris, o, d, device=device)
    ref = brute_force_closest_hit(tris, o, d)
    assert got["t"].dtype == np.float64 and got["prim"].dtype == np.int32
    assert np.isfinite(ref["t"]).any()
    ties = compare_hits(tris, o, d, got, ref, rtol=1e-5)
    # Ties are rare: a few rays in a thousand at most (they are the axis rays through
    # vertex coordinates of ray_set).
    assert (ties["lost"] | ties["extra"] | ties["far"]).mean() < 0.01
    unique = H.unique_nearest(tris, o, d, ref["t"], rtol=1e-5)
    same = got["prim"][unique] == ref["prim"][unique]
    assert same.mean() > 0.999, np.flatnonzero(unique)[~same]


def test_device_hits_every_ray_through_an_edge_or_vertex_of_a_closed_mesh(device: object
                                                                          ) -> None:
    """The watertight test in float32: rays crossing the icosphere exactly at its edges and
    vertices (in float64; their float32 rounding lands anywhere around them) never leak."""
    tris = H.icosphere()
    bvh = H.median_bvh(tris)
    o, d = H.grazing_rays(tris)
    got = closest_hit_device(bvh, tris, o, d, device=device)
    assert np.isfinite(got["t"]).all(), np.flatnonzero(~np.isfinite(got["t"]))
    np.testing.assert_allclose(got["t"], 1.0, rtol=1e-5)


def test_device_axis_rays_on_a_flat_grid(device: object) -> None:
    """Zero direction components, origins on slab planes, a zero-thickness box: rays along
    z through every vertex and edge midpoint of a flat grid all hit at t = 2."""
    tris = H.grid(cells=8)
    bvh = H.median_bvh(tris, max_leaf=2)
    pts = np.unique(np.concatenate([tris.reshape(-1, 3), (tris[:, 0] + tris[:, 1]) / 2]),
                    axis=0).astype(np.float64)
    for sign in (1.0, -1.0):
        o = pts + np.array([0.0, 0.0, 2.0 * sign])
        d = np.tile([-0.0, 0.0, -sign], (len(pts), 1))
        got = closest_hit_device(bvh, tris, o, d, device=device)
        np.testing.assert_array_equal(got["t"], 2.0)
    # In the plane: parallel to every triangle, no hit, but the flat boxes are entered.
    o = np.array([[-2.0, 0.1, 0.0], [-2.0, -2.0, 0.0]])
    d = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    got = closest_hit_device(bvh, tris, o, d, device=device)
    assert (got["prim"] == -1).all() and (got["node_visits"] > 1).all()


def test_device_zero_component_on_a_slab_plane(device: object) -> None:
    tris = H.single_triangle()
    bvh = H.median_bvh(tris)
    o = np.array([[0.0, 0.5, -1.0], [0.0, 0.5, 1.0], [-0.0, 0.25, -3.0], [-1e-30, 0.5, -1.0]])
    d = np.array([[0.0, 0.0, 1.0], [-0.0, 0.0, -1.0], [-0.0, -0.0, 0.5], [0.0, 0.0, 1.0]])
    got = closest_hit_device(bvh, tris, o, d, device=device)
    np.testing.assert_array_equal(got["t"][:3], [1.0, 1.0, 6.0])
    np.testing.assert_array_equal(got["prim"], [0, 0, 0, -1])
    assert got["tri_tests"][3] == 0


def test_device_tangent_rays_differ_only_by_grazing(device: object) -> None:
    tris = H.icosphere()
    bvh = H.median_bvh(tris)
    o, d = H.tangent_rays(tris)
    got = closest_hit_device(bvh, tris, o, d, device=device)
    ref = brute_force_closest_hit(tris, o, d)
    compare_hits(tris, o, d, got, ref, rtol=1e-5)


@pytest.mark.parametrize("name", sorted(H.MESHES))
def test_device_counters_equal_the_twin(device: object, name: str) -> None:
    """node_visits and tri_tests equal the float64 twin's on the non-degenerate rays (from
    the sphere, and from inside in random directions).

    Where they differ (axis rays through vertex coordinates, hits on a box face), float32
    and float64 decided a tie differently: a box entry equal to the closest hit so far, or
    two triangles at the same t. The proof that nothing else differs: the twin run in
    float32 (same operations in the same order) reproduces the device bit for bit, on
    every ray, degenerate ones included."""
    tris = H.MESHES[name]()
    bvh = H.median_bvh(tris)
    n = 400
    o, d = H.ray_set(tris, n=n, seed=4)
    got = closest_hit_device(bvh, tris, o, d, device=device)
    ref = H.twin(bvh, tris, o, d)
    regular = np.r_[0:n, n + n // 2:2 * n + n // 2 - n // 2]  # not the axis-aligned rays
    for key in ("node_visits", "tri_tests"):
        np.testing.assert_array_equal(got[key][regular], ref[key][regular])
    assert_bitwise_equal(got, H.twin(bvh, tris, o, d, dtype=np.float32))


def test_device_equals_float32_twin_on_degenerate_rays(device: object) -> None:
    """Rays through vertices/edges and tangent rays: the device is the float32 twin."""
    tris = H.icosphere()
    bvh = H.median_bvh(tris)
    for o, d in (H.grazing_rays(tris), H.tangent_rays(tris)):
        got = closest_hit_device(bvh, tris, o, d, device=device)
        assert_bitwise_equal(got, H.twin(bvh, tris, o, d, dtype=np.float32))


def test_device_t_max_and_invalid_rays(device: object) -> None:
    tris = H.icosphere()
    bvh = H.median_bvh(tris)
    o, d = H.ray_set(tris, n=100)
    ref = brute_force_closest_hit(tris, o, d)
    hit = np.isfinite(ref["t"])
    got = closest_hit_device(bvh, tris, o, d, device=device,
                             t_max=np.where(hit, ref["t"] * 0.999, np.inf))
    assert (got["prim"] == -1).all()
    got = closest_hit_device(bvh, tris, o, d, device=device, t_max=2.0)
    assert (got["t"][np.isfinite(got["t"])] < 2.0).all()
    assert np.isfinite(got["t"]).sum() >= (ref["t"] < 1.99).sum()
    bad_o = np.array([[0.0, 0.0, -5.0], [np.nan, 0.0, -5.0], [0.0, 0.0, -5.0]])
    bad_d = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    got = closest_hit_device(bvh, tris, bad_o, bad_d, device=device)
    assert got["prim"][0] >= 0
    np.testing.assert_array_equal(got["prim"][1:], -1)
    np.testing.assert_array_equal(got["node_visits"][1:], 0)
    empty = closest_hit_device(bvh, tris, np.empty((0, 3)), np.empty((0, 3)), device=device)
    assert empty["t"].shape == (0,)


def test_device_refuses_trees_deeper_than_its_stack(device: object) -> None:
    """A caterpillar deeper than MAX_DEPTH pushes one entry per level: the kernel reports
    the overflow (no silent wrong answer); at MAX_DEPTH - 1 levels it answers."""
    depth = MAX_DEPTH + 2
    tris = np.stack([H.single_triangle()[0] + [0, 0, z] for z in range(depth + 1)]
                    ).astype(np.float32)
    bvh = H.caterpillar(tris)
    o, d = np.array([[0.2, 0.2, -1.0]]), np.array([[0.0, 0.0, 1.0]])
    with pytest.raises(DeviceError, match="stack"):
        closest_hit_device(bvh, tris, o, d, device=device)
    shallow = H.caterpillar(tris[:MAX_DEPTH])
    got = closest_hit_device(shallow, tris[:MAX_DEPTH], o, d, device=device)
    assert got["prim"][0] == 0 and got["t"][0] == 1.0


def test_device_accepts_build_results_and_validates(device: object) -> None:
    from clbvh.service.engine.result import BuildResult

    tris = H.soup(300)
    bvh = H.median_bvh(tris)
    o, d = H.ray_set(tris, n=50)
    as_result = BuildResult(**bvh)
    a = closest_hit_device(as_result, tris, o, d, device=device)
    b = closest_hit_device(bvh, tris, o, d, device=device)
    np.testing.assert_array_equal(a["t"], b["t"])
    with pytest.raises(ValueError, match="prim_index"):
        closest_hit_device(bvh, tris[:10], o, d, device=device)
    with pytest.raises(ValueError, match="differ"):
        closest_hit_device(bvh, tris, o, d[:-1], device=device)


def test_device_zero_area_triangles_never_hit(device: object) -> None:
    """Segments, collinear lattice triangles, repeated vertices and points, with rays
    through their supporting lines (the sign test alone takes hundreds of the float32 noise
    pairs for hits, see test_intersect): the device hits nothing, and is the float32 twin."""
    tris = H.zero_area_scene()
    o, d = H.centroid_rays(tris, 400)
    bvh = H.median_bvh(tris)
    got = closest_hit_device(bvh, tris, o, d, device=device)
    assert (got["prim"] == -1).all() and not np.isfinite(got["t"]).any()
    assert got["tri_tests"].sum() > len(o)
    assert_bitwise_equal(got, H.twin(bvh, tris, o, d, dtype=np.float32))


def test_device_zero_area_third_of_a_sphere(device: object) -> None:
    """A third of a sphere's triangles collapsed, rays at every kind of centroid: hits only
    on triangles with area, the brute force's up to grazing ties, bit for bit the twin."""
    tris, flat = H.with_zero_area_third(H.icosphere())
    bvh = H.median_bvh(tris)
    for rays_at in (flat, ~flat):
        o, d = H.centroid_rays(tris[rays_at], 300, seed=2)
        got = closest_hit_device(bvh, tris, o, d, device=device)
        hit = got["prim"] >= 0
        assert hit.mean() > 0.3 and not flat[got["prim"][hit]].any()
        assert_bitwise_equal(got, H.twin(bvh, tris, o, d, dtype=np.float32))
    compare_hits(tris, o, d, got, brute_force_closest_hit(tris, o, d), rtol=1e-5)


@pytest.mark.parametrize("exponent", [-83, 99])
def test_device_is_scale_free(device: object, exponent: int) -> None:
    """The soup and the sphere scaled by 2^-83 (~1e-25: float32 products of coordinates
    under FLT_MIN) and 2^99 (~6e29, meshio's limit is 2^100: they overflow), origins too,
    directions not: the same prims, node visits and triangle tests as at unit scale, t
    scaled by exactly 2^k, with and without t_max; bit for bit the float32 twin; and the
    float64 brute force's hits up to grazing ties."""
    k = 2.0**exponent
    for tris in (H.soup(300), H.icosphere()):
        big = (tris.astype(np.float64) * k).astype(np.float32)
        np.testing.assert_array_equal(big.astype(np.float64), tris.astype(np.float64) * k)
        bvh, big_bvh = H.median_bvh(tris), H.median_bvh(big)
        o, d = H.ray_set(tris, n=200, seed=8)
        for t_max in (np.inf, 1.5):
            unit = closest_hit_device(bvh, tris, o, d, device=device, t_max=t_max)
            got = closest_hit_device(big_bvh, big, o * k, d, device=device, t_max=t_max * k)
            assert (unit["prim"] >= 0).sum() > 100
            for key in ("prim", "node_visits", "tri_tests"):
                np.testing.assert_array_equal(got[key], unit[key], err_msg=key)
            np.testing.assert_array_equal(got["t"], unit["t"] * k)
            assert_bitwise_equal(got, H.twin(big_bvh, big, o * k, d, dtype=np.float32,
                                             t_max=t_max * k))
            ref = brute_force_closest_hit(big, o * k, d, t_max=t_max * k)
            compare_hits(big, o * k, d, got, ref, rtol=1e-5)


def test_device_at_1e_minus_25_and_far_origins(device: object) -> None:
    """The sphere scaled by 1e-25 (not a power of two: a different mesh, so compared with
    the brute force), rays of scene size; and rays whose origin is so far from a tiny
    scene that it overflows in the frame: they miss without visits, like the twin."""
    unit_tris = H.icosphere()
    tris = (unit_tris.astype(np.float64) * 1e-25).astype(np.float32)
    bvh = H.median_bvh(tris)
    o, d = H.ray_set(unit_tris, n=300, seed=3)  # ray_set's sizes bottom out at 1e-3
    o, d = (o * 1e-25).astype(np.float32).astype(np.float64), d * 1e-25
    got = closest_hit_device(bvh, tris, o, d, device=device)
    ref = brute_force_closest_hit(tris, o, d)
    assert np.isfinite(ref["t"]).mean() > 0.3
    ties = compare_hits(tris, o, d, got, ref, rtol=1e-5)
    assert (ties["lost"] | ties["extra"] | ties["far"]).mean() < 0.01
    assert_bitwise_equal(got, H.twin(bvh, tris, o, d, dtype=np.float32))
    far_o = np.array([[1e20, 0.0, 0.0], [0.0, -3e-25, 0.0]])
    far_d = np.array([[-1.0, 0.0, 0.0], [0.0, 1e-25, 0.0]])
    got = closest_hit_device(bvh, tris, far_o, far_d, device=device)
    assert got["node_visits"][0] == 0 and got["prim"][0] == -1
    assert got["node_visits"][1] >= 1 and got["prim"][1] >= 0  # the same scene, near origin
    assert_bitwise_equal(got, H.twin(bvh, tris, far_o, far_d, dtype=np.float32))


# --------------------------------------------------------------------------- the engine's trees


@pytest.mark.parametrize("name", ["icosphere", "soup", "grid"])
def test_engine_trees_device_twin_brute_force(device: object, name: str) -> None:
    """The same three-way agreement on trees built by ``clbvh.service.engine.build``."""
    build = engine_build()
    tris = H.MESHES[name]()
    result = build(tris, device=device)
    arrays = result.arrays()
    H.check_layout(arrays, len(tris))
    o, d = H.ray_set(tris, n=300, seed=9)
    got = closest_hit_device(result, tris, o, d, device=device)
    mirror = H.twin(arrays, tris, o, d)
    ref = brute_force_closest_hit(tris, o, d)
    np.testing.assert_array_equal(np.isfinite(mirror["t"]), np.isfinite(ref["t"]))
    np.testing.assert_allclose(mirror["t"][np.isfinite(ref["t"])],
                               ref["t"][np.isfinite(ref["t"])], rtol=1e-9)
    compare_hits(tris, o, d, got, ref, rtol=1e-5)
    assert_bitwise_equal(got, H.twin(arrays, tris, o, d, dtype=np.float32))


# --------------------------------------------------------------------------- Embree references


def embree_module() -> object:
    return _load("_clbvh_bench_embree_ctypes", REPO / "bench" / "embree_ctypes.py")


def test_embree_ctypes_matches_embreex_and_brute_force() -> None:
    """The ctypes binding's ray layout is right: the embreex wrapper's hits on the same
    (unshared-vertex) geometry with the same (non-robust) scene flags."""
    pytest.importorskip("embreex")
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    emb = embree_module()
    tris = H.icosphere()
    o, d = H.ray_set(tris, n=200, seed=6)
    vertices = tris.reshape(-1, 3)
    mine = emb.embree_closest_hit(vertices, np.arange(len(vertices)).reshape(-1, 3), o, d,
                                  robust=False)
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene, tris)
    theirs = scene.run(o.astype(np.float32), d.astype(np.float32), output=1)
    hit = theirs["geomID"] >= 0
    theirs = {"t": np.where(hit, theirs["tfar"], np.inf), "prim": np.where(hit, theirs[
        "primID"], -1)}
    # Two Embree scenes over the same triangles (the wrapper may set other flags, so t can
    # differ in the last bits): the same triangles hit at the same t, except on rays
    # grazing an edge (the axis rays through vertices).
    ties = compare_hits(tris, o, d, mine, theirs, rtol=1e-6)
    assert not (ties["lost"] | ties["extra"] | ties["far"])[:200].any()  # the sphere rays
    same = ties["both"] & ~ties["far"] & H.unique_nearest(tris, o, d, mine["t"], rtol=1e-5)
    assert same.sum() > 150
    np.testing.assert_array_equal(mine["prim"][same], theirs["prim"][same])
    # And Embree agrees with the float64 brute force up to grazing ties.
    compare_hits(tris, o, d, mine, brute_force_closest_hit(tris, o, d), rtol=1e-5)


def test_embree_build_seconds() -> None:
    pytest.importorskip("embreex")
    emb = embree_module()
    tris = H.soup(5000)
    vertices = tris.reshape(-1, 3)
    faces = np.arange(len(vertices)).reshape(-1, 3)
    seconds = emb.embree_build_seconds(vertices, faces, repeats=2)
    assert len(seconds) == 2 and all(0 < s < 10 for s in seconds)
    with pytest.raises(ValueError, match="vertex"):
        emb.embree_build_seconds(vertices, faces + len(vertices), repeats=1)


# --------------------------------------------------------------------------- corpus meshes

CORPUS = ["armadillo", "bunny", "dragon_res2", "fandisk", "igea", "igea_loop1", "nefertiti",
          "sponza_dabrovic", "spot", "suzanne", "teapot"]


def corpus_rays(tris: np.ndarray, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """3/4 of the rays from a sphere around the mesh towards random points of its box,
    1/4 starting inside the box in random directions (float32-representable)."""
    rng = np.random.default_rng(seed)
    verts = tris.reshape(-1, 3).astype(np.float64)
    lo, hi = verts.min(0), verts.max(0)
    centre, radius = (lo + hi) / 2, np.linalg.norm(hi - lo)
    k = 3 * n // 4
    u = rng.normal(size=(k, 3))
    o1 = centre + 1.5 * radius * u / np.linalg.norm(u, axis=1, keepdims=True)
    d1 = lo + rng.uniform(size=(k, 3)) * (hi - lo) - o1
    o2 = lo + rng.uniform(size=(n - k, 3)) * (hi - lo)
    d2 = rng.normal(size=(n - k, 3))
    o = np.concatenate([o1, o2]).astype(np.float32).astype(np.float64)
    d = np.concatenate([d1, d2]).astype(np.float32).astype(np.float64)
    return o, d


@pytest.mark.corpus
@pytest.mark.parametrize("name", CORPUS)
def test_corpus_device_matches_embree(device: object, name: str) -> None:
    """Device hits vs Embree 4 (ctypes, robust scene flag) on every corpus mesh: same hit/miss
    up to grazing ties, t within 1e-4 where both hit, and bit-for-bit equal to the float32
    twin. Trees: the engine's when it exists, else the test's median split. 2000 rays per
    mesh (the loading and the tree build dominate; igea_loop1 is the slowest, ~4 s)."""
    pytest.importorskip("embreex")
    import trimesh

    path = H.meshes_dir() / f"{name}.ply"
    if not path.exists():
        pytest.skip(f"corpus mesh {path} not found (set CLBVH_MESHES)")
    mesh = trimesh.load(path, force="mesh", process=False)
    tris = np.ascontiguousarray(mesh.vertices[mesh.faces], dtype=np.float32)
    build = engine_build()
    bvh = build(tris, device=device) if build is not None else H.median_bvh(tris)
    o, d = corpus_rays(tris, 2000, seed=len(tris))
    start = time.perf_counter()
    got = closest_hit_device(bvh, tris, o, d, device=device)
    elapsed = time.perf_counter() - start
    ref = embree_module().embree_closest_hit(mesh.vertices, mesh.faces, o, d, robust=True)
    assert np.isfinite(ref["t"]).mean() > 0.2
    ties = compare_hits(tris, o, d, got, ref, rtol=1e-4)
    assert (ties["lost"] | ties["extra"] | ties["far"]).mean() < 0.005
    same_prim = got["prim"][ties["both"]] == ref["prim"][ties["both"]]
    assert same_prim.mean() > 0.99
    assert elapsed < 20.0
    # The traversal itself: the device is the float32 twin on the same tree, bit for bit.
    assert_bitwise_equal(got, H.twin(arrays_of(bvh), tris, o, d, dtype=np.float32))


def arrays_of(bvh: object) -> dict[str, np.ndarray]:
    return bvh if isinstance(bvh, dict) else bvh.arrays()
