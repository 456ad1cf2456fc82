"""Input preparation: any supported mesh source → validated ``(T, 3, 3)`` float32 triangles.

Everything a caller can hand us is turned into one C-contiguous float32 array here, and
checked here, *before* any device work: the engine may then assume every coordinate is
finite and within :data:`MAX_ABS_COORDINATE`, and the HTTP layer gets a typed
:class:`~clbvh.service.engine.errors.MeshError` (never a raw trimesh/numpy exception) for any bad
input, however malformed.

Sources (:func:`load_triangles`):

* a path (``str`` / ``os.PathLike``), the format from ``format=`` or the file suffix;
* ``bytes`` / ``bytearray`` / ``memoryview``, the format from ``format=`` or sniffed from
  the first bytes (PLY, GLB, OFF, NPY, ASCII STL, OBJ-looking text);
* a ``(T, 3, 3)`` array, a ``(vertices, faces)`` pair, a ``trimesh.Trimesh`` or a
  ``trimesh.Scene`` (flattened with each instance's transform).

Scenes that should stay instanced (``service/instancing.py``) are read with
:func:`load_scene`, which returns the trimesh ``Scene`` unflattened; :func:`scene_triangles`
flattens such a scene exactly as :func:`load_triangles` would have flattened its file.

Formats: ``ply``, ``obj``, ``stl``, ``off``, ``glb``, ``gltf`` (through trimesh, always with
``process=False`` so the triangles are exactly those in the file, in file order),
``npy`` (a ``(T, 3, 3)`` array, never unpickled) and ``raw`` (little-endian float32,
36 bytes per triangle, no header).

Headers that declare sizes (PLY, OFF, binary STL, NPY, raw length) are checked against the
body length and ``max_triangles`` before anything is parsed, so a 100-byte body declaring
10^12 faces fails fast instead of allocating.
"""

from __future__ import annotations

import io
import math
import os
import re
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from clbvh.client.memory import host_array as new_array
from clbvh.client.memory import row_items
from clbvh.client.protocol import RAW_TRIANGLE_BYTES

from ..engine.coordinates import MAX_ABS_COORDINATE
from ..engine.errors import (
    CoordinateOutOfRange,
    EmptyMesh,
    IndexOutOfRange,
    MeshError,
    MeshTooLarge,
    NonFiniteCoordinates,
    UnreadableMesh,
    UnsupportedFormat,
)
from ..engine.threads import run_pieces

#: How many offending triangle indices an error lists in its ``details``.
MAX_REPORTED = 10

#: Formats read through trimesh.
TRIMESH_FORMATS = ("ply", "obj", "stl", "off", "glb", "gltf")
#: Every format :func:`load_triangles` accepts.
FORMATS = (*TRIMESH_FORMATS, "npy", "raw")

_ALIASES = {"gltf-binary": "glb", "tri": "raw", "triangles": "raw", "f32": "raw"}

# A PLY header longer than this is not a header: refuse instead of scanning the body.
_MAX_PLY_HEADER = 1 << 16

_PLY_SIZES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1,
    "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
    "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
    "double": 8, "float64": 8,
}


@dataclass
class Triangles:
    """Validated triangles ready for ``engine.build``."""

    #: ``(T, 3, 3)`` float32, C-contiguous, every coordinate finite and within
    #: :data:`MAX_ABS_COORDINATE`.
    array: np.ndarray
    #: Triangles dropped by ``drop_invalid=True`` (0 otherwise).
    dropped: int = 0
    #: Triangles in the source, before dropping.
    source_triangles: int = 0
    #: The format the input was read as (``None`` for in-memory arrays/meshes).
    format: str | None = None
    #: Source index of every kept triangle when some were dropped (``None`` when none
    #: were), so a caller can map ``prim_index`` back to the source.
    kept: np.ndarray | None = None

    @property
    def count(self) -> int:
        return int(self.array.shape[0])


# --------------------------------------------------------------------------------------
# public entry point


