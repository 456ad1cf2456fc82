"""meshio: every source and format to validated triangles, every bad input to its typed error.

Files are written with trimesh itself (to bytes), so a round trip checks that we read
exactly what a standard writer wrote, in file order, with ``process=False`` semantics.
"""

from __future__ import annotations

import io
import json
import time

import numpy as np
import pytest
import trimesh
from clbvh.service.engine import errors
from clbvh.service.input.meshio import (
    FORMATS,
    MAX_ABS_COORDINATE,
    MAX_REPORTED,
    Triangles,
    load_triangles,
    sniff_format,
)
from conftest import random_soup
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st


def _mesh() -> trimesh.Trimesh:
    """An icosphere whose coordinates are exactly float32 (so text formats round-trip)."""
    mesh = trimesh.creation.icosphere(subdivisions=2)
    vertices = mesh.vertices.astype(np.float32).astype(np.float64)
    return trimesh.Trimesh(vertices=vertices, faces=mesh.faces, process=False)


def _expected(mesh: trimesh.Trimesh) -> np.ndarray:
    return mesh.vertices[mesh.faces].astype(np.float32)


def _export(mesh: trimesh.Trimesh | trimesh.Scene, file_type: str, **kwargs: object) -> bytes:
    data = mesh.export(file_type=file_type, **kwargs)
    return data.encode() if isinstance(data, str) else data


def _ply_text(vertices: list[list[object]], faces: list[list[int]]) -> bytes:
    header = (f"ply\nformat ascii 1.0\nelement vertex {len(vertices)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    body = "".join(" ".join(map(str, v)) + "\n" for v in vertices)
    body += "".join("3 " + " ".join(map(str, f)) + "\n" for f in faces)
    return (header + body).encode()


QUAD = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]


# ------------------------------------------------------------------------------ round trips


@pytest.mark.parametrize(("file_type", "fmt", "kwargs"), [
    ("ply", "ply", {}),
    ("ply", "ply", {"encoding": "ascii"}),
    ("obj", "obj", {"digits": 10}),
    ("stl", "stl", {}),
    ("stl_ascii", "stl", {}),
    ("off", "off", {"digits": 10}),
    ("glb", "glb", {}),
])
def test_round_trip_every_trimesh_format(file_type: str, fmt: str, kwargs: dict) -> None:
    mesh = _mesh()
    data = _export(mesh, file_type, **kwargs)
    result = load_triangles(data, fmt)
    assert isinstance(result, Triangles)
    assert result.array.dtype == np.float32 and result.array.flags.c_contiguous
    assert result.array.shape == (len(mesh.faces), 3, 3)
    np.testing.assert_array_equal(result.array, _expected(mesh))
    assert (result.dropped, result.source_triangles, result.format) == (0, len(mesh.faces), fmt)
    # Without a format the signature is recognised and gives the same triangles.
    assert sniff_format(data) == fmt
    np.testing.assert_array_equal(load_triangles(data).array, result.array)


def test_gltf_scene_instances_are_flattened_with_their_transforms() -> None:
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    move = trimesh.transformations.translation_matrix([10.0, -4.0, 2.5])
    turn = trimesh.transformations.rotation_matrix(0.7, [0.0, 0.0, 1.0], point=[1, 1, 0])
    scene = trimesh.Scene()
    scene.add_geometry(box, node_name="a", geom_name="box", transform=move)
    scene.add_geometry(box, node_name="b", geom_name="box", transform=turn)
    data = _export(scene, "glb")
    assert len(trimesh.load_scene(io.BytesIO(data), file_type="glb").graph.nodes_geometry) == 2

    result = load_triangles(data, "glb")
    assert result.array.shape == (24, 3, 3)
    expected = np.concatenate([
        trimesh.transform_points(box.vertices, t)[box.faces] for t in (move, turn)
    ]).astype(np.float32)

    def canonical(tris: np.ndarray) -> np.ndarray:
        rows = np.round(tris.reshape(-1, 9).astype(np.float64), 4)
        return rows[np.lexsort(rows.T[::-1])]

    np.testing.assert_allclose(canonical(result.array), canonical(expected), atol=1e-4)
    # A Scene object flattens the same way as its file.
    np.testing.assert_array_equal(
        canonical(load_triangles(trimesh.load_scene(io.BytesIO(data), file_type="glb")).array),
        canonical(result.array))


