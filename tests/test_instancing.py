"""Instanced scenes (service/instancing.py, client/instanced.py, the "inst" container of
docs/FORMAT.md): two levels give the flattened mesh's hits, conservative world boxes, an
exact wire round trip, refused corruption, and the service end to end (once, through a real
``clbvh serve`` on 127.0.0.1)."""

from __future__ import annotations

import io
import json
import struct
import tempfile
import zlib
from fractions import Fraction
from pathlib import Path

import httpx
import numpy as np
import pytest
import trimesh
from clbvh.client import BVH, Client, FormatError, wire
from clbvh.client.instanced import InstancedBVH as ClientInstancedBVH
from clbvh.client.intersect import brute_force_closest_hit
from clbvh.service.engine.errors import NonFiniteCoordinates, OptionError
from clbvh.service.engine.options import BuildOptions
from clbvh.service.input.meshio import load_triangles
from clbvh.service.input.scenes import (
    InstancedBVH,
    SceneInstances,
    box_triangles,
    build_instanced,
    keep_instanced,
    scene_instances,
    world_boxes,
)
from invariants import assert_same_arrays, check_tree
from test_service import running_server

SPHERES, BOXES = 50, 20

# ------------------------------------------------------------------------------ scenes


def _placement(rng: np.random.Generator, spread: float = 20.0) -> np.ndarray:
    """A random rotation, per-axis scale in [0.4, 2.5] (sometimes mirrored), translation."""
    matrix = trimesh.transformations.random_rotation_matrix(rng.random(3))
    scale = rng.uniform(0.4, 2.5, 3)
    if rng.random() < 0.2:
        scale[0] = -scale[0]
    matrix[:3, :3] = matrix[:3, :3] @ np.diag(scale)
    matrix[:3, 3] = rng.uniform(-spread, spread, 3)
    return matrix


def instanced_scene(spheres: int = SPHERES, boxes: int = BOXES, seed: int = 7
                    ) -> trimesh.Scene:
    """``spheres`` placements of one icosphere and ``boxes`` of one box, sharing geometry."""
    rng = np.random.default_rng(seed)
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.icosphere(subdivisions=2), geom_name="sphere",
                       node_name="sphere0", transform=_placement(rng))
    scene.add_geometry(trimesh.creation.box(), geom_name="box", node_name="box0",
                       transform=_placement(rng))
    for name, count in (("sphere", spheres), ("box", boxes)):
        for i in range(1, count):
            scene.graph.update(frame_to=f"{name}{i}", frame_from=scene.graph.base_frame,
                               geometry=name, matrix=_placement(rng))
    return scene


def glb_bytes(scene: trimesh.Scene) -> bytes:
    return scene.export(file_type="glb")


def read_back(glb: bytes) -> trimesh.Scene:
    return trimesh.load_scene(io.BytesIO(glb), file_type="glb", process=False)


@pytest.fixture(scope="module")
def glb() -> bytes:
    return glb_bytes(instanced_scene())


@pytest.fixture(scope="module")
def built(glb: bytes) -> InstancedBVH:
    return build_instanced(glb, format="glb")


@pytest.fixture(scope="module")
def flat(glb: bytes) -> np.ndarray:
    """The flattened scene exactly as every non-instanced path builds it."""
    return load_triangles(glb, "glb").array


# ------------------------------------------------------------------------------ the scene


def test_scene_has_one_mesh_per_geometry_and_instances_in_flattening_order(glb, flat):
    instances = scene_instances(glb, "glb")
    assert instances.instance_count == SPHERES + BOXES
    assert len(instances.meshes) == 2 and instances.repeated
    assert sorted(n[0] for n in instances.names) == ["box", "sphere"]
    assert instances.triangles_stored == 320 + 12
    assert instances.triangles_total == flat.shape[0] == SPHERES * 320 + BOXES * 12
    # Instance k is the k-th block of the flattened mesh: same triangles, transformed as
    # meshio transforms them (float64, then float32).
    offset = 0
    for k in range(instances.instance_count):
        mesh = instances.meshes[int(instances.mesh_of[k])].array.astype(np.float64)
        matrix = instances.transforms[k]
        world = (mesh @ matrix[:3, :3].T + matrix[:3, 3]).astype(np.float32)
        block = flat[offset: offset + mesh.shape[0]]
        assert np.array_equal(world, block), f"instance {k} is not flattened block {k}"
        offset += mesh.shape[0]
    assert offset == flat.shape[0]


