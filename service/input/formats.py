"""The mesh formats clbvh reads: their names and aliases, and what the first bytes announce."""

from __future__ import annotations

import re

from ..engine.errors import (
    UnsupportedFormat,
)

#: Formats read through trimesh.
TRIMESH_FORMATS = ("ply", "obj", "stl", "off", "glb", "gltf")


#: Every format :func:`load_triangles` accepts.
FORMATS = (*TRIMESH_FORMATS, "npy", "raw")


ALIASES = {"gltf-binary": "glb", "tri": "raw", "triangles": "raw", "f32": "raw"}


def normalize_format(format: str) -> str:
    """``".PLY"`` → ``"ply"``; an unknown name → :class:`UnsupportedFormat` naming it."""
    name = str(format).strip().lower().lstrip(".")
    name = ALIASES.get(name, name)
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
