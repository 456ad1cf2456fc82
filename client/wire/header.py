"""Reading a blob's header and trailer: magic, byte order, version, layout tag, counts, and
(version 2) the statistics' length from the trailer, checked against the blob's length."""

from __future__ import annotations

import struct

from ..errors import FormatError
from .checks import byte_view
from .layout import (
    BYTE_ORDER_MARK,
    HEADER_SIZE,
    HEADER_STRUCT,
    INT32_MAX,
    LAYOUT_BVH2,
    LAYOUT_INSTANCED,
    MAGIC,
    READ_VERSIONS,
    STATS_ROOM,
    TRAILER_SIZE,
    TRAILER_STRUCT,
    Header,
    section_layout,
)


def _explain_bad_magic(head: bytes) -> str:
    if head.lstrip()[:1] in (b"{", b"["):
        return "this is JSON, not a BVH blob (statistics or an error body?)"
    if head[1:4] == b"BVH":
        return (f"the magic is damaged ({head[:8]!r}): line endings or the high bit were "
                "rewritten (text-mode transfer?)")
    return f"not a clbvh BVH blob (magic {head[:8]!r}, expected {MAGIC!r})"


def check_preamble(view: memoryview) -> bytes:
    """Check the first 24 bytes every layout shares (length, magic, byte order, version);
    return the layout tag."""
    if len(view) < HEADER_SIZE:
        if bytes(view[: len(MAGIC)]) != MAGIC[: len(view)]:
            raise FormatError(_explain_bad_magic(bytes(view[:8])))
        raise FormatError(f"truncated: {len(view)} bytes, the header alone is {HEADER_SIZE}")
    magic, version, byte_order, _, layout = struct.unpack_from("<8sH2sI8s", view, 0)
    if magic != MAGIC:
        raise FormatError(_explain_bad_magic(bytes(view[:16])))
    if byte_order != BYTE_ORDER_MARK:
        if byte_order == BYTE_ORDER_MARK[::-1]:
            raise FormatError("big-endian blob: the format is little-endian only")
        raise FormatError(f"bad byte-order mark {byte_order!r}, expected {BYTE_ORDER_MARK!r}")
    if version not in READ_VERSIONS:
        known = ", ".join(str(v) for v in READ_VERSIONS)
        raise FormatError(
            f"format version {version} is not supported (this reader knows {known})"
        )
    return bytes(layout)


def read_header(data: bytes | bytearray | memoryview) -> Header:
    """Parse and check the header alone (magic, byte order, version, layout, reserved)."""
    view = byte_view(data)
    check_preamble(view)
    (_magic, version, _byte_order, reserved0, layout, node_count, interior_count, prim_count,
     triangle_count, stats_length, total_length, reserved1) = HEADER_STRUCT.unpack_from(view, 0)
    if layout == LAYOUT_INSTANCED:
        raise FormatError("this is a two-level instanced blob (layout 'inst'), not a bvh2 "
                          "tree: decode it with decode_instanced (InstancedBVH.from_bytes)")
    if layout != LAYOUT_BVH2:
        raise FormatError(f"unknown node layout {layout!r}, expected {LAYOUT_BVH2!r}")
    if reserved0 or reserved1 or (version == 2 and (stats_length or total_length)):
        raise FormatError("reserved header fields are not zero")
    for label, value in (("node", node_count), ("prim", prim_count),
                         ("triangle", triangle_count)):
        if value > INT32_MAX:
            raise FormatError(f"{label} count {value} exceeds the int32 indices of the format")
    if version == 2:  # the lengths are in the trailer, at the end of the whole blob
        stats_length, total_length = _read_trailer(view, node_count, interior_count,
                                                   prim_count)
    return Header(version, layout, node_count, interior_count, prim_count, triangle_count,
                  stats_length, total_length)


def _read_trailer(view: memoryview, node_count: int, interior_count: int,
                  prim_count: int) -> tuple[int, int]:
    """Version 2: ``(stats_length, total_length)`` from the trailer (the last 16 bytes),
    checked against the blob's length, which it must give exactly."""
    arrays = section_layout(node_count, interior_count, prim_count, 0, 2)
    smallest = arrays.total_length  # with no statistics at all
    if len(view) < smallest:
        raise FormatError(f"truncated: {len(view)} bytes, the header's counts need at least "
                          f"{smallest}")
    stats_length, reserved, _ = TRAILER_STRUCT.unpack_from(view, len(view) - TRAILER_SIZE)
    total = section_layout(node_count, interior_count, prim_count, stats_length,
                           2).total_length
    if total != len(view):
        raise FormatError(
            f"inconsistent counts or length: the blob has {len(view)} bytes, the header's "
            f"counts and the trailer's statistics length ({stats_length}) make {total} "
            "(truncated, trailing bytes, or wrong counts)")
    if reserved:
        raise FormatError("the trailer's reserved field is not zero")
    return stats_length, total


def expected_length(head: bytes | bytearray | memoryview) -> int:
    """From a blob's first ``HEADER_SIZE`` bytes, how long it will probably be: exact for
    version 1 and containers (their ``total_length``); for version 2 its arrays plus room
    for the statistics. Only a size for a receive buffer: nothing is checked but the
    preamble (``FormatError`` if it is not a blob)."""
    view = byte_view(head)
    layout_tag = check_preamble(view)
    (_, version, _, _, _, node_count, interior_count, prim_count, _, _, total_length,
     _) = HEADER_STRUCT.unpack_from(view, 0)
    if version == 1 or layout_tag != LAYOUT_BVH2:
        return int(total_length)
    arrays = section_layout(node_count, interior_count, prim_count, 0, 2)
    return arrays.total_length + STATS_ROOM


def decode_triangle_count(data: bytes | bytearray | memoryview) -> int:
    """The number of input triangles a blob's ``prim_index`` refers to (header only)."""
    return read_header(data).triangle_count


def peek_layout(data: bytes | bytearray | memoryview) -> bytes:
    """The layout tag of a blob (``LAYOUT_BVH2`` or ``LAYOUT_INSTANCED``), after checking
    its magic, byte order and version; the rest is not looked at."""
    layout = check_preamble(byte_view(data))
    if layout not in (LAYOUT_BVH2, LAYOUT_INSTANCED):
        raise FormatError(f"unknown layout {layout!r}, expected {LAYOUT_BVH2!r} or "
                          f"{LAYOUT_INSTANCED!r}")
    return layout
