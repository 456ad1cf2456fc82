"""Stress suite: degenerate, extreme and adversarial scenes through the whole engine.

The scenes, the ray sets and the ray-by-ray comparison live in ``bench/stress.py`` (loaded
by path; ``python bench/stress.py`` runs the same list at bigger sizes for
docs/ACCURACY.md). Every scene is built with ``method`` binned and sweep and
``subtree_threshold`` 0 and the default, and each tree is checked for

* the tree invariants (``invariants.check_tree``) and the device's float32 cost sums
  against the float64 recomputation (``stats["sah_cost_relative_error"] <= 1e-5``);
* scaled copies of a mesh: the same SAH cost as at unit scale (within 1e-5);
* the float64 twin of the traversal over the engine's tree against the float64 brute force
  (this checks the tree: a box that culls a hit loses it here, in float64);
* the float32 device ray query against the float64 brute force: every ray the brute force
  hits must hit at the same distance within 1e-5 relative; disagreements are excused only
  when float32 rounding can explain them (``stress.compare_hits``: every triangle involved
  lies within the float32 error bound of the watertight test's edge functions for that ray).

Then: hypothesis-driven random meshes (invariants, cost sums, float64 traversal), inputs
outside meshio's range or non-finite (typed errors, ``drop_invalid``), and determinism
(rebuilds, two fresh processes, two threads building at once on one device).

The bugs this suite found (the ray query's float32 range, hits on zero-area triangles,
concurrent builds on one device) are fixed; docs/ACCURACY.md describes them.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import subprocess
import sys
from functools import cache
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
from clbvh.client.intersect import brute_force_closest_hit
from clbvh.service.engine import build, errors
from clbvh.service.engine.options import BuildOptions
from clbvh.service.engine.result import ARRAY_NAMES, BuildResult
from clbvh.service.input.meshio import MAX_ABS_COORDINATE, load_triangles
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from invariants import assert_same_arrays, check_tree, renamed_to_kept

REPO = Path(__file__).resolve().parents[1]


def _load(name: str, path: Path) -> ModuleType:
    """Import a module by path (bench/ is not a package)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


S = _load("_clbvh_bench_stress", REPO / "bench" / "stress.py")

HAVE_SWEEP = S.have_sweep()
SCENES = {scene.name: scene for scene in S.stress_scenes("test")}
#: (method, subtree_threshold) of the four builds of every scene.
CONFIGS: list[tuple[str, int]] = list(S.CONFIGS)

def config_id(config: tuple[str, int]) -> str:
    return f"{config[0]}-st{config[1]}"


def scene_config_params(names: list[str]) -> list[Any]:
    params = []
    for name in names:
        for config in CONFIGS:
            marks = []
            if config[0] == "sweep" and not HAVE_SWEEP:
                marks.append(pytest.mark.skip(
                    reason="clbvh.service.engine.sweep (the sweep builder) is missing"))
            params.append(pytest.param(name, config, marks=marks,
                                       id=f"{name}-{config_id(config)}"))
    return params


def options_for(config: tuple[str, int]) -> BuildOptions:
    return BuildOptions(method=config[0], subtree_threshold=config[1])  # type: ignore[arg-type]


@cache
def built(name: str, config: tuple[str, int]) -> BuildResult:
    """Each scene and configuration is built once per session."""
    return build(SCENES[name].triangles, options_for(config))