def test_trimesh_objects_and_paths(tmp_path) -> None:
    mesh = _mesh()
    np.testing.assert_array_equal(load_triangles(mesh).array, _expected(mesh))
    path = tmp_path / "sphere.ply"
    path.write_bytes(_export(mesh, "ply"))
    np.testing.assert_array_equal(load_triangles(path).array, _expected(mesh))
    np.testing.assert_array_equal(load_triangles(str(path)).array, _expected(mesh))
    odd = tmp_path / "sphere.mesh"  # unknown suffix: the content decides
    odd.write_bytes(_export(mesh, "ply"))
    assert load_triangles(odd).format == "ply"
    with pytest.raises(errors.UnreadableMesh, match="cannot read"):
        load_triangles(tmp_path / "missing.ply")


def test_raw_triangles_and_npy(tmp_path) -> None:
    tris = random_soup(50, seed=1)
    raw = tris.astype("<f4").tobytes()
    result = load_triangles(raw, "raw")
    np.testing.assert_array_equal(result.array, tris)
    assert result.array.flags.writeable  # an owned copy, not a view of the request bytes
    with pytest.raises(errors.UnreadableMesh, match="multiple of 36 bytes"):
        load_triangles(raw[:-5], "raw")

    buffer = io.BytesIO()
    np.save(buffer, tris.astype(np.float64))
    np.testing.assert_array_equal(load_triangles(buffer.getvalue()).array, tris)
    path = tmp_path / "tris.npy"
    np.save(path, tris)
    np.testing.assert_array_equal(load_triangles(path).array, tris)
    raw_path = tmp_path / "tris.raw"
    raw_path.write_bytes(raw)
    np.testing.assert_array_equal(load_triangles(raw_path).array, tris)