def load_triangles(
    source: Any,
    format: str | None = None,
    *,
    drop_invalid: bool = False,
    max_triangles: int | None = None,
    copy: bool = True,
) -> Triangles:
    """Read and validate triangles from any supported source (see the module docstring).

    ``drop_invalid``: drop triangles with non-finite or out-of-range coordinates instead of
    refusing the mesh (faces with bad vertex *indices* are always refused: that is a
    malformed file, not a bad sample). Zero-area triangles are always kept: they are legal
    input and the builder handles them.

    ``max_triangles``: refuse (:class:`MeshTooLarge`) a source with more triangles, checked
    from declared header sizes before parsing wherever the format declares them.

    ``copy=False``: raw triangles in a *writable* buffer (a ``bytearray``, a writable
    ``memoryview`` or uint8 array) are used in place, so the result shares the buffer's
    memory; for a caller that hands the buffer over (the service, with a request body it
    no longer needs). Read-only buffers and other formats are copied as usual.

    Raises a :class:`MeshError` subclass for every problem with the input.
    """
    fmt = normalize_format(format) if format is not None else None
    # A trimesh object exists only once trimesh is imported: do not import it to ask.
    trimesh = sys.modules.get("trimesh")

    if isinstance(source, bytes | bytearray | memoryview):
        return _from_bytes(source, fmt, drop_invalid, max_triangles, copy)
    if isinstance(source, str | os.PathLike):
        return _from_path(Path(source), fmt, drop_invalid, max_triangles)
    if trimesh is not None and isinstance(source, trimesh.Scene | trimesh.Trimesh):
        vertices, faces = _flatten(source, max_triangles, from_file=False)
        return _from_indexed(vertices, faces, drop_invalid, max_triangles, fmt)
    if isinstance(source, np.ndarray):
        return _from_array(source, drop_invalid, max_triangles, fmt)
    if isinstance(source, tuple | list) and len(source) == 2:
        vertices, faces = source
        return _from_indexed(_as_vertices(vertices), _as_faces(faces), drop_invalid,
                             max_triangles, fmt)
    raise UnsupportedFormat(
        f"cannot read triangles from a {type(source).__name__}: pass a path, bytes, a "
        "(T, 3, 3) array, a (vertices, faces) pair or a trimesh mesh/scene",
        source_type=type(source).__name__)


def load_scene(source: Any, format: str | None = None) -> Any:
    """The unflattened ``trimesh.Scene`` of a scene source: glb/gltf bytes or a path (the
    format from ``format=``, the suffix or the first bytes), or a Scene (returned as is).

    Raises :class:`UnsupportedFormat` for a source that is not a glb/gltf scene and
    :class:`UnreadableMesh` for one trimesh cannot read.
    """
    import trimesh

    if isinstance(source, trimesh.Scene):
        return source
    fmt = normalize_format(format) if format is not None else None
    if isinstance(source, str | os.PathLike):
        path = Path(source)
        if fmt is None:
            suffix = path.suffix.lower().lstrip(".")
            suffix = _ALIASES.get(suffix, suffix)
            fmt = suffix if suffix in FORMATS else None
        if fmt == "gltf":  # sibling buffer files resolve only when trimesh has the path
            return _trimesh_load(lambda t: t.load_scene(str(path), file_type="gltf",
                                                        process=False), "gltf")
        try:
            source = path.read_bytes()
        except OSError as exc:
            raise UnreadableMesh(f"cannot read {str(path)!r}: {exc.strerror or exc}",
                                 path=str(path)) from exc
    if not isinstance(source, bytes | bytearray | memoryview):
        raise UnsupportedFormat(f"cannot read a scene from a {type(source).__name__}",
                                source_type=type(source).__name__)
    data = bytes(source)
    if not data:
        raise EmptyMesh(f"the {fmt or 'scene'} input is empty (0 bytes): no triangles",
                        format=fmt, triangles_in_source=0)
    fmt = fmt or sniff_format(data)
    if fmt not in ("glb", "gltf"):
        raise UnsupportedFormat(f"a scene is glb or gltf, not {fmt or 'unrecognised data'}",
                                format=fmt, supported=["glb", "gltf"])
    return _trimesh_load(
        lambda t: t.load_scene(io.BytesIO(data), file_type=fmt, process=False), fmt)


def scene_triangles(scene: Any, format: str | None = None, *, drop_invalid: bool = False,
                    max_triangles: int | None = None) -> Triangles:
    """A scene read by :func:`load_scene`, flattened and validated exactly as
    :func:`load_triangles` flattens and validates the file it came from."""
    vertices, faces = _flatten(scene, max_triangles, from_file=True, fmt=format)
    return _from_indexed(vertices, faces, drop_invalid, max_triangles, format)


def normalize_format(format: str) -> str:
    """``".PLY"`` → ``"ply"``; an unknown name → :class:`UnsupportedFormat` naming it."""
    name = str(format).strip().lower().lstrip(".")
    name = _ALIASES.get(name, name)
    if name not in FORMATS:
        raise UnsupportedFormat(
            f"unsupported mesh format {format!r}; supported: {', '.join(FORMATS)}",
            format=str(format), supported=list(FORMATS))
    return name


