"""Formats read through trimesh (OBJ, STL, OFF, glTF, and PLYs of other layouts): the loader
with every trimesh exception made an ``UnreadableMesh``, scene flattening, and the OFF and STL
header guards (declared sizes checked before parsing)."""

from __future__ import annotations

import re
from typing import Any

import numpy as np

from ..engine.errors import (
    EmptyMesh,
    MeshError,
    UnreadableMesh,
    UnsupportedFormat,
)
from .ply import check_ply_header
from .validate import as_faces, as_vertices, check_limit


def trimesh_load(loader: Any, fmt: str) -> Any:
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


def flatten(obj: Any, max_triangles: int | None, *, from_file: bool,
             fmt: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices float64, faces int64)`` of a Trimesh, or of a Scene with every instance
    transformed into world space (in the scene graph's node order).

    The total face count over all instances is checked against ``max_triangles`` before
    anything is concatenated: a glTF instancing one mesh a million times is small on the
    wire and huge once flattened.
    """
    import trimesh

    if isinstance(obj, trimesh.Trimesh):
        return as_vertices(obj.vertices), as_faces(obj.faces)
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
    check_limit(total, max_triangles)
    try:
        vertex_parts: list[np.ndarray] = []
        face_parts: list[np.ndarray] = []
        offset = 0
        for transform, geometry in instances:
            vertices = as_vertices(geometry.vertices)
            faces = as_faces(geometry.faces)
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


def check_declared_sizes(data: bytes, fmt: str, max_triangles: int | None) -> None:
    """Refuse, before parsing, a header whose declared sizes the body cannot hold."""
    if fmt == "ply":
        check_ply_header(data, max_triangles)
    elif fmt == "off":
        _check_off_header(data, max_triangles)
    elif fmt == "stl":
        _check_stl_header(data, max_triangles)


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
    check_limit(faces, max_triangles)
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
            check_limit(count, max_triangles)
            return
    if data.lstrip()[:5].lower() == b"solid":
        return  # ASCII STL: no declared sizes
    declared = int.from_bytes(data[80:84], "little") if len(data) >= 84 else None
    raise UnreadableMesh(
        "not an STL file: neither ASCII ('solid ...') nor a binary STL whose declared "
        f"triangle count ({declared}) matches its length ({len(data)} bytes)",
        format="stl", bytes=len(data))