def test_npy_refuses_pickles_wrong_shapes_and_truncation() -> None:
    buffer = io.BytesIO()
    np.save(buffer, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(errors.UnreadableMesh, match="real numbers"):
        load_triangles(buffer.getvalue(), "npy")
    buffer = io.BytesIO()
    np.save(buffer, np.zeros((4, 9), np.float32))
    with pytest.raises(errors.MeshError, match=r"\(T, 3, 3\)"):
        load_triangles(buffer.getvalue(), "npy")
    buffer = io.BytesIO()
    np.save(buffer, np.zeros((1000, 3, 3), np.float32))
    with pytest.raises(errors.UnreadableMesh, match="truncated"):
        load_triangles(buffer.getvalue()[:500], "npy")


def test_arrays_and_vertex_face_pairs() -> None:
    tris = random_soup(20, seed=2).astype(np.float64)
    fortran = np.asfortranarray(tris)
    result = load_triangles(fortran)
    assert result.array.dtype == np.float32 and result.array.flags.c_contiguous
    np.testing.assert_array_equal(result.array, tris.astype(np.float32))
    assert result.format is None

    vertices = np.array(QUAD, dtype=np.float64)
    faces = np.array([[0, 1, 2], [2, 1, 3]])
    pair = load_triangles((vertices, faces))
    np.testing.assert_array_equal(pair.array, vertices[faces].astype(np.float32))
    assert load_triangles(np.zeros((3, 3, 3), np.int32)).array.dtype == np.float32

    with pytest.raises(errors.MeshError, match=r"faces must have shape \(F, 3\)"):
        load_triangles((vertices, np.array([[0, 1, 2, 3]])))
    with pytest.raises(errors.MeshError, match="integer vertex indices"):
        load_triangles((vertices, faces.astype(np.float64)))
    with pytest.raises(errors.MeshError, match=r"\(T, 3, 3\)"):
        load_triangles(np.zeros((4, 3, 2), np.float32))
    with pytest.raises(errors.UnsupportedFormat, match="dict"):
        load_triangles({"vertices": vertices})


def test_zero_area_triangles_are_kept() -> None:
    tris = random_soup(10, seed=3)
    tris[4] = tris[4, 0]  # all three corners equal
    tris[7, 2] = tris[7, 1]  # two corners equal
    result = load_triangles(tris)
    assert result.array.shape == (10, 3, 3) and result.dropped == 0


# ------------------------------------------------------------------------------ bad input


def test_index_out_of_range_names_the_first_faces() -> None:
    faces = [[0, 1, 2]] * 3 + [[1, 3, 9]] + [[0, 1, 2]] + [[-1, 0, 1]]
    with pytest.raises(errors.IndexOutOfRange) as info:
        load_triangles(_ply_text(QUAD, faces), "ply")
    body = info.value.to_dict()
    assert body["error"] == "index_out_of_range"
    assert body["triangles"] == [3, 5] and body["count"] == 2 and body["vertex_count"] == 4
    assert "[1, 3, 9]" in body["message"] and "do not exist" in body["message"]
    json.dumps(body)  # JSON-serialisable as it is
    # drop_invalid does not paper over a malformed file.
    with pytest.raises(errors.IndexOutOfRange):
        load_triangles(_ply_text(QUAD, faces), "ply", drop_invalid=True)


def test_non_finite_coordinates_name_the_first_ten_triangles() -> None:
    tris = random_soup(40, seed=4)
    bad = [2, 5, 6, 9, 11, 12, 17, 20, 21, 30, 31, 39]
    tris[bad[::2], 1, 0] = np.nan
    tris[bad[1::2], 2, 2] = -np.inf
    with pytest.raises(errors.NonFiniteCoordinates) as info:
        load_triangles(tris)
    body = info.value.to_dict()
    assert body["triangles"] == bad[:MAX_REPORTED] and body["count"] == len(bad)
    assert "NaN or infinite" in body["message"] and "[2, 5, 6" in body["message"]

    from_file = _ply_text([[0, 0, 0], [1, "nan", 0], [0, 1, 0], [1, 1, 0]],
                          [[2, 3, 0], [0, 1, 2]])
    with pytest.raises(errors.NonFiniteCoordinates) as info:
        load_triangles(from_file, "ply")
    assert info.value.details["triangles"] == [1]


def test_coordinate_range_limit() -> None:
    tris = random_soup(5, seed=5).astype(np.float64)
    tris[0, 0, 0] = MAX_ABS_COORDINATE  # the limit itself is allowed
    assert load_triangles(tris).array.shape == (5, 3, 3)
    tris[3, 1, 2] = -2.0**101
    tris[4, 0, 1] = 1e300  # float64: out of range, not the infinity float32 would make it
    with pytest.raises(errors.CoordinateOutOfRange) as info:
        load_triangles(tris)
    assert info.value.details["triangles"] == [3, 4]
    assert "2^100" in info.value.message


def test_drop_invalid_counts_and_keeps_order() -> None:
    tris = random_soup(30, seed=6).astype(np.float64)
    tris[[1, 8]] = np.nan
    tris[20, 2, 1] = 2.0**110
    result = load_triangles(tris, drop_invalid=True)
    keep = [i for i in range(30) if i not in (1, 8, 20)]
    assert (result.dropped, result.source_triangles, result.count) == (3, 30, 27)
    np.testing.assert_array_equal(result.kept, keep)
    np.testing.assert_array_equal(result.array, tris[keep].astype(np.float32))
    vertices = np.array([[0, 0, 0], [1, np.inf, 0], [0, 1, 0], [1, 1, 0]], np.float64)
    pair = load_triangles((vertices, np.array([[0, 1, 2], [0, 2, 3]])), drop_invalid=True)
    assert pair.dropped == 1 and pair.count == 1
    with pytest.raises(errors.EmptyMesh, match="all 2 triangles"):
        load_triangles(np.full((2, 3, 3), np.nan), drop_invalid=True)


@pytest.mark.parametrize("source", [
    np.zeros((0, 3, 3), np.float32),
    b"",
    (np.array(QUAD, float), np.zeros((0, 3), int)),
    _ply_text(QUAD, []),
])
def test_empty_meshes(source: object) -> None:
    with pytest.raises(errors.EmptyMesh) as info:
        load_triangles(source, "ply" if isinstance(source, bytes) else None)
    assert info.value.kind == "empty_mesh" and "no triangles" in info.value.message


def test_unknown_and_unrecognised_formats() -> None:
    with pytest.raises(errors.UnsupportedFormat) as info:
        load_triangles(b"whatever", "xyz")
    assert "'xyz'" in info.value.message and info.value.details["supported"] == list(FORMATS)
    with pytest.raises(errors.UnsupportedFormat, match="format was not given"):
        load_triangles(b"\x00\x01garbage bytes, no signature")


@pytest.mark.parametrize("fmt", ["ply", "obj", "stl", "off", "glb", "gltf", "npy", "raw"])
def test_garbage_in_every_format_is_unreadable(fmt: str) -> None:
    garbage = bytes(range(256)) * 3 + b"\x01"
    with pytest.raises((errors.UnreadableMesh, errors.UnsupportedFormat)) as info:
        load_triangles(garbage, fmt)
    assert info.value.message


def test_truncated_ply_is_unreadable() -> None:
    data = _export(_mesh(), "ply")
    with pytest.raises(errors.UnreadableMesh, match="truncated PLY"):
        load_triangles(data[: len(data) // 2], "ply")
    with pytest.raises(errors.UnreadableMesh, match="end_header"):
        load_triangles(data[:60], "ply")


def test_declared_sizes_are_checked_before_parsing() -> None:
    """A small body whose header declares 10^12 faces fails fast, without allocating."""
    header = (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n"
              b"property float x\nproperty float y\nproperty float z\n"
              b"element face 1000000000000\nproperty list uchar int vertex_indices\n"
              b"end_header\n")
    bomb = header + bytes(36 + 13 * 10)
    start = time.perf_counter()
    with pytest.raises(errors.UnreadableMesh, match="1000000000000 face"):
        load_triangles(bomb, "ply")
    with pytest.raises(errors.MeshTooLarge) as info:
        load_triangles(bomb, "ply", max_triangles=1000)
    assert info.value.details == {"triangles": 10**12, "max_triangles": 1000}
    stl = bytes(80) + (10**9).to_bytes(4, "little") + bytes(100)
    with pytest.raises(errors.UnreadableMesh, match="binary STL"):
        load_triangles(stl, "stl")
    with pytest.raises(errors.UnreadableMesh, match="truncated OFF"):
        load_triangles(b"OFF\n100000000 200000000 0\n0 0 0\n", "off")
    with pytest.raises(errors.MeshTooLarge):
        load_triangles(b"OFF\n3 200000000 0\n0 0 0\n", "off", max_triangles=10)
    npy_header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        npy_header, {"descr": "<f4", "fortran_order": False, "shape": (10**11, 3, 3)})
    with pytest.raises(errors.UnreadableMesh, match="truncated"):
        load_triangles(npy_header.getvalue() + bytes(64), "npy")
    assert time.perf_counter() - start < 2.0


def test_triangle_limit_applies_to_every_source() -> None:
    tris = random_soup(11, seed=7)
    for source, fmt in [(tris, None), (tris.tobytes(), "raw"), (_export(
            trimesh.Trimesh(tris.reshape(-1, 3), np.arange(33).reshape(11, 3),
                            process=False), "ply"), "ply")]:
        with pytest.raises(errors.MeshTooLarge, match="limit of 10"):
            load_triangles(source, fmt, max_triangles=10)
        assert load_triangles(source, fmt, max_triangles=11).count == 11


def test_instanced_scene_is_limited_before_flattening() -> None:
    box = trimesh.creation.box()
    scene = trimesh.Scene()
    for i in range(50):
        scene.add_geometry(box, node_name=f"n{i}", geom_name="box",
                           transform=trimesh.transformations.translation_matrix([i, 0, 0]))
    data = _export(scene, "glb")
    with pytest.raises(errors.MeshTooLarge) as info:
        load_triangles(data, "glb", max_triangles=100)
    assert info.value.details["triangles"] == 600
    assert load_triangles(data, "glb").count == 600


_SEEDS = {fmt: _export(_mesh(), ft) for fmt, ft in
          [("ply", "ply"), ("obj", "obj"), ("stl", "stl"), ("off", "off"), ("glb", "glb")]}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fmt=st.sampled_from(sorted(_SEEDS)), cut=st.floats(0.0, 1.0),
       flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(0, 255)), max_size=4))