def test_auto_keeps_only_repeated_geometry():
    repeated = scene_instances(glb_bytes(instanced_scene(3, 2)), "glb")
    single = scene_instances(glb_bytes(instanced_scene(1, 1)), "glb")
    assert repeated.repeated and not single.repeated
    assert keep_instanced("auto", repeated) and not keep_instanced("auto", single)
    assert keep_instanced("keep", single) and not keep_instanced("flatten", repeated)
    with pytest.raises(OptionError, match="instancing"):
        keep_instanced("bake", single)
    with pytest.raises(OptionError, match="dedupe"):
        scene_instances(glb_bytes(instanced_scene(1, 1)), "glb", dedupe="hash")


def test_dedupe_by_content_merges_equal_meshes_under_different_names():
    scene = trimesh.Scene()
    box = trimesh.creation.box()
    scene.add_geometry(box, geom_name="a", node_name="a0")
    scene.add_geometry(box.copy(), geom_name="b", node_name="b0",
                       transform=trimesh.transformations.translation_matrix([3, 0, 0]))
    scene.add_geometry(trimesh.creation.icosphere(1), geom_name="c", node_name="c0")
    data = glb_bytes(scene)
    by_name = scene_instances(data, "glb")
    by_content = scene_instances(data, "glb", dedupe="content")
    assert len(by_name.meshes) == 3 and not by_name.repeated
    assert len(by_content.meshes) == 2 and by_content.repeated
    assert sorted(map(sorted, by_content.names)) == [["a", "b"], ["c"]]
    shared = by_content.names.index(sorted(by_content.names, key=len)[-1])
    assert sorted(by_content.mesh_of.tolist()) == sorted([shared, shared, 1 - shared])


# ------------------------------------------------------------------------------ boxes


def test_world_boxes_contain_every_transformed_vertex(built, glb, flat):
    instances = scene_instances(glb, "glb")
    records = built.instances
    lo, hi = records["min"], records["max"]
    offset = 0
    for k in range(instances.instance_count):
        mesh = instances.meshes[int(instances.mesh_of[k])].array.reshape(-1, 3)
        count = mesh.shape[0] // 3
        matrix = instances.transforms[k]
        world64 = mesh.astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
        stored = records["transform"][k].astype(np.float64)
        traced64 = mesh.astype(np.float64) @ stored[:, :3].T + stored[:, 3]
        flat_vertices = flat[offset: offset + count].reshape(-1, 3)
        offset += count
        for what, points in (("float64 transform", world64),
                             ("stored float32 transform", traced64)):
            assert (points >= lo[k].astype(np.float64)).all(), f"{what}: below instance {k}"
            assert (points <= hi[k].astype(np.float64)).all(), f"{what}: above instance {k}"
        assert (flat_vertices >= lo[k]).all() and (flat_vertices <= hi[k]).all(), \
            f"a flattened vertex of instance {k} is outside its world box"
        # Conservative, not loose: within a few float32 ulps of the box of the BLAS root
        # box's transformed corners.
        root = built.blas[int(instances.mesh_of[k])]
        bits = ((np.arange(8)[:, None] >> np.arange(3)) & 1).astype(bool)
        corners = np.where(bits, root.node_max[0], root.node_min[0]).astype(np.float64)
        images = np.concatenate([corners @ matrix[:3, :3].T + matrix[:3, 3],
                                 corners @ stored[:, :3].T + stored[:, 3]])
        exact_lo, exact_hi = images.min(axis=0), images.max(axis=0)
        ulps = np.spacing(np.maximum(np.abs(exact_lo), np.abs(exact_hi)).astype(np.float32))
        slack = 8 * ulps + 1e-6 * np.abs(matrix[:3, :3]).sum(axis=1)
        assert (exact_lo - lo[k] <= slack).all() and (hi[k] - exact_hi <= slack).all()


