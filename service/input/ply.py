"""PLY: the declared sizes in the header checked against the body before parsing, and the common
binary layout (float vertices, triangle faces) read as numpy views instead of through trimesh."""

from __future__ import annotations

from typing import Any

import numpy as np
from clbvh.client.memory import host_array as new_array
from clbvh.client.memory import row_items

from ..engine.errors import (
    UnreadableMesh,
)
from .validate import check_limit

# A PLY header longer than this is not a header: refuse instead of scanning the body.
_MAX_PLY_HEADER = 1 << 16


_PLY_SIZES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1,
    "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
    "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
    "double": 8, "float64": 8,
}


def ply_header(data: bytes | memoryview) -> tuple[list[str], int] | None:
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


def check_ply_header(data: bytes | memoryview, max_triangles: int | None) -> None:
    header = ply_header(data)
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
            check_limit(count, max_triangles)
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


def binary_ply(data: bytes | memoryview) -> tuple[np.ndarray, np.ndarray] | None:
    """``(vertices, faces)`` of a binary PLY of the common layout, read as numpy views of
    ``data``; None for any other PLY (trimesh reads those).

    The layout: a ``vertex`` element of scalar properties among them ``x``, ``y``, ``z``,
    then a ``face`` element whose one list is its vertex indices, every face a triangle,
    and nothing after the faces. These are the triangles trimesh reads from such a file
    (``process=False``: the file's vertices and faces as they are), at a fraction of the
    cost; every other file (ASCII, polygons, other elements or lists, trailing bytes) takes
    the trimesh path. Call after :func:`check_ply_header`.
    """
    header = ply_header(data)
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
        # Each face's three indices as one 12-byte item: numpy copies items from records of
        # odd size far faster than it copies the field value by value.
        row_items(indices)[:] = row_items(faces["indices"])
    else:
        indices[...] = faces["indices"]
    return vertices, indices
