"""The bytes' arrangement of a bvh2 blob: constants, the header and trailer structs, the
node record, and where each section starts (docs/FORMAT.md)."""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

#: First 8 bytes of every blob. Same design as PNG's signature: a high-bit byte (7-bit
#: channels), CR LF (CRLF -> LF conversion), ^Z (DOS ``type``), LF (LF -> CRLF conversion).
MAGIC = b"\x89BVH\r\n\x1a\n"
#: The version this writer writes. Version 2 puts the statistics after the arrays, so a
#: writer can send a tree's arrays before its statistics exist (docs/FORMAT.md).
FORMAT_VERSION = 2
#: Versions this reader decodes.
READ_VERSIONS = (1, 2)
#: u16 0xFEFF written little-endian. Read as FE FF it means a big-endian writer.
BYTE_ORDER_MARK = b"\xff\xfe"
#: The node layout tag of a tree (32-byte records, see ``NODE_DTYPE``).
LAYOUT_BVH2 = b"bvh2\0\0\0\0"
#: The layout tag of a two-level container (``encode_instanced``; docs/FORMAT.md).
LAYOUT_INSTANCED = b"inst\0\0\0\0"

ALIGNMENT = 16
CHECKSUM_SIZE = 4
#: Version 2 ends in a 16-byte trailer: u64 stats_length, u32 reserved (0), u32 checksum.
TRAILER_STRUCT = struct.Struct("<QII")
TRAILER_SIZE = TRAILER_STRUCT.size  # 16
#: Room a version 2 writer leaves for the statistics before it knows them (more is copied).
STATS_ROOM = 64 << 10
HEADER_STRUCT = struct.Struct("<8sH2sI8sIIIIQQQ")
HEADER_SIZE = HEADER_STRUCT.size  # 64
INT32_MAX = 2**31 - 1

NODE_DTYPE = np.dtype(
    [
        ("min", "<f4", (3,)),
        ("max", "<f4", (3,)),
        ("right_or_first", "<i4"),
        ("count", "<i4"),
    ]
)
"""One "bvh2" node record, 32 bytes, little-endian:

======  ====  ================  =======  ===============================================
offset  size  field             type     meaning
======  ====  ================  =======  ===============================================
0       12    min               3×f32    lower corner of the node's box (x, y, z)
12      12    max               3×f32    upper corner
24      4     right_or_first    i32      interior: index of the second child (the first
                                         child is always ``right_or_first - 1``);
                                         leaf: first slot in ``prim_index``
28      4     count             i32      interior: 0; leaf: number of primitives (≥ 1)
======  ====  ================  =======  ===============================================

``count`` is exactly the engine's ``count`` array, so it decodes as a view. The engine's
``first`` of an interior node (its subtree's first slot) does not fit the record; it travels
in the ``interior_first`` section.
"""
assert NODE_DTYPE.itemsize == 32


def align16(offset: int) -> int:
    return (offset + ALIGNMENT - 1) // ALIGNMENT * ALIGNMENT


@dataclass(frozen=True)
class SectionLayout:
    """Byte offsets of every section, derived from the header's counts (none are stored)."""

    stats_offset: int
    stats_length: int
    nodes_offset: int
    interior_first_offset: int
    prim_index_offset: int
    #: End of the prim_index section: version 2 knows every byte before it without the
    #: statistics.
    arrays_end: int
    checksum_offset: int
    total_length: int
    version: int = FORMAT_VERSION

    @property
    def trailer_offset(self) -> int:
        """Version 2: where the trailer starts (``total_length - 16``)."""
        return self.total_length - TRAILER_SIZE


def section_layout(
    node_count: int, interior_count: int, prim_count: int, stats_length: int,
    version: int = FORMAT_VERSION,
) -> SectionLayout:
    """Where each section starts for these counts (the single source of the layout).

    Version 1: header, statistics, nodes, interior_first, prim_index, checksum.
    Version 2: header, nodes, interior_first, prim_index, statistics, trailer.
    """
    if version == 1:
        stats_offset = HEADER_SIZE
        nodes_offset = align16(stats_offset + stats_length)
    else:
        nodes_offset = HEADER_SIZE
    interior_first_offset = nodes_offset + NODE_DTYPE.itemsize * node_count
    prim_index_offset = align16(interior_first_offset + 4 * interior_count)
    arrays_end = prim_index_offset + 4 * prim_count
    if version == 1:
        checksum_offset = arrays_end
    else:
        stats_offset = align16(arrays_end)
        checksum_offset = align16(stats_offset + stats_length) + TRAILER_SIZE - CHECKSUM_SIZE
    return SectionLayout(
        stats_offset=stats_offset,
        stats_length=stats_length,
        nodes_offset=nodes_offset,
        interior_first_offset=interior_first_offset,
        prim_index_offset=prim_index_offset,
        arrays_end=arrays_end,
        checksum_offset=checksum_offset,
        total_length=checksum_offset + CHECKSUM_SIZE,
        version=version,
    )


@dataclass(frozen=True)
class Header:
    """The fixed 64-byte header, after its magic, byte order, version and tag were checked."""

    version: int
    layout: bytes
    node_count: int
    interior_count: int
    prim_count: int
    triangle_count: int
    stats_length: int
    total_length: int