def test_world_boxes_are_conservative_in_exact_arithmetic_under_cancellation():
    """Big translations cancelled by big rotated coordinates: the float64 corners are off by
    far more than a float32 ulp of the (small) result; the margin must cover it."""
    rng = np.random.default_rng(3)
    count = 40
    lo = rng.uniform(-1e4, 0, (count, 3)).astype(np.float32)
    hi = (lo + rng.uniform(0, 1e4, (count, 3))).astype(np.float32)
    transforms = np.stack([_placement(rng) for _ in range(count)])
    bits = ((np.arange(8)[:, None] >> np.arange(3)) & 1).astype(bool)
    corners = np.where(bits[None], hi[:, None].astype(np.float64), lo[:, None])
    images = np.einsum("kij,kcj->kci", transforms[:, :3, :3], corners)
    # Translate so the box's lower world corner lands near 0: the lower bound is a sum of
    # terms of about 1e4 cancelling to about 1e-7, far below their float64 rounding error.
    transforms[:, :3, 3] = -images.min(axis=1) + rng.uniform(-1e-7, 1e-7, (count, 3))
    wlo, whi = world_boxes(lo, hi, transforms)
    assert wlo.dtype == whi.dtype == np.float32
    for k in range(count):
        for corner in range(8):
            point = [Fraction(float(hi[k, a] if corner >> a & 1 else lo[k, a]))
                     for a in range(3)]
            for i in range(3):
                exact = sum(Fraction(float(transforms[k, i, j])) * point[j]
                            for j in range(3)) + Fraction(float(transforms[k, i, 3]))
                assert Fraction(float(wlo[k, i])) <= exact <= Fraction(float(whi[k, i])), \
                    (k, corner, i)


def test_box_triangles_have_exactly_the_boxes_as_vertex_bounds(built):
    lo, hi = built.instances["min"], built.instances["max"]
    triangles = box_triangles(lo, hi)
    assert triangles.shape == (len(lo), 3, 3) and triangles.dtype == np.float32
    assert np.array_equal(triangles.min(axis=1), lo)
    assert np.array_equal(triangles.max(axis=1), hi)


def test_every_tree_passes_the_invariants(built, glb):
    instances = scene_instances(glb, "glb")
    for tree, mesh in zip(built.blas, instances.meshes, strict=True):
        check_tree(tree, mesh.array)
    # The TLAS is a plain engine tree over the box triangles; its leaves hold instances.
    check_tree(built.tlas, box_triangles(built.instances["min"], built.instances["max"]))
    assert sorted(built.tlas.prim_index.tolist()) == list(range(SPHERES + BOXES))