def test_damaged_files_raise_only_mesh_errors(fmt: str, cut: float,
                                              flips: list[tuple[float, int]]) -> None:
    """Truncated or bit-flipped files either load or raise a MeshError, nothing else."""
    data = bytearray(_SEEDS[fmt][: max(1, int(len(_SEEDS[fmt]) * cut))])
    for where, value in flips:
        data[min(len(data) - 1, int(where * len(data)))] = value
    try:
        result = load_triangles(bytes(data), fmt)
    except errors.MeshError:
        return
    assert result.array.ndim == 3 and np.isfinite(result.array).all()
    assert np.abs(result.array).max() <= MAX_ABS_COORDINATE


# --------------------------------------------------------------------------------------
# binary PLY without trimesh, raw triangles in place


def _trimesh_ply(data: bytes) -> np.ndarray:
    """What trimesh reads from a PLY (``process=False``), as float32 triangles."""
    mesh = trimesh.load(io.BytesIO(data), file_type="ply", force="mesh", process=False)
    return np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.faces)].astype(np.float32)


def _write_ply(order: str, vertex_props: list[tuple[str, str]], face_props: list[str],
                vertices: np.ndarray, faces: np.ndarray, flag: int = 0) -> bytes:
    """A binary PLY of one vertex element and one face element, written by hand."""
    codes = {"float": "f4", "double": "f8", "short": "i2", "uchar": "u1", "int": "i4",
             "uint": "u4"}
    prefix = "<" if order == "binary_little_endian" else ">"
    vertex_type = np.dtype([(name, prefix + codes[kind]) for kind, name in vertex_props])
    records = np.zeros(len(vertices), vertex_type)
    for axis, name in enumerate("xyz"):
        records[name] = vertices[:, axis]
    face_fields = []
    for prop in face_props:
        words = prop.split()
        face_fields += ([("n", prefix + codes[words[1]]), ("i", prefix + codes[words[2]],
                                                            (faces.shape[1],))]
                        if words[0] == "list" else [(words[1], prefix + codes[words[0]])])
    face_records = np.zeros(len(faces), np.dtype(face_fields))
    face_records["n"], face_records["i"] = faces.shape[1], faces
    for name in face_records.dtype.names:
        if name not in ("n", "i"):
            face_records[name] = flag
    header = (f"ply\nformat {order} 1.0\ncomment written by hand\n"
              f"element vertex {len(vertices)}\n"
              + "".join(f"property {kind} {name}\n" for kind, name in vertex_props)
              + f"element face {len(faces)}\n"
              + "".join(f"property {prop}\n" for prop in face_props) + "end_header\n")
    return header.encode() + records.tobytes() + face_records.tobytes()


