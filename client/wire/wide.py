"""Wide trees (layouts "bvh4" and "bvh8", docs/FORMAT.md "Wide trees"): the writer
``encode_wide``, the reader ``decode_wide`` and the checks ``check_wide``.

A wide blob: the 64-byte header (tag ``bvh4``/``bvh8``, its lengths in the header as for
containers), the statistics, N node records of ``32 + 4 W`` bytes (``wide_node_dtype``),
``prim_index``, and the CRC-32 of every byte before it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..checksum import crc32
from ..errors import FormatError
from .checks import (
    byte_view,
    check_boxes,
    check_checksum,
    check_distinct,
    check_leaves_tile,
    check_padding,
    fail_at,
    wire_array,
)
from .header import check_preamble
from .layout import (
    BYTE_ORDER_MARK,
    CHECKSUM_SIZE,
    FORMAT_VERSION,
    HEADER_SIZE,
    HEADER_STRUCT,
    INT32_MAX,
    MAGIC,
    WIDE_LAYOUTS,
    align16,
)
from .statistics import decode_stats, encode_stats

LAYOUT_OF_WIDTH = {width: tag for tag, width in WIDE_LAYOUTS.items()}
#: The arrays of a wide tree, in the order of ``WideBVH.to_npz``.
WIDE_ARRAY_NAMES = ("node_min", "node_max", "children", "first", "count", "prim_index")


def wide_node_dtype(width: int) -> np.dtype:
    """One wide node record, ``32 + 4 W`` bytes, little-endian: ``min`` 3×f32, ``max``
    3×f32, ``first`` i32, ``count`` i32, ``children`` W×i32 (docs/FORMAT.md)."""
    return np.dtype([("min", "<f4", (3,)), ("max", "<f4", (3,)), ("first", "<i4"),
                     ("count", "<i4"), ("children", "<i4", (width,))])


@dataclass(frozen=True)
class WideLayout:
    """Byte offsets of a wide blob, from its counts."""

    stats_offset: int
    nodes_offset: int
    prim_index_offset: int
    checksum_offset: int
    total_length: int


def wide_layout(width: int, node_count: int, prim_count: int, stats_length: int) -> WideLayout:
    """Header, statistics, (16-aligned) node records, prim_index, checksum."""
    nodes_offset = align16(HEADER_SIZE + stats_length)
    prim_index_offset = nodes_offset + wide_node_dtype(width).itemsize * node_count
    checksum_offset = prim_index_offset + 4 * prim_count
    return WideLayout(HEADER_SIZE, nodes_offset, prim_index_offset, checksum_offset,
                      checksum_offset + CHECKSUM_SIZE)


@dataclass(frozen=True)
class DecodedWide:
    """A decoded wide blob: the six arrays (views on the blob), statistics, W and T."""

    width: int
    arrays: dict[str, np.ndarray]
    stats: dict[str, object]
    triangle_count: int


def check_wide(arrays: Mapping[str, np.ndarray], triangle_count: int | None = None) -> int:
    """Raise :class:`FormatError` unless the arrays are a wide tree a traversal can trust;
    returns W. Checked: dtypes and shapes; children in range or -1, packed first, after
    their parent, every node but the root reached exactly once; a leaf (count >= 1) has no
    children, an interior node (count 0) at least two, and the first slot of its first
    child; the leaves tile ``prim_index``, whose entries are distinct and < T; boxes finite,
    min <= max, each child's box inside its parent's (exact float32 comparisons)."""
    children = wire_array(arrays, "children", np.int32, (-1, -1))
    node_count, width = children.shape
    if width not in LAYOUT_OF_WIDTH:
        raise FormatError(f"children has {width} columns, expected 4 or 8")
    if node_count == 0:
        raise FormatError("a BVH needs at least one node (the root)")
    if node_count > INT32_MAX:
        raise FormatError("node count exceeds the int32 indices of the format")
    node_min = wire_array(arrays, "node_min", np.float32, (node_count, 3))
    node_max = wire_array(arrays, "node_max", np.float32, (node_count, 3))
    first = wire_array(arrays, "first", np.int32, (node_count,))
    count = wire_array(arrays, "count", np.int32, (node_count,))
    prim_index = wire_array(arrays, "prim_index", np.int32, (-1,))
    prim_count = prim_index.shape[0]
    triangle_count = prim_count if triangle_count is None else int(triangle_count)
    check_boxes(node_min, node_max)

    fail_at(count < 0, "has a negative count")
    present = children >= 0
    fail_at((children < -1).any(axis=1) | (children >= node_count).any(axis=1),
            f"has a child outside [0, {node_count}) and not -1")
    fail_at((~present[:, :-1] & present[:, 1:]).any(axis=1), "has a child after a -1")
    n_children = present.sum(axis=1)
    leaf = count > 0
    fail_at(leaf & (n_children > 0), "is a leaf (count >= 1) with children")
    fail_at(~leaf & (n_children < 2), "is an interior node (count 0) with fewer than 2 "
            "children")
    parent = np.repeat(np.arange(node_count), n_children)
    child = children[present]  # row by row: the same order as ``parent``
    bad = child <= parent
    if bad.any():
        raise FormatError(f"node {int(parent[bad][0])} has a child {int(child[bad][0])} "
                          "that does not come after it")
    reached = np.bincount(child, minlength=node_count)
    if child.size != node_count - 1 or (reached[1:] != 1).any():
        node = int(np.flatnonzero(reached[1:] != 1)[0]) + 1 if (reached[1:] != 1).any() else 0
        raise FormatError(f"node {node} is reached {int(reached[node])} times, not once "
                          "(every node but the root has exactly one parent)")
    # Each child's box inside its parent's, exactly.
    outside = ((node_min[child] < node_min[parent]) | (node_max[child] > node_max[parent]))
    bad = outside.any(axis=1)
    if bad.any():
        raise FormatError(f"node {int(child[bad][0])}'s box is not inside its parent "
                          f"{int(parent[bad][0])}'s")

    leaf_first, leaf_count = first[leaf], count[leaf]
    if ((leaf_first < 0) | (leaf_first > prim_count - leaf_count)).any():
        raise FormatError(f"a leaf's primitive range lies outside prim_index [0, {prim_count})")
    held = int(leaf_count.sum(dtype=np.int64))
    if held != prim_count:
        raise FormatError(f"leaves hold {held} primitives, prim_index has {prim_count}")
    check_leaves_tile(leaf_first, leaf_count, prim_count)
    fail_at(~leaf & (first != first[np.maximum(children[:, 0], 0)]),
            "has a first that is not its first child's")
    if prim_count and (prim_index.min() < 0 or prim_index.max() >= triangle_count):
        raise FormatError(f"prim_index has values outside [0, {triangle_count})")
    check_distinct(prim_index, triangle_count)
    return width


def encode_wide(arrays: Mapping[str, np.ndarray], stats: Mapping[str, object] | None = None,
                *, triangle_count: int | None = None, check_tree: bool = True) -> bytes:
    """The wide blob of the six arrays (``WIDE_ARRAY_NAMES``); ``check_tree`` runs
    :func:`check_wide` first."""
    children = wire_array(arrays, "children", np.int32, (-1, -1))
    node_count, width = children.shape
    prim_index = wire_array(arrays, "prim_index", np.int32, (-1,))
    triangle_count = prim_index.shape[0] if triangle_count is None else int(triangle_count)
    if check_tree:
        check_wide(arrays, triangle_count)
    elif width not in LAYOUT_OF_WIDTH:
        raise FormatError(f"children has {width} columns, expected 4 or 8")
    if max(node_count, prim_index.shape[0], triangle_count) > INT32_MAX:
        raise FormatError("counts exceed the int32 indices of the format")
    raw_stats = encode_stats(stats)
    layout = wide_layout(width, node_count, prim_index.shape[0], len(raw_stats))
    count = wire_array(arrays, "count", np.int32, (node_count,))
    out = bytearray(layout.total_length)
    HEADER_STRUCT.pack_into(out, 0, MAGIC, FORMAT_VERSION, BYTE_ORDER_MARK, 0,
                            LAYOUT_OF_WIDTH[width], node_count,
                            int(np.count_nonzero(count)), prim_index.shape[0], triangle_count,
                            len(raw_stats), layout.total_length, 0)
    out[layout.stats_offset: layout.stats_offset + len(raw_stats)] = raw_stats
    records = np.frombuffer(out, wide_node_dtype(width), node_count, layout.nodes_offset)
    records["min"] = wire_array(arrays, "node_min", np.float32, (node_count, 3))
    records["max"] = wire_array(arrays, "node_max", np.float32, (node_count, 3))
    records["first"] = wire_array(arrays, "first", np.int32, (node_count,))
    records["count"] = count
    records["children"] = children
    out[layout.prim_index_offset: layout.checksum_offset] = (
        prim_index.astype("<i4", copy=False).tobytes())
    out[layout.checksum_offset:] = crc32(memoryview(out)[: layout.checksum_offset]).to_bytes(
        4, "little")
    return bytes(out)


def decode_wide(data: bytes | bytearray | memoryview, *, verify_checksum: bool = True,
                check_tree: bool = True) -> DecodedWide:
    """The arrays, statistics, W and T of a wide blob; raises :class:`FormatError` if it is
    invalid. ``node_min``, ``node_max``, ``first``, ``count`` and ``children`` are strided
    views of the records, ``prim_index`` a view (read-only when ``data`` is ``bytes``)."""
    view = byte_view(data)
    tag = check_preamble(view)
    if tag not in WIDE_LAYOUTS:
        raise FormatError(f"layout {tag!r} is not a wide tree (bvh4 or bvh8)")
    width = WIDE_LAYOUTS[tag]
    (_magic, _version, _bom, reserved0, _tag, node_count, leaf_count, prim_count,
     triangle_count, stats_length, total_length, reserved1) = HEADER_STRUCT.unpack_from(view, 0)
    if reserved0 or reserved1:
        raise FormatError("reserved header fields are not zero")
    if len(view) != total_length:
        problem = "truncated" if len(view) < total_length else "trailing bytes"
        raise FormatError(f"{problem}: {len(view)} bytes, the header says {total_length}")
    layout = wide_layout(width, node_count, prim_count, stats_length)
    if layout.total_length != total_length:
        raise FormatError(f"inconsistent counts: nodes={node_count}, prims={prim_count}, "
                          f"stats={stats_length} bytes need {layout.total_length} bytes, the "
                          f"header says {total_length}")
    if verify_checksum:
        check_checksum(view, layout.checksum_offset)
    if node_count == 0:
        raise FormatError("a BVH needs at least one node (the root)")
    check_padding(view, layout.stats_offset + stats_length, layout.nodes_offset)
    stats = decode_stats(view[layout.stats_offset: layout.stats_offset + stats_length])
    records = np.frombuffer(view, wide_node_dtype(width), node_count, layout.nodes_offset)
    prim_index = (np.frombuffer(view, "<i4", prim_count, layout.prim_index_offset)
                  if prim_count else np.empty(0, np.int32))
    arrays = {"node_min": records["min"], "node_max": records["max"],
              "children": records["children"], "first": records["first"],
              "count": records["count"], "prim_index": prim_index}
    if int(np.count_nonzero(records["count"])) != leaf_count:
        raise FormatError(f"the header counts {leaf_count} leaves, the records "
                          f"{int(np.count_nonzero(records['count']))}")
    if check_tree:
        check_wide(arrays, triangle_count)
    return DecodedWide(width, arrays, stats, int(triangle_count))