def test_statistics(built, flat):
    stats = built.stats
    assert stats["instance_count"] == SPHERES + BOXES and stats["blas_count"] == 2
    assert stats["triangles_total"] == flat.shape[0]
    assert stats["triangles_stored"] == 332
    assert stats["tlas_sah_cost"] == built.tlas.stats["sah_cost"]
    # The TLAS weighs an instance as what entering it costs, not as one triangle: two box
    # tests, then its BLAS's cost times P(a ray through its world box enters the BLAS
    # root's image, a parallelepiped) = SA(parallelepiped) / SA(world box).
    records, c_trav = built.instances, 0.5
    per = []
    for k in range(len(records)):
        tree = built.blas[int(records["blas"][k])]
        edges = records["transform"][k][:, :3].astype(np.float64) * \
            (tree.node_max[0] - tree.node_min[0]).astype(np.float64)
        a, b, c = edges.T
        image = sum(np.linalg.norm(np.cross(u, v)) for u, v in ((a, b), (b, c), (c, a)))
        d = records["max"][k].astype(np.float64) - records["min"][k]
        box = d[0] * d[1] + d[1] * d[2] + d[2] * d[0]
        assert 0 < image <= box * (1 + 1e-6)
        per.append(2 * c_trav + image / box * tree.stats["sah_cost"])
    assert stats["tlas_c_isect"] == pytest.approx(np.mean(per), rel=1e-5)
    assert stats["tlas_c_isect"] > 5 * c_trav
    assert built.tlas.stats["options"]["c_isect"] == stats["tlas_c_isect"]
    assert [b["instances"] for b in stats["blas"]] == [
        int((built.instances["blas"] == j).sum()) for j in range(2)]
    assert stats["sah_cost"] > 0 and len(stats["instance_nodes"]) == SPHERES + BOXES


def test_two_level_cost_of_one_instance_is_two_box_tests_plus_its_blas():
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.icosphere(subdivisions=2), geom_name="s",
                       node_name="s0")
    result = build_instanced(scene)
    assert result.tlas.node_count == 1
    # One leaf whose box is the BLAS root box, widened by the rounding margin (an ulp).
    lo, hi = result.instances["min"][0], result.instances["max"][0]
    root_lo, root_hi = result.blas[0].node_min[0], result.blas[0].node_max[0]
    assert (lo <= root_lo).all() and (hi >= root_hi).all()
    assert (lo >= np.nextafter(np.nextafter(root_lo, -np.inf), -np.inf)).all()
    assert (hi <= np.nextafter(np.nextafter(root_hi, np.inf), np.inf)).all()
    expected = 2 * 0.5 + result.blas[0].stats["sah_cost"]
    assert result.stats["sah_cost"] == pytest.approx(expected, rel=1e-5)
    # Rotated by 45 degrees about z, its world box grows while the sphere does not: the
    # root's image covers a smaller share of the box, so the BLAS cost weighs less.
    rotated = trimesh.Scene()
    rotated.add_geometry(trimesh.creation.icosphere(subdivisions=2), geom_name="s",
                         node_name="s0", transform=trimesh.transformations.rotation_matrix(
                             np.pi / 4, [0, 0, 1]))
    turned = build_instanced(rotated)
    assert turned.stats["sah_cost"] < expected


# ------------------------------------------------------------------------------ hits


def _rays(lo: np.ndarray, hi: np.ndarray, aimed: int, scattered: int, seed: int = 11
          ) -> tuple[np.ndarray, np.ndarray]:
    """Rays from a sphere around the scene: ``aimed`` toward points near instance centres
    (mostly hits), ``scattered`` toward random points of the scene box (many misses)."""
    rng = np.random.default_rng(seed)
    scene_lo, scene_hi = lo.min(axis=0).astype(np.float64), hi.max(axis=0).astype(np.float64)
    centre, radius = 0.5 * (scene_lo + scene_hi), float(np.linalg.norm(scene_hi - scene_lo))
    n = aimed + scattered
    unit = rng.standard_normal((n, 3))
    origins = centre + radius * unit / np.linalg.norm(unit, axis=1)[:, None]
    pick = rng.integers(0, lo.shape[0], aimed)
    box_centre = 0.5 * (lo[pick].astype(np.float64) + hi[pick])
    half = 0.5 * (hi[pick].astype(np.float64) - lo[pick])
    targets = np.concatenate([box_centre + rng.uniform(-0.6, 0.6, (aimed, 3)) * half,
                              rng.uniform(scene_lo, scene_hi, (scattered, 3))])
    directions = targets - origins
    return origins, directions / np.linalg.norm(directions, axis=1)[:, None]


def _blocks(instances: SceneInstances) -> np.ndarray:
    counts = np.array([instances.meshes[int(m)].count for m in instances.mesh_of])
    return np.cumsum(counts) - counts