def test_every_corpus_ply_reads_as_trimesh_reads_it(corpus) -> None:
    from clbvh.service.input.ply import binary_ply as numpy_path

    files = sorted(corpus.glob("*.ply"))
    assert files
    for path in files:
        data = path.read_bytes()
        assert numpy_path(data) is not None, path.name  # the numpy path, not trimesh
        triangles = load_triangles(data, "ply")
        expected = _trimesh_ply(data)
        assert triangles.array.dtype == np.float32 and triangles.array.flags.c_contiguous
        assert triangles.array.tobytes() == expected.tobytes(), path.name
        assert triangles.format == "ply" and triangles.source_triangles == len(expected)


@pytest.mark.parametrize(("order", "vertex_props", "face_props"), [
    ("binary_little_endian", [("float", "x"), ("float", "y"), ("float", "z")],
     ["list uchar int vertex_indices"]),
    ("binary_big_endian", [("double", "x"), ("double", "y"), ("float", "nx"),
                           ("double", "z")], ["short flags", "list uchar uint vertex_indices"]),
    ("binary_little_endian", [("float", "z"), ("float", "x"), ("float", "y"),
                              ("uchar", "red")], ["list int int vertex_index", "uchar flags"]),
])
def test_binary_ply_layouts_read_as_trimesh_reads_them(order, vertex_props, face_props):
    from clbvh.service.input.ply import binary_ply as numpy_path

    rng = np.random.default_rng(5)
    vertices = rng.standard_normal((40, 3)) * 1e3
    faces = rng.integers(0, 40, (70, 3))
    data = _write_ply(order, vertex_props, face_props, vertices, faces, flag=7)
    assert numpy_path(data) is not None
    assert load_triangles(data, "ply").array.tobytes() == _trimesh_ply(data).tobytes()
    assert load_triangles(data).format == "ply"  # sniffed