def sniff_format(data: bytes | bytearray | memoryview) -> str | None:
    """The format the first bytes announce, or ``None`` when they announce none.

    Only signatures that cannot be mistaken are used; OBJ is recognised by its ``v x y z``
    lines within the first kilobytes.
    """
    head = bytes(data[:4096])
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if head.startswith(b"ply") and head[3:4] in (b"\n", b"\r"):
        return "ply"
    if head.startswith(b"glTF"):
        return "glb"
    if re.match(rb"\s*(ST|C|N|4|n)?OFF\b", head[:64]):
        return "off"
    if len(data) >= 84 and 84 + 50 * int.from_bytes(data[80:84], "little") == len(data):
        return "stl"
    if head.lstrip().startswith(b"solid") and b"facet" in head:
        return "stl"
    if re.search(rb"(?m)^\s*\{.*\"asset\"", head, re.S) and (
            b"\"meshes\"" in bytes(data[:1 << 20])):
        return "gltf"
    if re.search(rb"(?m)^v\s+[-+0-9.eE]+\s+[-+0-9.eE]+\s+[-+0-9.eE]+", head):
        return "obj"
    return None


# --------------------------------------------------------------------------------------
# sources


def _from_path(path: Path, fmt: str | None, drop_invalid: bool,
               max_triangles: int | None) -> Triangles:
    try:
        if fmt is None:
            suffix = path.suffix.lower().lstrip(".")
            suffix = _ALIASES.get(suffix, suffix)
            fmt = suffix if suffix in FORMATS else None
        if fmt == "gltf":
            # A .gltf may name buffers in sibling files: let trimesh resolve them relative
            # to the file, which only works when it is given the path.
            scene = _trimesh_load(lambda t: t.load_scene(str(path), file_type="gltf",
                                                         process=False), "gltf")
            vertices, faces = _flatten(scene, max_triangles, from_file=True, fmt="gltf")
            return _from_indexed(vertices, faces, drop_invalid, max_triangles, "gltf")
        data = path.read_bytes()
    except OSError as exc:
        raise UnreadableMesh(f"cannot read {str(path)!r}: {exc.strerror or exc}",
                             path=str(path)) from exc
    return _from_bytes(data, fmt, drop_invalid, max_triangles)


def _from_bytes(source: bytes | bytearray | memoryview, fmt: str | None, drop_invalid: bool,
                max_triangles: int | None, copy: bool = True) -> Triangles:
    data: bytes | memoryview = source if isinstance(source, bytes) else (
        memoryview(source).cast("B"))
    if fmt is None:
        fmt = sniff_format(data)
        if fmt is None:
            if not len(data):
                raise EmptyMesh("the input is empty (0 bytes): no triangles",
                                triangles_in_source=0)
            raise UnsupportedFormat(
                "the mesh format was not given and the data does not look like any "
                f"supported format; give one of: {', '.join(FORMATS)}",
                supported=list(FORMATS))
    if not len(data):
        raise EmptyMesh(f"the {fmt} input is empty (0 bytes): no triangles",
                        format=fmt, triangles_in_source=0)
    if fmt == "raw":
        return _from_raw(data, drop_invalid, max_triangles, copy)
    if fmt == "ply":
        _check_ply_header(data, max_triangles)
        indexed = _binary_ply(data)  # the common binary layout, without trimesh
        if indexed is not None:
            return _from_indexed(*indexed, drop_invalid, max_triangles, fmt)
    data = bytes(data)
    if fmt == "npy":
        return _from_npy(data, drop_invalid, max_triangles)
    if fmt != "ply":  # a PLY header was checked above
        _check_declared_sizes(data, fmt, max_triangles)
    scene = _trimesh_load(
        lambda t: t.load_scene(io.BytesIO(data), file_type=fmt, process=False), fmt)
    vertices, faces = _flatten(scene, max_triangles, from_file=True, fmt=fmt)
    return _from_indexed(vertices, faces, drop_invalid, max_triangles, fmt)


def _from_raw(data: bytes | memoryview, drop_invalid: bool, max_triangles: int | None,
              copy: bool = True) -> Triangles:
    if len(data) % RAW_TRIANGLE_BYTES:
        raise UnreadableMesh(
            f"raw triangle data must be a multiple of {RAW_TRIANGLE_BYTES} bytes "
            f"(3 vertices × 3 little-endian float32); got {len(data)} bytes, "
            f"{len(data) % RAW_TRIANGLE_BYTES} left over", format="raw", bytes=len(data))
    count = len(data) // RAW_TRIANGLE_BYTES
    _check_limit(count, max_triangles)
    array = np.frombuffer(data, dtype="<f4").reshape(count, 3, 3)
    # A writable buffer handed over (copy=False) is used in place; bytes are read-only.
    return _from_array(array, drop_invalid, max_triangles, "raw",
                       owned=not copy and array.flags.writeable)