def test_two_level_hits_equal_the_flattened_brute_force(built, glb, flat):
    instances = scene_instances(glb, "glb")
    client = ClientInstancedBVH.from_bytes(built.to_bytes())
    origins, directions = _rays(built.instances["min"], built.instances["max"], 300, 100)
    two_level = client.intersect(origins, directions, [m.array for m in instances.meshes])
    brute = brute_force_closest_hit(flat, origins, directions)

    hit = brute["prim"] >= 0
    assert 150 <= hit.sum() <= len(hit) - 40, "the rays must both hit and miss"
    assert np.array_equal(two_level["instance"] >= 0, hit), "hit/miss differ"
    assert np.array_equal(two_level["prim"] >= 0, hit)
    t_flat, t_two = brute["t"][hit], two_level["t"][hit]
    assert np.all(np.abs(t_two - t_flat) <= 1e-5 * t_flat), \
        f"t differs by up to {np.max(np.abs(t_two - t_flat) / t_flat):.3g} relative"
    assert np.all(np.isinf(two_level["t"][~hit]))

    offsets = _blocks(instances)
    flat_instance = np.searchsorted(offsets, brute["prim"][hit], side="right") - 1
    flat_triangle = brute["prim"][hit] - offsets[flat_instance]
    same = (flat_instance == two_level["instance"][hit]) & \
        (flat_triangle == two_level["prim"][hit])
    assert same.mean() > 0.97, f"only {same.mean():.1%} name the same (instance, triangle)"
    # Where they differ the hit is not unique: the two-level answer's triangle is hit at
    # the same distance in the flattened mesh (a shared edge or vertex).
    for ray in np.flatnonzero(hit)[~same]:
        inst, prim = int(two_level["instance"][ray]), int(two_level["prim"][ray])
        other = brute_force_closest_hit(flat[offsets[inst] + prim][None],
                                        origins[ray][None], directions[ray][None])
        assert abs(other["t"][0] - brute["t"][ray]) <= 1e-5 * brute["t"][ray], ray
    # The TLAS prunes: far fewer triangle tests than a brute force, on average.
    assert two_level["tri_tests"].mean() < 0.05 * flat.shape[0]


def test_singular_instances_are_baked_and_still_hit():
    """A zero scale squashes a sphere into a disc: no inverse, so it is baked into world
    space as its own BLAS, and rays still hit the disc as in the flattened mesh."""
    scene = trimesh.Scene()
    sphere = trimesh.creation.icosphere(subdivisions=1)
    scene.add_geometry(sphere, geom_name="s", node_name="s0")
    squash = np.diag([3.0, 3.0, 0.0, 1.0])
    squash[:3, 3] = (10.0, 0.0, 0.0)
    scene.graph.update(frame_to="s1", frame_from=scene.graph.base_frame, geometry="s",
                       matrix=squash)
    scene.graph.update(frame_to="s2", frame_from=scene.graph.base_frame, geometry="s",
                       matrix=trimesh.transformations.translation_matrix([-5, 0, 0]))
    data = glb_bytes(scene)
    instances = scene_instances(data, "glb")
    assert instances.baked.count(True) == 1 and len(instances.meshes) == 2
    result = build_instanced(instances)
    assert result.stats["baked_instances"] == 1
    flat = load_triangles(data, "glb").array
    grid = np.stack(np.meshgrid(np.linspace(6.5, 13.5, 9), np.linspace(-3.5, 3.5, 9)),
                    -1).reshape(-1, 2)
    origins = np.column_stack([grid, np.full(len(grid), 5.0)])
    directions = np.tile([0.0, 0.0, -1.0], (len(grid), 1))
    client = ClientInstancedBVH.from_bytes(result.to_bytes())
    hits = client.intersect(origins, directions, [m.array for m in instances.meshes])
    brute = brute_force_closest_hit(flat, origins, directions)
    assert (brute["prim"] >= 0).sum() > 20
    assert np.array_equal(hits["instance"] >= 0, brute["prim"] >= 0)
    assert np.allclose(hits["t"][brute["prim"] >= 0], brute["t"][brute["prim"] >= 0],
                       rtol=1e-6)