def test_other_plys_still_go_through_trimesh():
    from clbvh.service.input.ply import binary_ply as numpy_path

    props = [("float", "x"), ("float", "y"), ("float", "z")]
    quads = _write_ply("binary_little_endian", props, ["list uchar int vertex_indices"],
                        np.eye(4, 3), np.array([[0, 1, 2, 3], [3, 2, 1, 0]]))
    assert numpy_path(quads) is None
    assert load_triangles(quads, "ply").array.tobytes() == _trimesh_ply(quads).tobytes()
    assert load_triangles(quads, "ply").count == 4  # two quads, triangulated by trimesh
    triangles = _write_ply("binary_little_endian", props, ["list uchar int vertex_indices"],
                            np.eye(3), np.array([[0, 1, 2]]))
    assert numpy_path(triangles) is not None
    assert numpy_path(triangles + b"\0\0") is None  # bytes after the faces: trimesh decides
    with pytest.raises(errors.UnreadableMesh):
        load_triangles(triangles + b"\0\0", "ply")
    ascii_ply = _export(_mesh(), "ply", encoding="ascii")
    assert numpy_path(ascii_ply) is None
    np.testing.assert_array_equal(load_triangles(ascii_ply, "ply").array, _expected(_mesh()))


def test_binary_ply_errors_are_those_of_the_trimesh_path():
    props = [("float", "x"), ("float", "y"), ("float", "z")]
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, np.nan]])
    bad_index = _write_ply("binary_little_endian", props, ["list uchar int vertex_indices"],
                            vertices[:3], np.array([[0, 1, 2], [0, 1, 9]]))
    with pytest.raises(errors.IndexOutOfRange) as info:
        load_triangles(bad_index, "ply")
    assert info.value.details["triangles"] == [1]
    nan = _write_ply("binary_little_endian", props, ["list uchar int vertex_indices"],
                      vertices, np.array([[0, 1, 2], [1, 2, 3], [0, 1, 2]]))
    with pytest.raises(errors.NonFiniteCoordinates) as info:
        load_triangles(nan, "ply")
    assert info.value.details["triangles"] == [1]
    kept = load_triangles(nan, "ply", drop_invalid=True)
    assert kept.count == 2 and kept.dropped == 1 and kept.kept.tolist() == [0, 2]
    with pytest.raises(errors.MeshTooLarge):
        load_triangles(nan, "ply", max_triangles=2)
    with pytest.raises(errors.UnreadableMesh, match="truncated"):
        load_triangles(nan[:-5], "ply")


def test_raw_triangles_in_a_handed_over_buffer_are_used_in_place():
    triangles = random_soup(30, seed=9)
    body = bytearray(triangles.tobytes())
    taken = load_triangles(body, "raw", copy=False)
    assert np.shares_memory(taken.array, np.frombuffer(body, np.uint8))
    assert taken.array.flags.writeable and taken.array.flags.c_contiguous
    np.testing.assert_array_equal(taken.array, triangles)
    # copy=True (the default), and read-only bytes whatever copy says, give an owned copy
    for source, copy in ((body, True), (bytes(body), False), (memoryview(bytes(body)), False)):
        copied = load_triangles(source, "raw", copy=copy)
        assert not np.shares_memory(copied.array, np.frombuffer(body, np.uint8))
        assert copied.array.flags.writeable
        np.testing.assert_array_equal(copied.array, triangles)
    # validation is the same in place: a NaN is refused, or dropped into a new array
    bad = bytearray(body)
    np.frombuffer(bad, np.float32)[40] = np.nan
    with pytest.raises(errors.NonFiniteCoordinates):
        load_triangles(bad, "raw", copy=False)
    dropped = load_triangles(bad, "raw", copy=False, drop_invalid=True)
    assert dropped.count == 29 and not np.shares_memory(dropped.array,
                                                          np.frombuffer(bad, np.uint8))


@pytest.mark.parametrize("faces", [37, 1000, 4099])
def test_the_parallel_gather_is_the_serial_one(monkeypatch, faces):
    """The two-thread gather of large meshes (pieces taken as threads get free) gives the
    bytes of one ``np.take``, whatever the piece boundaries."""
    from clbvh.service.input import validate

    rng = np.random.default_rng(faces)
    vertices = rng.normal(size=(faces // 2 + 3, 3)).astype(np.float32)
    indices = rng.integers(0, vertices.shape[0], (faces, 3)).astype(np.int32)
    serial = validate.from_indexed(vertices, indices, False, None, "ply").array.copy()
    assert np.array_equal(serial, vertices[indices])
    monkeypatch.setattr(validate, "PARALLEL_GATHER_FACES", 8)
    for pieces in (1, 3, 8, 64):
        monkeypatch.setattr(validate, "GATHER_PIECES", pieces)
        parallel = validate.from_indexed(vertices, indices, False, None, "ply").array
        assert parallel.tobytes() == serial.tobytes()