def _from_npy(data: bytes, drop_invalid: bool, max_triangles: int | None) -> Triangles:
    stream = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            shape, _fortran, dtype = np.lib.format.read_array_header_1_0(stream)
        else:
            shape, _fortran, dtype = np.lib.format.read_array_header_2_0(stream)
    except Exception as exc:  # numpy raises ValueError, but a bad header can raise others
        raise UnreadableMesh(f"not a readable .npy array: {exc}", format="npy") from exc
    if dtype.hasobject or dtype.kind not in "fiu":
        raise UnreadableMesh(f".npy array must be real numbers, got dtype {dtype}",
                             format="npy", dtype=str(dtype))
    if len(shape) != 3 or shape[1:] != (3, 3):
        raise MeshError(f".npy array must have shape (T, 3, 3), got {tuple(shape)}",
                        format="npy", shape=list(shape))
    _check_limit(int(shape[0]), max_triangles)
    needed = math.prod(shape) * dtype.itemsize
    body = len(data) - stream.tell()
    if needed > body:
        raise UnreadableMesh(
            f".npy header declares {tuple(shape)} {dtype} ({needed} bytes) but only "
            f"{body} bytes follow: truncated", format="npy")
    try:
        array = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as exc:
        raise UnreadableMesh(f"not a readable .npy array: {exc}", format="npy") from exc
    return _from_array(array, drop_invalid, max_triangles, "npy")


def _trimesh_load(loader: Any, fmt: str) -> Any:
    """Run a trimesh loader, converting whatever it raises into :class:`UnreadableMesh`.

    trimesh raises anything from ``ValueError`` to ``IndexError``, ``KeyError``,
    ``struct.error`` or ``UnicodeDecodeError`` on malformed data; a caller must never see
    those.
    """
    try:
        import trimesh
    except ImportError as exc:  # pragma: no cover
        raise UnsupportedFormat(f"reading {fmt} needs trimesh: pip install 'clbvh[service]'",
                                format=fmt) from exc
    try:
        return loader(trimesh)
    except MeshError:
        raise
    except Exception as exc:
        text = str(exc).strip() or type(exc).__name__
        raise UnreadableMesh(f"could not read the data as {fmt}: {text[:300]}",
                             format=fmt) from exc