def test_invalid_triangles_are_refused_or_dropped_with_source_indices():
    vertices = trimesh.creation.box().vertices.copy()
    faces = trimesh.creation.box().faces
    vertices[0] = np.nan
    bad = trimesh.Trimesh(vertices, faces, process=False)
    scene = trimesh.Scene()
    scene.add_geometry(bad, geom_name="bad", node_name="b0")
    scene.graph.update(frame_to="b1", frame_from=scene.graph.base_frame, geometry="bad",
                       matrix=trimesh.transformations.translation_matrix([4, 0, 0]))
    with pytest.raises(NonFiniteCoordinates, match="geometry 'bad'"):
        scene_instances(scene)
    result = build_instanced(scene, BuildOptions(drop_invalid=True))
    kept = np.flatnonzero(~(faces == 0).any(axis=1))
    assert result.blas_triangle_counts == [12]
    assert sorted(result.blas[0].prim_index.tolist()) == kept.tolist()
    assert result.stats["dropped_triangles"] == 12 - kept.size
    decoded = ClientInstancedBVH.from_bytes(result.to_bytes())
    assert decoded.blas[0].triangle_count == 12


# ------------------------------------------------------------------------------ wire


def test_wire_round_trip_is_byte_identical_and_zero_copy(built):
    blob = built.to_bytes()
    assert wire.peek_layout(blob) == wire.LAYOUT_INSTANCED
    decoded = ClientInstancedBVH.from_bytes(blob)
    assert decoded.to_bytes() == blob
    assert decoded.instance_count == SPHERES + BOXES and decoded.blas_count == 2
    assert_same_arrays(decoded.tlas, built.tlas)
    for mine, theirs in zip(decoded.blas, built.blas, strict=True):
        assert_same_arrays(mine, theirs)
    assert decoded.instances.tobytes() == built.instances.tobytes()
    assert decoded.stats == json.loads(json.dumps(built.stats))
    raw = np.frombuffer(blob, np.uint8)
    for view in (decoded.instances, decoded.tlas.prim_index, decoded.blas[0].prim_index,
                 decoded.blas[1].node_min):
        assert np.shares_memory(view, raw), "decoding copied a section"
    # Sections start on 16-byte boundaries.
    address = raw.ctypes.data
    for view in (decoded.instances, decoded.tlas.prim_index, decoded.blas[1].prim_index):
        assert (view.ctypes.data - address) % 16 == 0


def test_container_sections_sit_at_the_documented_offsets(built):
    blob = built.to_bytes()
    magic, version, bom, _, layout, blas, count, _, _, stats_length, total, _ = \
        struct.unpack_from("<8sH2sI8sIIIIQQQ", blob, 0)
    assert (magic, version, bom, layout) == (wire.MAGIC, wire.FORMAT_VERSION, b"\xff\xfe",
                                             b"inst\0\0\0\0")
    assert (blas, count, total) == (2, SPHERES + BOXES, len(blob))
    instances_at = (64 + stats_length + 15) // 16 * 16
    directory_at = instances_at + 128 * count
    lengths = struct.unpack_from(f"<{blas + 1}Q", blob, directory_at)
    at = (directory_at + 8 * (blas + 1) + 15) // 16 * 16
    tlas = BVH.from_bytes(blob[at: at + lengths[0]])
    assert_same_arrays(tlas, built.tlas)
    for j in range(blas):
        at = (at + lengths[j] + 15) // 16 * 16
        assert_same_arrays(BVH.from_bytes(blob[at: at + lengths[j + 1]]), built.blas[j])
    assert at + lengths[-1] + 4 == len(blob)
    assert struct.unpack_from("<I", blob, len(blob) - 4)[0] == zlib.crc32(blob[:-4])
    record = np.frombuffer(blob, wire.INSTANCE_DTYPE, 1, instances_at)[0]
    assert record["blas"] == built.instances["blas"][0]


