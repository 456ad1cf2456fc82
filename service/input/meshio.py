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

Scenes that should stay instanced (``input/scenes.py``) are read with
:func:`load_scene`, which returns the trimesh ``Scene`` unflattened; :func:`scene_triangles`
flattens such a scene exactly as :func:`load_triangles` would have flattened its file.

Formats: ``ply``, ``obj``, ``stl``, ``off``, ``glb``, ``gltf`` (through trimesh, always with
``process=False`` so the triangles are exactly those in the file, in file order),
``npy`` (a ``(T, 3, 3)`` array, never unpickled) and ``raw`` (little-endian float32,
36 bytes per triangle, no header).

Headers that declare sizes (PLY, OFF, binary STL, NPY, raw length) are checked against the
body length and ``max_triangles`` before anything is parsed, so a 100-byte body declaring
10^12 faces fails fast instead of allocating.

The steps live one per module: ``formats`` (names, aliases, sniffing), ``ply`` and
``trimesh_io`` (parsers and their header guards), ``arrays`` (raw, npy), ``validate``
(indices, coordinates, the float32 gather).
"""

from __future__ import annotations

import io
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..engine.coordinates import MAX_ABS_COORDINATE
from ..engine.errors import EmptyMesh, UnreadableMesh, UnsupportedFormat
from .arrays import from_npy, from_raw
from .formats import ALIASES, FORMATS, normalize_format, sniff_format
from .ply import binary_ply, check_ply_header
from .trimesh_io import check_declared_sizes, flatten, trimesh_load
from .validate import MAX_REPORTED, Triangles, as_faces, as_vertices, from_array, from_indexed

__all__ = ["FORMATS", "MAX_ABS_COORDINATE", "MAX_REPORTED", "Triangles", "load_scene",
           "load_triangles", "normalize_format", "scene_triangles", "sniff_format"]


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
        vertices, faces = flatten(source, max_triangles, from_file=False)
        return from_indexed(vertices, faces, drop_invalid, max_triangles, fmt)
    if isinstance(source, np.ndarray):
        return from_array(source, drop_invalid, max_triangles, fmt)
    if isinstance(source, tuple | list) and len(source) == 2:
        vertices, faces = source
        return from_indexed(as_vertices(vertices), as_faces(faces), drop_invalid,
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
            suffix = ALIASES.get(suffix, suffix)
            fmt = suffix if suffix in FORMATS else None
        if fmt == "gltf":  # sibling buffer files resolve only when trimesh has the path
            return trimesh_load(lambda t: t.load_scene(str(path), file_type="gltf",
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
    return trimesh_load(
        lambda t: t.load_scene(io.BytesIO(data), file_type=fmt, process=False), fmt)


def scene_triangles(scene: Any, format: str | None = None, *, drop_invalid: bool = False,
                    max_triangles: int | None = None) -> Triangles:
    """A scene read by :func:`load_scene`, flattened and validated exactly as
    :func:`load_triangles` flattens and validates the file it came from."""
    vertices, faces = flatten(scene, max_triangles, from_file=True, fmt=format)
    return from_indexed(vertices, faces, drop_invalid, max_triangles, format)


def _from_path(path: Path, fmt: str | None, drop_invalid: bool,
               max_triangles: int | None) -> Triangles:
    try:
        if fmt is None:
            suffix = path.suffix.lower().lstrip(".")
            suffix = ALIASES.get(suffix, suffix)
            fmt = suffix if suffix in FORMATS else None
        if fmt == "gltf":
            # A .gltf may name buffers in sibling files: let trimesh resolve them relative
            # to the file, which only works when it is given the path.
            scene = trimesh_load(lambda t: t.load_scene(str(path), file_type="gltf",
                                                         process=False), "gltf")
            vertices, faces = flatten(scene, max_triangles, from_file=True, fmt="gltf")
            return from_indexed(vertices, faces, drop_invalid, max_triangles, "gltf")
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
        return from_raw(data, drop_invalid, max_triangles, copy)
    if fmt == "ply":
        check_ply_header(data, max_triangles)
        indexed = binary_ply(data)  # the common binary layout, without trimesh
        if indexed is not None:
            return from_indexed(*indexed, drop_invalid, max_triangles, fmt)
    data = bytes(data)
    if fmt == "npy":
        return from_npy(data, drop_invalid, max_triangles)
    if fmt != "ply":  # a PLY header was checked above
        check_declared_sizes(data, fmt, max_triangles)
    scene = trimesh_load(
        lambda t: t.load_scene(io.BytesIO(data), file_type=fmt, process=False), fmt)
    vertices, faces = flatten(scene, max_triangles, from_file=True, fmt=fmt)
    return from_indexed(vertices, faces, drop_invalid, max_triangles, fmt)