def _flatten(obj: Any, max_triangles: int | None, *, from_file: bool,
             fmt: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices float64, faces int64)`` of a Trimesh, or of a Scene with every instance
    transformed into world space (in the scene graph's node order).

    The total face count over all instances is checked against ``max_triangles`` before
    anything is concatenated: a glTF instancing one mesh a million times is small on the
    wire and huge once flattened.
    """
    import trimesh

    if isinstance(obj, trimesh.Trimesh):
        return _as_vertices(obj.vertices), _as_faces(obj.faces)
    if not isinstance(obj, trimesh.Scene):
        raise UnreadableMesh(f"trimesh returned a {type(obj).__name__}, not a mesh",
                             format=fmt)
    what = f"the {fmt} data" if fmt else "the scene"
    try:
        instances = []
        points = 0
        for node in obj.graph.nodes_geometry:
            transform, name = obj.graph[node]
            geometry = obj.geometry.get(name)
            if isinstance(geometry, trimesh.Trimesh):
                instances.append((np.asarray(transform, dtype=np.float64), geometry))
            elif geometry is not None and hasattr(geometry, "vertices"):
                points += len(geometry.vertices)
        total = sum(len(g.faces) for _, g in instances)
    except MeshError:
        raise
    except Exception as exc:
        raise UnreadableMesh(f"could not read {what}: {exc}", format=fmt) from exc
    if not instances:
        if points:
            raise EmptyMesh(f"{what} has {points} points but no faces: no triangles",
                            format=fmt, triangles_in_source=0)
        if from_file:
            raise UnreadableMesh(f"no mesh could be read from {what}", format=fmt)
        raise EmptyMesh("the scene has no meshes: no triangles", triangles_in_source=0)
    _check_limit(total, max_triangles)
    try:
        vertex_parts: list[np.ndarray] = []
        face_parts: list[np.ndarray] = []
        offset = 0
        for transform, geometry in instances:
            vertices = _as_vertices(geometry.vertices)
            faces = _as_faces(geometry.faces)
            if not np.array_equal(transform, np.eye(4)):
                vertices = vertices @ transform[:3, :3].T + transform[:3, 3]
            vertex_parts.append(vertices)
            face_parts.append(faces + offset)
            offset += len(vertices)
        return np.concatenate(vertex_parts), np.concatenate(face_parts)
    except MeshError:
        raise
    except Exception as exc:
        raise UnreadableMesh(f"could not flatten {what}: {exc}", format=fmt) from exc


# --------------------------------------------------------------------------------------
# header guards


def _check_limit(count: int, max_triangles: int | None) -> None:
    if max_triangles is not None and count > max_triangles:
        raise MeshTooLarge(
            f"the mesh has {count} triangles, more than the limit of {max_triangles}",
            triangles=int(count), max_triangles=int(max_triangles))


def _check_declared_sizes(data: bytes, fmt: str, max_triangles: int | None) -> None:
    """Refuse, before parsing, a header whose declared sizes the body cannot hold."""
    if fmt == "ply":
        _check_ply_header(data, max_triangles)
    elif fmt == "off":
        _check_off_header(data, max_triangles)
    elif fmt == "stl":
        _check_stl_header(data, max_triangles)


def _ply_header(data: bytes | memoryview) -> tuple[list[str], int] | None:
    """The header lines of a PLY file and where its body starts; None if it has no
    ``ply`` ... ``end_header`` header within :data:`_MAX_PLY_HEADER` bytes."""
    head = bytes(data[:_MAX_PLY_HEADER + 64])
    end = head.find(b"end_header", 0, _MAX_PLY_HEADER)
    if not head.startswith(b"ply") or end < 0:
        return None
    newline = head.find(b"\n", end)
    if newline < 0 and len(data) > len(head):
        newline = bytes(data[end:]).find(b"\n")
        newline = newline + end if newline >= 0 else -1
    body_start = newline + 1 if newline >= 0 else len(data)
    try:
        lines = head[:end].decode("ascii").splitlines()
    except UnicodeDecodeError as exc:
        raise UnreadableMesh("PLY header is not ASCII text", format="ply") from exc
    return lines, body_start


def _check_ply_header(data: bytes | memoryview, max_triangles: int | None) -> None:
    header = _ply_header(data)
    if header is None:
        raise UnreadableMesh("not a PLY file: no 'ply' ... 'end_header' header",
                             format="ply")
    lines, body_start = header
    body = len(data) - body_start
    encoding = None
    elements: list[list[Any]] = []  # [name, count, fixed bytes, list specs, values]
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                encoding = words[1]
            elif words[0] == "element":
                elements.append([words[1], int(words[2]), 0, [], 0])
            elif words[0] == "property" and elements:
                if words[1] == "list":
                    elements[-1][3].append((_PLY_SIZES[words[2]], _PLY_SIZES[words[3]],
                                            words[4]))
                else:
                    elements[-1][2] += _PLY_SIZES[words[1]]
                    elements[-1][4] += 1
        except (IndexError, KeyError, ValueError) as exc:
            raise UnreadableMesh(f"malformed PLY header line {line.strip()!r}",
                                 format="ply") from exc
    if encoding not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise UnreadableMesh(f"PLY header has no valid format line (got {encoding!r})",
                             format="ply")
    needed = 0
    for name, count, fixed, lists, scalars in elements:
        if count < 0:
            raise UnreadableMesh(f"PLY header declares {count} {name} elements",
                                 format="ply")
        if name == "face":
            _check_limit(count, max_triangles)
        # The least an element can take: every scalar, every list's count, and for a face's
        # vertex list at least three indices (fewer is no polygon).
        if encoding == "ascii":
            values = scalars + sum(1 + (3 if name == "face" and prop.startswith("vertex")
                                        else 0) for _, _, prop in lists)
            per = 2 * values  # one character and one separator per value
        else:
            per = fixed + sum(c + (3 * i if name == "face" and prop.startswith("vertex")
                                   else 0) for c, i, prop in lists)
        needed += count * per
    if encoding == "ascii":
        needed -= 1  # the last value needs no separator
    if needed > body:
        declared = ", ".join(f"{e[1]} {e[0]}" for e in elements)
        raise UnreadableMesh(
            f"truncated PLY: the header declares {declared}, which needs at least "
            f"{needed} bytes, but the body has {body}", format="ply",
            needed_bytes=int(needed), body_bytes=int(body))


#: PLY scalar types as numpy type codes (without the byte order).
_PLY_TYPES = {
    "char": "i1", "uchar": "u1", "int8": "i1", "uint8": "u1",
    "short": "i2", "ushort": "u2", "int16": "i2", "uint16": "u2",
    "int": "i4", "uint": "u4", "int32": "i4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _binary_ply(data: bytes | memoryview) -> tuple[np.ndarray, np.ndarray] | None:
    """``(vertices, faces)`` of a binary PLY of the common layout, read as numpy views of
    ``data``; None for any other PLY (trimesh reads those).

    The layout: a ``vertex`` element of scalar properties among them ``x``, ``y``, ``z``,
    then a ``face`` element whose one list is its vertex indices, every face a triangle,
    and nothing after the faces. These are the triangles trimesh reads from such a file
    (``process=False``: the file's vertices and faces as they are), at a fraction of the
    cost; every other file (ASCII, polygons, other elements or lists, trailing bytes) takes
    the trimesh path. Call after :func:`_check_ply_header`.
    """
    header = _ply_header(data)
    if header is None:
        return None
    lines, offset = header
    order = None
    elements: list[tuple[str, int, list[tuple[str, str, str | None]]]] = []
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) >= 2:
            order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(words[1])
        elif words[0] == "element" and len(words) == 3:
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements and len(words) == 3 \
                and words[1] in _PLY_TYPES:
            elements[-1][2].append((words[2], _PLY_TYPES[words[1]], None))
        elif words[0] == "property" and elements and len(words) == 5 and words[1] == "list" \
                and words[2] in _PLY_TYPES and words[3] in _PLY_TYPES:
            elements[-1][2].append((words[4], _PLY_TYPES[words[2]], _PLY_TYPES[words[3]]))
        else:
            return None
    if order is None or [e[0] for e in elements] != ["vertex", "face"] or not elements[1][1]:
        return None  # (no faces: trimesh names what the file holds instead)
    (_, vertex_count, vertex_props), (_, face_count, face_props) = elements
    lists = [prop for prop in face_props if prop[2] is not None]
    names = [prop[0] for prop in vertex_props]
    if any(prop[2] is not None for prop in vertex_props) or not {"x", "y", "z"} <= {*names} \
            or len(lists) != 1 or lists[0][0] not in ("vertex_indices", "vertex_index") \
            or lists[0][2][0] not in "iu" or lists[0][1][0] not in "iu":
        return None
    fields: list[tuple[str, str] | tuple[str, str, tuple[int]]] = []
    for name, kind, index_kind in face_props:
        if index_kind is None:
            fields.append((f"scalar {name}", order + kind))
        else:  # every face a triangle: a count, then three indices
            fields += [("count", order + kind), ("indices", order + index_kind, (3,))]
    try:
        vertex_type = np.dtype([(name, order + kind) for name, kind, _ in vertex_props])
        face_type = np.dtype(fields)
    except (TypeError, ValueError):  # e.g. a property named twice
        return None
    if len(data) - offset != vertex_count * vertex_type.itemsize + face_count * face_type.itemsize:
        return None  # polygons, or bytes after the faces
    records = np.frombuffer(data, vertex_type, vertex_count, offset)
    faces = np.frombuffer(data, face_type, face_count, offset + records.nbytes)
    if face_count and not (faces["count"] == 3).all():
        return None
    coordinates = [records[axis] for axis in ("x", "y", "z")]
    float32 = all(c.dtype.kind == "f" and c.dtype.itemsize == 4 for c in coordinates)
    if names == ["x", "y", "z"] and float32 and order == "<":
        # The common file: a vertex is exactly three float32, so the records are the array.
        vertices = np.frombuffer(data, np.float32, 3 * vertex_count, offset).reshape(-1, 3)
    else:
        vertices = new_array((vertex_count, 3), np.float32 if float32 else np.float64)
        for axis, values in enumerate(coordinates):
            vertices[:, axis] = values
    index_type = faces.dtype["indices"].base
    indices = new_array((face_count, 3), np.int32 if index_type.kind == "i" and
                     index_type.itemsize <= 4 else np.int64)
    if index_type == indices.dtype and index_type.itemsize == 4 and face_count:
        # Each face's three indices as one item (wire.row_items): from records of odd size
        # ~2.5x faster than numpy's copy of the field (igea_loop1: 8 -> 3 ms).
        row_items(indices)[:] = row_items(faces["indices"])
    else:
        indices[...] = faces["indices"]
    return vertices, indices


def _check_off_header(data: bytes, max_triangles: int | None) -> None:
    text = data[:4096].decode("ascii", errors="replace")
    tokens: list[str] = []
    for line in text.splitlines():
        line = line.split("#", 1)[0]
        tokens.extend(line.split())
        if len(tokens) >= 4:
            break
    if not tokens or not re.fullmatch(r"(ST|C|N|4|n)?OFF", tokens[0]):
        return  # headerless OFF variants: trimesh decides
    try:
        vertices, faces = int(tokens[1]), int(tokens[2])
    except (IndexError, ValueError) as exc:
        raise UnreadableMesh("malformed OFF header: expected 'OFF' then vertex, face and "
                             "edge counts", format="off") from exc
    if vertices < 0 or faces < 0:
        raise UnreadableMesh("OFF header declares negative counts", format="off")
    _check_limit(faces, max_triangles)
    needed = 6 * vertices + 8 * faces - 1  # "x y z\n" and "3 a b c\n" at their shortest
    if needed > len(data):
        raise UnreadableMesh(
            f"truncated OFF: the header declares {vertices} vertices and {faces} faces, "
            f"which need at least {needed} bytes, but the file has {len(data)}",
            format="off", needed_bytes=int(needed), body_bytes=len(data))


def _check_stl_header(data: bytes, max_triangles: int | None) -> None:
    if len(data) >= 84:
        count = int.from_bytes(data[80:84], "little")
        if 84 + 50 * count == len(data):
            _check_limit(count, max_triangles)
            return
    if data.lstrip()[:5].lower() == b"solid":
        return  # ASCII STL: no declared sizes
    declared = int.from_bytes(data[80:84], "little") if len(data) >= 84 else None
    raise UnreadableMesh(
        "not an STL file: neither ASCII ('solid ...') nor a binary STL whose declared "
        f"triangle count ({declared}) matches its length ({len(data)} bytes)",
        format="stl", bytes=len(data))


# --------------------------------------------------------------------------------------
# validation


def _as_vertices(vertices: Any) -> np.ndarray:
    try:
        array = np.asarray(vertices)
    except Exception as exc:
        raise MeshError(f"vertices are not an array: {exc}") from exc
    if array.dtype.kind not in "fiu" or array.ndim != 2 or array.shape[1] != 3:
        raise MeshError(f"vertices must be a real (V, 3) array, got shape {array.shape} "
                        f"dtype {array.dtype}", shape=list(array.shape))
    return array


def _as_faces(faces: Any) -> np.ndarray:
    try:
        array = np.asarray(faces)
    except Exception as exc:
        raise MeshError(f"faces are not an array: {exc}") from exc
    if array.size == 0 and array.dtype.kind == "f":
        array = array.astype(np.int64)  # an empty list comes in as float64
    if array.dtype.kind not in "iu":
        raise MeshError(f"faces must be integer vertex indices, got dtype {array.dtype}",
                        dtype=str(array.dtype))
    if array.ndim != 2 or array.shape[1] != 3:
        raise MeshError(f"faces must have shape (F, 3), got {array.shape}",
                        shape=list(array.shape))
    return array


def _first(indices: Iterable[int]) -> list[int]:
    return [int(i) for i in list(indices)[:MAX_REPORTED]]


def _from_indexed(vertices: np.ndarray, faces: np.ndarray, drop_invalid: bool,
                  max_triangles: int | None, fmt: str | None) -> Triangles:
    """Validate indices first (a face must name existing vertices), then coordinates per
    vertex (cheaper than per triangle corner), and gather the float32 triangles."""
    count = int(faces.shape[0])
    if count == 0:
        raise EmptyMesh("the mesh has no triangles", format=fmt, triangles_in_source=0)
    _check_limit(count, max_triangles)
    nv = int(vertices.shape[0])
    if faces.min() < 0 or faces.max() >= nv:  # two reductions in the common case
        bad_index = ((faces < 0) | (faces >= nv)).any(axis=1)
        where = np.flatnonzero(bad_index)
        face = faces[where[0]]
        raise IndexOutOfRange(
            f"{where.size} of {count} faces refer to vertices that do not exist "
            f"(there are {nv} vertices; face {int(where[0])} is {face.tolist()}); "
            f"first offending triangles: {_first(where)}",
            format=fmt, triangles=_first(where), count=int(where.size), vertex_count=nv)
    bad_vertex_nonfinite, bad_vertex_range = _coordinate_masks(vertices)
    nonfinite = bad_vertex_nonfinite[faces].any(axis=1) if bad_vertex_nonfinite is not None \
        else None
    out_of_range = bad_vertex_range[faces].any(axis=1) if bad_vertex_range is not None \
        else None
    vertices32 = np.ascontiguousarray(vertices.astype(np.float32, copy=False) if (
        nonfinite is None and out_of_range is None) else _safe_float32(vertices))
    # Each vertex as one 12-byte item: a gather of items is ~2.5x faster than
    # ``vertices32[faces]``'s gather of rows (the same bytes).
    items = row_items(vertices32)

    def gather(keep: np.ndarray | None) -> np.ndarray:
        chosen = faces if keep is None else faces[keep]
        out = new_array(chosen.shape, items.dtype)
        _parallel_take(items, chosen, out)
        return out.view(np.float32).reshape(-1, 3, 3)

    return _finish(gather, count, nonfinite, out_of_range, drop_invalid, fmt)


#: Gathers of at least this many faces are split over two threads (numpy's take releases
#: the GIL): igea_loop1's 1M faces 15 -> 8 ms when the other core is free.
PARALLEL_GATHER_FACES = 1 << 18
#: Pieces of a parallel gather (``threads.run_pieces``: taken as each thread gets free).
GATHER_PIECES = 8


def _parallel_take(items: np.ndarray, faces: np.ndarray, out: np.ndarray) -> None:
    """``np.take(items, faces, out=out)`` for in-range ``faces``; when it is large, in
    ``GATHER_PIECES`` pieces on this thread and the helper (``threads.run_pieces``)."""
    count = faces.shape[0]
    if count < PARALLEL_GATHER_FACES:
        np.take(items, faces, out=out, mode="clip")  # in range (checked): no buffering
        return
    bounds = [count * k // GATHER_PIECES for k in range(GATHER_PIECES + 1)]

    def take_piece(k: int) -> None:
        a, b = bounds[k], bounds[k + 1]
        np.take(items, faces[a:b], out=out[a:b], mode="clip")

    run_pieces(GATHER_PIECES, take_piece)


def _from_array(array: np.ndarray, drop_invalid: bool, max_triangles: int | None,
                fmt: str | None, owned: bool = False) -> Triangles:
    """``owned``: ``array`` (a view of a buffer the caller hands over) may be used in
    place when it is writable float32."""
    if array.dtype.kind not in "fiu" or array.ndim != 3 or array.shape[1:] != (3, 3):
        raise MeshError(f"triangles must be a real (T, 3, 3) array, got shape {array.shape} "
                        f"dtype {array.dtype}", shape=list(array.shape), format=fmt)
    count = int(array.shape[0])
    if count == 0:
        raise EmptyMesh("the mesh has no triangles", format=fmt, triangles_in_source=0)
    _check_limit(count, max_triangles)
    flat = array.reshape(count, 9)
    nonfinite, out_of_range = _coordinate_masks(flat)
    source = array if nonfinite is None and out_of_range is None else _safe_float32(array)

    def gather(keep: np.ndarray | None) -> np.ndarray:
        chosen = source if keep is None else source[keep]
        # Always an owned, writeable array: a raw body arrives as a read-only view of the
        # request bytes, and the engine may hand the array to OpenCL as a host pointer.
        if chosen.dtype == np.float32 and chosen.flags.c_contiguous and \
                chosen.flags.writeable and (chosen.base is None or (owned and keep is None)):
            return chosen
        return np.array(chosen, dtype=np.float32, order="C")

    return _finish(gather, count, nonfinite, out_of_range, drop_invalid, fmt)


def _coordinate_masks(rows: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Per row: any non-finite coordinate; any finite coordinate beyond the limit.

    ``None`` stands for "no row is bad", so the common case allocates nothing more. The
    range is checked on the input's values *before* any cast to float32, so 1e300 is
    reported as out of range, not as the infinity float32 would make it; and every
    comparison is made in float64, whatever the dtype and byte order: in the input's own
    dtype the limit itself may not exist (float16's 2^100 is infinity, so an infinity would
    compare within it).
    """
    if rows.size == 0:
        return None, None
    # The common case in two reductions and no temporaries: NaN propagates through
    # min/max, and an infinity or an out-of-range value lands outside the limits.
    low, high = float(rows.min()), float(rows.max())
    if low >= -MAX_ABS_COORDINATE and high <= MAX_ABS_COORDINATE:
        return None, None
    if rows.dtype.kind in "iu":
        beyond = np.abs(rows.astype(np.float64)) > MAX_ABS_COORDINATE
        return None, (beyond.any(axis=1) if beyond.any() else None)
    finite = np.isfinite(rows)
    nonfinite = None
    if not finite.all():
        nonfinite = ~finite.all(axis=1)
    out_of_range = None
    if float(np.finfo(rows.dtype).max) > MAX_ABS_COORDINATE:  # else only infinities beyond
        with np.errstate(invalid="ignore"):  # NaN compares False
            beyond = np.abs(rows) > rows.dtype.type(MAX_ABS_COORDINATE)  # exact: 2^100
        out_of_range = beyond.any(axis=1) if beyond.any() else None
    return nonfinite, out_of_range


def _safe_float32(values: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):
        return values.astype(np.float32)


def _finish(gather: Any, count: int, nonfinite: np.ndarray | None,
            out_of_range: np.ndarray | None, drop_invalid: bool,
            fmt: str | None) -> Triangles:
    if nonfinite is None and out_of_range is None:
        return Triangles(gather(None), 0, count, fmt)
    if not drop_invalid:
        if nonfinite is not None:
            where = np.flatnonzero(nonfinite)
            raise NonFiniteCoordinates(
                f"{where.size} of {count} triangles have NaN or infinite coordinates; "
                f"first offending triangles: {_first(where)} (drop_invalid drops them)",
                format=fmt, triangles=_first(where), count=int(where.size))
        where = np.flatnonzero(out_of_range)
        raise CoordinateOutOfRange(
            f"{where.size} of {count} triangles have coordinates beyond ±2^100 "
            f"(|x| ≤ {MAX_ABS_COORDINATE:.6g}); first offending triangles: {_first(where)} "
            "(drop_invalid drops them)",
            format=fmt, triangles=_first(where), count=int(where.size),
            max_abs_coordinate=MAX_ABS_COORDINATE)
    bad = np.zeros(count, dtype=bool)
    for mask in (nonfinite, out_of_range):
        if mask is not None:
            bad |= mask
    keep = np.flatnonzero(~bad)
    dropped = count - int(keep.size)
    if keep.size == 0:
        raise EmptyMesh(f"all {count} triangles have non-finite or out-of-range "
                        "coordinates and were dropped: no triangles left",
                        format=fmt, triangles_in_source=count, dropped=dropped)
    return Triangles(gather(keep), dropped, count, fmt, keep.astype(np.int64))