def _with_crc(data: bytearray) -> bytes:
    data[-4:] = struct.pack("<I", zlib.crc32(bytes(data[:-4])))
    return bytes(data)


def _instances_at(blob: bytes) -> int:
    stats_length = struct.unpack_from("<Q", blob, 40)[0]
    return (64 + stats_length + 15) // 16 * 16


def test_corrupted_containers_are_refused(built):
    blob = built.to_bytes()
    # Any flipped byte, anywhere (sampled: header, stats, records, directory, blobs, CRC).
    rng = np.random.default_rng(5)
    for offset in sorted({*range(0, 64), *rng.integers(64, len(blob), 300).tolist(),
                          len(blob) - 1}):
        damaged = bytearray(blob)
        damaged[offset] ^= 0x40
        with pytest.raises(FormatError):
            wire.decode_instanced(bytes(damaged))
    for cut in (0, 10, 63, 64, len(blob) // 2, len(blob) - 1):
        with pytest.raises(FormatError, match="truncated"):
            wire.decode_instanced(blob[:cut])
    with pytest.raises(FormatError, match="trailing"):
        wire.decode_instanced(blob + b"\0")
    with pytest.raises(FormatError, match="instanced"):
        wire.decode(blob)  # a bvh2 reader names what it was given
    with pytest.raises(FormatError, match="bvh2"):
        wire.decode_instanced(wire.encode(built.blas[0].arrays(), {},
                                          triangle_count=built.blas_triangle_counts[0]))


def _patched_record(blob: bytes, field: str, value: object, index: int = 0) -> bytes:
    data = bytearray(blob)
    records = np.frombuffer(data, wire.INSTANCE_DTYPE, SPHERES + BOXES, _instances_at(blob))
    records[field][index] = value
    return _with_crc(data)


@pytest.mark.parametrize(("field", "value", "message"), [
    ("blas", 2, "outside"),
    ("blas", -1, "outside"),
    ("reserved", 1, "reserved"),
    ("min", [np.nan, 0, 0], "non-finite"),
    ("inverse", np.full((3, 4), np.inf), "non-finite"),
    ("max", [-1e30, -1e30, -1e30], "min > max"),
    ("min", [-1e30, -1e30, -1e30], "not inside its TLAS leaf"),
])
def test_structural_damage_behind_a_valid_checksum_is_refused(built, field, value, message):
    with pytest.raises(FormatError, match=message):
        wire.decode_instanced(_patched_record(built.to_bytes(), field, value))


def test_unused_blas_and_a_tlas_over_other_primitives_are_refused(built):
    records = built.instances.copy()
    records["blas"] = 0
    tlas = wire.encode(built.tlas.arrays(), {}, triangle_count=SPHERES + BOXES)
    blas = [wire.encode(b.arrays(), {}, triangle_count=n)
            for b, n in zip(built.blas, built.blas_triangle_counts, strict=True)]
    with pytest.raises(FormatError, match="used by no instance"):
        wire.encode_instanced(tlas, blas, records)
    with pytest.raises(FormatError, match="instances"):
        wire.encode_instanced(tlas, blas, built.instances[:-1])
    with pytest.raises(FormatError, match="INSTANCE_DTYPE"):
        wire.encode_instanced(tlas, blas, np.zeros(SPHERES + BOXES))
    assert wire.decode_instanced(wire.encode_instanced(tlas, blas, built.instances))


def test_save_load_and_npz(built, tmp_path: Path):
    decoded = ClientInstancedBVH.from_bytes(built.to_bytes())
    decoded.save(tmp_path / "scene.clbvh")
    again = ClientInstancedBVH.load(tmp_path / "scene.clbvh")
    assert again.to_bytes() == decoded.to_bytes()
    decoded.to_npz(tmp_path / "scene.npz")
    with np.load(tmp_path / "scene.npz") as npz:
        assert np.array_equal(npz["instance_blas"], built.instances["blas"])
        assert np.array_equal(npz["blas1_prim_index"], built.blas[1].prim_index)
        assert json.loads(str(npz["stats"]))["instance_count"] == SPHERES + BOXES


# ------------------------------------------------------------------------------ service


def test_service_end_to_end(built, glb, flat):
    with running_server() as server, httpx.Client(base_url=server.url, timeout=120.0) as http:
        url = server.url
        def post(body: bytes, accept: str | None = None, **params: str) -> httpx.Response:
            headers = {"Content-Type": "model/gltf-binary"}
            if accept is not None:
                headers["Accept"] = accept
            return http.post("/v1/bvh", content=body, params=params, headers=headers)

        kept = post(glb, wire.INSTANCED_MEDIA_TYPE, instancing="keep")
        assert kept.status_code == 200, kept.text
        assert kept.headers["content-type"] == wire.INSTANCED_MEDIA_TYPE
        remote = ClientInstancedBVH.from_bytes(kept.content)
        # The same trees as the local build (the engine is deterministic across processes).
        assert_same_arrays(remote.tlas, built.tlas)
        for mine, theirs in zip(remote.blas, built.blas, strict=True):
            assert_same_arrays(mine, theirs)
        assert remote.instances.tobytes() == built.instances.tobytes()
        assert remote.stats["instancing"] == "keep"

        # auto (the default) keeps repeated geometry for a client that accepts it …
        auto = post(glb, f"{wire.INSTANCED_MEDIA_TYPE}, {wire.BVH_MEDIA_TYPE};q=0.5")
        assert auto.headers["content-type"] == wire.INSTANCED_MEDIA_TYPE
        # … and flattens for one that asks for bvh2 only (clbvh.client's Accept).
        for response in (post(glb, wire.BVH_MEDIA_TYPE),
                         post(glb, wire.INSTANCED_MEDIA_TYPE, instancing="flatten")):
            assert response.status_code == 200, response.text
            assert response.headers["content-type"] == wire.BVH_MEDIA_TYPE
            flattened = BVH.from_bytes(response.content)
            assert flattened.triangle_count == flat.shape[0]
            check_tree(flattened, flat)

        # keep for a non-scene input: the usual bvh2 blob.
        raw = http.post("/v1/bvh", content=wire.triangles_to_bytes(flat[:500]),
                        params={"instancing": "keep"},
                        headers={"Content-Type": wire.TRIANGLES_MEDIA_TYPE})
        assert raw.headers["content-type"] == wire.BVH_MEDIA_TYPE
        assert BVH.from_bytes(raw.content).triangle_count == 500

        stats = post(glb, None, instancing="keep", stats_only="true")
        assert stats.status_code == 200
        body = stats.json()
        assert body["layout"] == "instanced" and body["instance_count"] == SPHERES + BOXES
        assert body["triangles_total"] == flat.shape[0]

        # clbvh.client asks for the two-level container when instancing is requested.
        glb_file = Path(tempfile.mkdtemp()) / "scene.glb"
        glb_file.write_bytes(glb)
        with Client(url, timeout=120.0) as client:
            via_client = client.build(glb_file, instancing="keep")
            assert isinstance(via_client, ClientInstancedBVH)
            assert_same_arrays(via_client.tlas, built.tlas)
            assert isinstance(client.build(glb_file, instancing="flatten"), BVH)

        refused = post(glb, wire.BVH_MEDIA_TYPE, instancing="keep")
        assert refused.status_code == 406, refused.text
        bad = post(glb, None, instancing="sometimes")
        assert bad.status_code == 422 and bad.json()["option"] == "instancing"
        assert http.get("/health").status_code == 200