@cache
def rays(name: str) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """(origins, directions, corrected float64 brute-force reference) of a scene."""
    tri = SCENES[name].triangles
    count = S.ray_count(tri.shape[0])
    o, d = S.make_rays(tri, count - count * 2 // 5, count * 2 // 5)
    return o, d, S.correct_reference(tri, o, d, brute_force_closest_hit(tri, o, d))


# ====================================================================== generated scenes


@pytest.mark.parametrize(("name", "config"), scene_config_params(sorted(SCENES)))
def test_invariants_and_cost_sums(name: str, config: tuple[str, int]) -> None:
    tri = SCENES[name].triangles
    result = built(name, config)
    check_tree(result, tri, options_for(config))
    error = result.stats["sah_cost_relative_error"]
    assert 0.0 <= error <= S.COST_RTOL, (
        f"device cost {result.stats['sah_cost_device']!r} vs float64 "
        f"{result.stats['sah_cost']!r}: relative error {error:.3g} > {S.COST_RTOL}")
    for name_ in ("node_min", "node_max"):
        assert np.isfinite(getattr(result, name_)).all(), f"{name_} has Inf/NaN"


SCALED = sorted(name for name, scene in SCENES.items() if scene.same_cost_as)


@pytest.mark.parametrize(("name", "config"), scene_config_params(SCALED))
def test_scaled_copies_cost_the_same(name: str, config: tuple[str, int]) -> None:
    reference = built(SCENES[name].same_cost_as, config).stats["sah_cost"]
    cost = built(name, config).stats["sah_cost"]
    assert np.isfinite(cost)
    assert abs(cost - reference) <= S.SCALE_COST_RTOL * reference, (
        f"{name}: SAH cost {cost!r} vs {reference!r} at unit scale "
        f"(relative {abs(cost - reference) / reference:.3g})")


@pytest.mark.parametrize(("name", "config"), scene_config_params(sorted(SCENES)))
def test_float64_traversal_of_the_tree_equals_brute_force(name: str, config: tuple[str, int]
                                                          ) -> None:
    tri = SCENES[name].triangles
    o, d, ref = rays(name)
    twin = S.twin_traversal(built(name, config), tri, o, d)
    cmp = S.compare_hits(tri, o, d, twin, ref, rtol=S.TWIN_T_RTOL)
    # Hits off their triangle are the zero-area flaw of the triangle test (tested below),
    # not the tree's doing.
    bad = cmp.lost | (cmp.phantom & ~cmp.off_triangle)
    assert not bad.any(), f"{int(bad.sum())} rays differ: {cmp.describe(twin)}"


@pytest.mark.parametrize(("name", "config"), scene_config_params(sorted(SCENES)))
def test_device_rays_match_brute_force(name: str, config: tuple[str, int]) -> None:
    from clbvh.service.engine.raycast import closest_hit_device

    tri = SCENES[name].triangles
    o, d, ref = rays(name)
    got = closest_hit_device(built(name, config), tri, o, d)
    cmp = S.compare_hits(tri, o, d, got, ref)
    assert cmp.failures == 0, (
        f"{int(cmp.lost.sum())} hits lost, {int(cmp.phantom.sum())} false hits "
        f"({int(cmp.off_triangle.sum())} off their triangle) of {cmp.hits}: "
        f"{cmp.describe(got)}")
    # The comparison must have had something to compare, and excuses stay exceptions.
    assert cmp.hits >= SCENES[name].min_hit_fraction * cmp.rays, (
        f"only {cmp.hits} of {cmp.rays} rays hit")
    assert cmp.ambiguous.sum() <= 0.25 * cmp.rays, f"{int(cmp.ambiguous.sum())} ambiguous"


@pytest.mark.parametrize("name", sorted(SCENES))
def test_brute_force_hits_lie_on_their_triangles(name: str) -> None:
    """The float64 reference itself: every hit point on the triangle it names."""
    _, _, ref = rays(name)
    assert not ref["false"].any(), (
        f"{int(ref['false'].sum())} brute-force hits off their triangle, first rays "
        f"{np.flatnonzero(ref['false'])[:5].tolist()}")


def test_the_comparison_flags_real_errors() -> None:
    """The excuses of ``compare_hits`` do not swallow real errors: a culling box, a dropped
    hit, a distance off by 1e-4 and a hit on the wrong triangle are all reported."""
    from clbvh.service.engine.raycast import closest_hit_device

    name = "unit_sphere"
    tri = SCENES[name].triangles
    o, d, ref = rays(name)
    result = built(name, CONFIGS[0])
    good = closest_hit_device(result, tri, o, d)
    assert S.compare_hits(tri, o, d, good, ref).failures == 0

    # A leaf box shrunk to a point culls its triangles: lost in float64 and on the device.
    broken = BuildResult(**{k: np.array(v) for k, v in result.arrays().items()})
    ray = int(np.flatnonzero(np.isfinite(ref["t"]))[0])
    slot = int(np.flatnonzero(result.prim_index == ref["prim"][ray])[0])
    leaves = np.flatnonzero(result.left < 0)
    leaf = int(leaves[(result.first[leaves] <= slot)
                      & (slot < result.first[leaves] + result.count[leaves])][0])
    broken.node_min[leaf] = broken.node_max[leaf] = broken.node_min[leaf] - 10.0
    for query in (S.twin_traversal(broken, tri, o, d), closest_hit_device(broken, tri, o, d)):
        assert S.compare_hits(tri, o, d, query, ref).lost[ray]

    hit = np.flatnonzero(np.isfinite(ref["t"]))[:20]
    dropped = {k: np.array(v) for k, v in good.items()}
    dropped["t"][hit], dropped["prim"][hit] = np.inf, -1
    assert S.compare_hits(tri, o, d, dropped, ref).lost[hit].all()

    for factor, kind in ((1 + 1e-4, "lost"), (1 - 1e-4, "phantom")):
        shifted = {k: np.array(v) for k, v in good.items()}
        shifted["t"][hit] *= factor
        assert getattr(S.compare_hits(tri, o, d, shifted, ref), kind)[hit].all(), kind

    wrong = {k: np.array(v) for k, v in good.items()}
    wrong["prim"][hit] = (wrong["prim"][hit] + len(tri) // 2) % len(tri)
    cmp = S.compare_hits(tri, o, d, wrong, ref)
    assert cmp.off_triangle[hit].all() and cmp.phantom[hit].all()


# ====================================================================== random meshes

_POOL = [0.0, -0.0, 1.0, -1.0, 0.5, 1e-30, -1e-30, 3.0, 2.0**-20, 1e20]
coordinates = st.one_of(
    st.sampled_from(_POOL),  # repeated values: coincident vertices, collinear, flat
    st.floats(-1.0, 1.0, width=32),
    st.floats(-1e30, 1e30),
)


@st.composite
def random_meshes(draw: st.DrawFn) -> np.ndarray:
    count = draw(st.integers(1, 40))
    tri = draw(hnp.arrays(np.float64, (count, 3, 3), elements=coordinates))
    scale = 2.0 ** draw(st.integers(-60, 60))
    shift = draw(st.sampled_from([0.0, 1.0, 1e4, -1e7]))
    with np.errstate(over="ignore"):
        out = np.clip(tri * scale + shift, -MAX_ABS_COORDINATE, MAX_ABS_COORDINATE)
    return out.astype(np.float32)


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(tri=random_meshes(),
       method=st.sampled_from(["binned", "sweep"] if HAVE_SWEEP else ["binned"]),
       subtree_threshold=st.sampled_from([0, 256]),
       max_leaf_size=st.sampled_from([1, 2, 8]))
def test_random_meshes(tri: np.ndarray, method: str, subtree_threshold: int,
                       max_leaf_size: int) -> None:
    options = BuildOptions(method=method,  # type: ignore[arg-type]
                           subtree_threshold=subtree_threshold, max_leaf_size=max_leaf_size)
    loaded = load_triangles(tri)  # every coordinate is in range: meshio accepts it
    result = build(loaded, options)
    check_tree(result, loaded.array, options)
    assert result.stats["sah_cost_relative_error"] <= S.COST_RTOL, result.stats
    o, d = S.make_rays(loaded.array, 12, 8, seed=1)
    ref = S.correct_reference(loaded.array, o, d, brute_force_closest_hit(loaded.array, o, d))
    twin = S.twin_traversal(result, loaded.array, o, d)
    cmp = S.compare_hits(loaded.array, o, d, twin, ref, rtol=S.TWIN_T_RTOL)
    bad = cmp.lost | (cmp.phantom & ~cmp.off_triangle)
    assert not bad.any(), cmp.describe(twin)


# ====================================================================== inputs out of range


def _valid_and_bad(bad_value: float, bad_rows: tuple[int, ...] = (1, 4)) -> np.ndarray:
    tri = S.icosphere(1)[:8].astype(np.float64)
    for row in bad_rows:
        tri[row, 1, 2] = bad_value
    return tri


_INVALID = [
    (2.0**100 * 1.5, errors.CoordinateOutOfRange),
    (-(2.0**101), errors.CoordinateOutOfRange),
    (1e300, errors.CoordinateOutOfRange),  # float64 input: out of range, not infinite
    (np.inf, errors.NonFiniteCoordinates),
    (-np.inf, errors.NonFiniteCoordinates),
    (np.nan, errors.NonFiniteCoordinates),
]


@pytest.mark.parametrize(("value", "error", "source"), [
    (value, error, source) for value, error in _INVALID for source in ("array", "raw", "indexed")
    # raw float32 bytes cannot carry 1e300
    if not (source == "raw" and np.isfinite(value) and abs(value) > 3e38)])
def test_invalid_coordinates_refused_or_dropped(value: float, error: type[Exception],
                                                source: str) -> None:
    tri = _valid_and_bad(value)

    def load(drop: bool) -> Any:
        if source == "array":
            return load_triangles(tri, drop_invalid=drop)
        if source == "raw":
            return load_triangles(tri.astype("<f4").tobytes(), "raw", drop_invalid=drop)
        vertices = tri.reshape(-1, 3)
        return load_triangles((vertices, np.arange(len(vertices)).reshape(-1, 3)),
                              drop_invalid=drop)

    with pytest.raises(error) as info:
        load(False)
    assert info.value.details["triangles"] == [1, 4]
    assert info.value.kind == error.kind

    loaded = load(True)
    assert loaded.dropped == 2 and loaded.count == 6
    assert loaded.kept.tolist() == [0, 2, 3, 5, 6, 7]
    assert np.isfinite(loaded.array).all()
    assert np.array_equal(loaded.array, tri[loaded.kept].astype(np.float32))
    result = build(loaded)
    check_tree(renamed_to_kept(result, loaded.kept), loaded.array)
    assert np.array_equal(np.sort(result.prim_index), loaded.kept)  # source indices
    assert result.stats["dropped_triangles"] == 2


def test_coordinates_at_the_limit_are_accepted() -> None:
    tri = _valid_and_bad(MAX_ABS_COORDINATE, bad_rows=(2,))
    tri[3, 0, 0] = -MAX_ABS_COORDINATE
    loaded = load_triangles(tri)
    assert loaded.dropped == 0 and loaded.count == 8
    result = build(loaded)
    check_tree(result, loaded.array)
    assert result.stats["sah_cost_relative_error"] <= S.COST_RTOL


def test_everything_dropped_is_an_empty_mesh() -> None:
    tri = _valid_and_bad(np.nan, bad_rows=tuple(range(8)))
    with pytest.raises(errors.EmptyMesh):
        load_triangles(tri, drop_invalid=True)


# ====================================================================== determinism

#: Scenes with many ties (coincident triangles, index splits, mixed scales).
DETERMINISM_SCENES = ("coplanar_copies", "identical", "size_span")


def digest(result: BuildResult) -> str:
    h = hashlib.sha256()
    for name in ARRAY_NAMES:
        array = getattr(result, name)
        h.update(f"{name}{array.dtype}{array.shape}".encode())
        h.update(np.ascontiguousarray(array).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("config", [pytest.param(c, id=config_id(c), marks=[] if (
    c[0] != "sweep" or HAVE_SWEEP) else [pytest.mark.skip(reason="no clbvh.service.engine.sweep")])
    for c in CONFIGS])
def test_rebuilds_are_byte_identical(config: tuple[str, int]) -> None:
    for name in DETERMINISM_SCENES:
        again = build(SCENES[name].triangles, options_for(config))
        assert_same_arrays(built(name, config), again)


_CHILD = """
import hashlib, importlib.util, json, sys
import numpy as np
from clbvh.service.engine import build
from clbvh.service.engine.options import BuildOptions
from clbvh.service.engine.result import ARRAY_NAMES
spec = importlib.util.spec_from_file_location("stress", sys.argv[1])
stress = importlib.util.module_from_spec(spec); sys.modules["stress"] = stress
spec.loader.exec_module(stress)
scenes = {s.name: s for s in stress.stress_scenes("test")}
out = {}
for name, method, threshold in json.loads(sys.argv[2]):
    r = build(scenes[name].triangles, BuildOptions(method=method, subtree_threshold=threshold))
    h = hashlib.sha256()
    for a in ARRAY_NAMES:
        x = getattr(r, a)
        h.update(f"{a}{x.dtype}{x.shape}".encode()); h.update(np.ascontiguousarray(x).tobytes())
    out[f"{name}/{method}/{threshold}"] = h.hexdigest()
print(json.dumps(out))
"""


def test_fresh_processes_build_byte_identical_trees() -> None:
    jobs = [(name, method, threshold) for name in DETERMINISM_SCENES
            for method, threshold in CONFIGS if method != "sweep" or HAVE_SWEEP]
    args = [sys.executable, "-c", _CHILD, str(REPO / "bench" / "stress.py"), json.dumps(jobs)]
    children = [subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True, cwd=REPO) for _ in range(2)]
    outputs = []
    for child in children:
        stdout, stderr = child.communicate(timeout=300)
        assert child.returncode == 0, stderr[-2000:]
        outputs.append(json.loads(stdout.strip().splitlines()[-1]))
    here = {f"{n}/{m}/{t}": digest(built(n, (m, t))) for n, m, t in jobs}
    assert outputs[0] == outputs[1] == here


_RACE = """
import hashlib, importlib.util, json, sys, threading
from clbvh.service.engine.device import default_device
from clbvh.service.engine import build
from clbvh.service.engine.options import BuildOptions
from clbvh.service.engine.result import ARRAY_NAMES
spec = importlib.util.spec_from_file_location("stress", sys.argv[1])
stress = importlib.util.module_from_spec(spec); sys.modules["stress"] = stress
spec.loader.exec_module(stress)
scenes = {s.name: s for s in stress.stress_scenes("test")}
meshes = [scenes["size_span"].triangles, scenes["coplanar_copies"].triangles] * 2
options = BuildOptions(method=sys.argv[2])
device = default_device()

def digest(r):
    h = hashlib.sha256()
    for a in ARRAY_NAMES:
        h.update(getattr(r, a).tobytes())
    return h.hexdigest()

expected = [digest(build(m, options, device)) for m in meshes]
# Switch threads every microsecond: interleavings a loaded machine produces now and then
# happen in every round.
sys.setswitchinterval(1e-6)
mismatches, errors = 0, []
for _ in range(int(sys.argv[3])):
    barrier = threading.Barrier(len(meshes))
    got = {}

    def work(i):
        try:
            barrier.wait()
            got[i] = digest(build(meshes[i], options, device))
        except Exception as exc:
            errors.append(repr(exc))

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(meshes))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    mismatches += sum(got.get(i) != expected[i] for i in range(len(meshes)))
print(json.dumps({"mismatches": mismatches, "errors": errors[:3]}))
"""


@pytest.mark.parametrize("method", ["binned", pytest.param("sweep", marks=[] if HAVE_SWEEP else [
    pytest.mark.skip(reason="no clbvh.service.engine.sweep")])])
def test_threads_building_at_once_on_one_device(method: str) -> None:
    """Four threads (two per mesh) build at once on the default device, 20 rounds, in a
    child process (a race can crash it); every tree must equal the serial build. With
    kernel objects shared between threads (before 4351296) this crashed in every run."""
    child = subprocess.run([sys.executable, "-c", _RACE, str(REPO / "bench" / "stress.py"),
                            method, "20"], capture_output=True, text=True, timeout=300,
                           cwd=REPO)
    assert child.returncode == 0, f"exit {child.returncode}: {child.stderr[-500:]}"
    report = json.loads(child.stdout.strip().splitlines()[-1])
    assert report == {"mismatches": 0, "errors": []}, report
