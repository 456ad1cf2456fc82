"""Writing a bvh2 blob: ``encode``, ``encode_buffer`` and the streaming ``BlobWriter``."""

from __future__ import annotations

import struct
from collections.abc import Callable, Mapping

import numpy as np

from ..checksum import crc32
from ..errors import FormatError
from ..memory import host_buffer, row_items
from .checks import check_structure, fail_at, wire_array
from .layout import (
    BYTE_ORDER_MARK,
    FORMAT_VERSION,
    HEADER_SIZE,
    HEADER_STRUCT,
    INT32_MAX,
    LAYOUT_BVH2,
    MAGIC,
    NODE_DTYPE,
    READ_VERSIONS,
    STATS_ROOM,
    TRAILER_SIZE,
    TRAILER_STRUCT,
    align16,
    section_layout,
)
from .statistics import encode_stats


def encode(
    arrays: Mapping[str, np.ndarray],
    stats: Mapping[str, object] | None = None,
    *,
    triangle_count: int | None = None,
    check_tree: bool = True,
    version: int = FORMAT_VERSION,
) -> bytes:
    """Serialise the engine's seven arrays and statistics as one wire blob.

    ``triangle_count`` is the number of input triangles that ``prim_index`` refers to
    (default: ``len(prim_index)``, true whenever every triangle sits in one leaf; pass it
    when triangles were dropped). Arrays that do not describe a valid "bvh2" tree (siblings
    not adjacent, children before parents, leaf ranges outside ``prim_index`` …) raise
    :class:`FormatError`, because their decoding would not give them back.
    ``check_tree=False`` skips the whole-tree walk (parents, ranges) for arrays the engine
    has just built (the service does; readers always check): the per-node layout checks
    still run.

    ``version``: the format version to write (``FORMAT_VERSION``, or 1 for old readers).

    The blob as ``bytes``; :func:`encode_buffer` gives the same bytes without that final
    copy (what the service sends).
    """
    return bytes(encode_buffer(arrays, stats, triangle_count=triangle_count,
                               check_tree=check_tree, version=version))


def encode_buffer(
    arrays: Mapping[str, np.ndarray],
    stats: Mapping[str, object] | None = None,
    *,
    triangle_count: int | None = None,
    check_tree: bool = True,
    version: int = FORMAT_VERSION,
) -> memoryview:
    """:func:`encode`, as a read-only ``memoryview`` of the one buffer the blob is written
    into (:class:`BlobWriter`): every section is assigned in place (the node records field
    by field from the engine's arrays), so no part is copied twice. Same arguments, checks
    and bytes as :func:`encode`."""
    return BlobWriter(arrays, {} if stats is None else stats, triangle_count=triangle_count,
                      check_tree=check_tree, version=version).write()


class BlobWriter:
    """One blob, written in steps so that it can be sent while it is written.

    The constructor fixes the layout of the arrays; :meth:`check` checks them (as
    :func:`encode` does; :class:`FormatError` if they are not a bvh2 tree), and writing
    calls it before any byte is final. The buffer (``memory.host_buffer``) is
    filled front to back, a range of ``chunk_nodes`` node records at a time, the checksum
    computed on the way, and ``progress(end)`` is called whenever bytes ``[0, end)`` are
    final (``view`` is the buffer by then), so a sender can pass them on at once;
    ``end == total_length`` last.

    Version 2 (the default) writes the arrays before the statistics: :meth:`write_arrays`
    needs no statistics, :meth:`finish` adds them (so a service sends the arrays while it
    computes the statistics); ``total_length`` is known once ``finish`` has them.
    :meth:`write` does both with the constructor's ``stats``. Version 1 puts the statistics
    first: they go to the constructor, ``total_length`` is known from the start, and
    :meth:`write` is the only step.
    """

    def __init__(
        self,
        arrays: Mapping[str, np.ndarray],
        stats: Mapping[str, object] | None = None,
        *,
        triangle_count: int | None = None,
        check_tree: bool = True,
        chunk_nodes: int = 1 << 16,
        version: int = FORMAT_VERSION,
    ) -> None:
        if version not in READ_VERSIONS:
            raise ValueError(f"format version {version} is not one of {READ_VERSIONS}")
        left = wire_array(arrays, "left", np.int32, (-1,))
        node_count = left.shape[0]
        self._node_min = wire_array(arrays, "node_min", np.float32, (node_count, 3))
        self._node_max = wire_array(arrays, "node_max", np.float32, (node_count, 3))
        right = wire_array(arrays, "right", np.int32, (node_count,))
        first = wire_array(arrays, "first", np.int32, (node_count,))
        count = wire_array(arrays, "count", np.int32, (node_count,))
        prim_index = wire_array(arrays, "prim_index", np.int32, (-1,))
        prim_count = prim_index.shape[0]
        if triangle_count is None:
            triangle_count = prim_count
        if node_count == 0:
            raise FormatError("a BVH needs at least one node (the root)")
        for label, value in (("nodes", node_count), ("prims", prim_count),
                             ("triangles", triangle_count)):
            if not 0 <= value <= INT32_MAX:
                raise FormatError(f"{label} count {value} does not fit the format (int32)")

        self._left, self._right, self._first, self._count = left, right, first, count
        self._prim_index = prim_index
        self._check_tree = check_tree
        self._link: np.ndarray | None = None
        self._interior_first: np.ndarray | None = None
        self._leaf: np.ndarray | None = None  # the masks, made by ``check``
        self._interior: np.ndarray | None = None
        self._checked = False
        self.version = version
        if version == 1 and stats is None:
            raise ValueError("version 1 puts the statistics first: pass them here")
        self._stats = None if stats is None else encode_stats(stats)
        # A bvh2 tree of N nodes has (N - 1) / 2 interior ones (``check`` makes sure).
        self._counts = (node_count, (node_count - 1) // 2, prim_count, triangle_count)
        stats_length = 0 if self._stats is None else len(self._stats)
        self.layout = section_layout(node_count, self._counts[1], prim_count, stats_length,
                                     version)
        #: The blob's length: from the start for version 1 or with ``stats``, else once
        #: :meth:`finish` has the statistics.
        self.total_length: int | None = (self.layout.total_length
                                         if self._stats is not None else None)
        self.chunk_nodes = max(1, int(chunk_nodes))
        #: The buffer (writable while writing runs), once writing has begun.
        self.view: memoryview | None = None
        self._crc = 0
        self._progress: Callable[[int], None] | None = None

    def check(self) -> None:
        """Raise :class:`FormatError` unless the arrays are a bvh2 tree (with
        ``check_tree``, every invariant a traversal relies on). Writing checks first, before
        any byte is final."""
        if self._checked:
            return
        left, right, first, count = self._left, self._right, self._first, self._count
        node_count, interior_count = self._counts[:2]
        leaf = left == -1
        interior = ~leaf
        found = int(np.count_nonzero(interior))
        if found != interior_count or node_count % 2 == 0:
            raise FormatError(f"{node_count} nodes with {found} interior nodes is not a "
                              "binary tree (N must be 2·I + 1)")
        fail_at(leaf & (right != -1), "is a leaf (left = -1) but right != -1")
        fail_at(leaf & (count < 1), "is a leaf but its count is < 1")
        fail_at(interior & (right != left + 1), "has right != left + 1 (siblings not adjacent)")
        fail_at(interior & (count != 0), "is interior but its count is not 0")
        if self._check_tree:
            self._link = np.where(leaf, first, right)
            self._interior_first = np.compress(interior, first)
            check_structure(self._node_min, self._node_max, self._link, count,
                            self._interior_first, self._prim_index, self._counts[3])
        self._leaf, self._interior = leaf, interior
        self._checked = True

    def _final(self, start: int, end: int) -> None:
        """Bytes ``[start, end)`` are written: into the checksum, and tell the sender."""
        assert self.view is not None
        self._crc = crc32(self.view[start:end], self._crc)
        if self._progress is not None:
            self._progress(end)

    def write(self, progress: Callable[[int], None] | None = None) -> memoryview:
        """Write the whole blob (with the constructor's statistics); its buffer, read-only."""
        if self._stats is None:
            raise ValueError("no statistics: call write_arrays, then finish(stats)")
        if self.version == 1:
            return self._write_v1(progress)
        self.write_arrays(progress)
        return self.finish(None)

    def write_arrays(self, progress: Callable[[int], None] | None = None) -> None:
        """Version 2: the header and the arrays, bytes ``[0, layout.arrays_end)``."""
        if self.version != 2:
            raise ValueError("only version 2 writes its arrays before its statistics")
        self.check()
        layout = self.layout
        room = (self.total_length if self.total_length is not None
                else align16(layout.arrays_end) + STATS_ROOM + TRAILER_SIZE)
        self.view = host_buffer(room)
        self._progress = progress
        buffer = np.frombuffer(self.view, np.uint8)
        self._pack_header(buffer, 0, 0)  # version 2: the lengths are in the trailer
        self._final(0, HEADER_SIZE)
        self._write_arrays(buffer)
        self._final(layout.prim_index_offset, layout.arrays_end)

    def finish(self, stats: Mapping[str, object] | None) -> memoryview:
        """Version 2: the statistics (``None``: the constructor's) and the trailer after
        :meth:`write_arrays`; the whole blob, read-only."""
        if self.view is None:
            raise ValueError("write_arrays comes first")
        encoded = encode_stats(stats) if stats is not None else self._stats
        if encoded is None:
            raise ValueError("no statistics given")
        node_count, interior_count, prim_count, _ = self._counts
        layout = self.layout = section_layout(node_count, interior_count, prim_count,
                                              len(encoded), 2)
        total = layout.total_length
        if total > len(self.view):  # more statistics than the room left for them
            grown = host_buffer(total)
            grown[: layout.arrays_end] = self.view[: layout.arrays_end]
            self.view = grown
        buffer = np.frombuffer(self.view, np.uint8)
        stats_end = layout.stats_offset + len(encoded)
        buffer[layout.arrays_end: layout.stats_offset] = 0
        buffer[layout.stats_offset: stats_end] = np.frombuffer(encoded, np.uint8)
        buffer[stats_end: layout.trailer_offset] = 0
        TRAILER_STRUCT.pack_into(buffer, layout.trailer_offset, len(encoded), 0, 0)  # CRC below
        self.total_length = total
        progress, self._progress = self._progress, None
        self._final(layout.arrays_end, layout.checksum_offset)
        struct.pack_into("<I", buffer, layout.checksum_offset, self._crc)
        if progress is not None:
            progress(total)
        return self.view[:total].toreadonly()

    def _pack_header(self, buffer: np.ndarray, stats_length: int, total_length: int) -> None:
        node_count, interior_count, prim_count, triangle_count = self._counts
        HEADER_STRUCT.pack_into(buffer, 0, MAGIC, self.version, BYTE_ORDER_MARK, 0,
                                LAYOUT_BVH2, node_count, interior_count, prim_count,
                                triangle_count, stats_length, total_length, 0)

    def _write_arrays(self, buffer: np.ndarray) -> None:
        """Node records, interior firsts and prim_index where ``self.layout`` puts them,
        each range passed to ``_final`` as it is done (prim_index is left to the caller)."""
        layout = self.layout
        node_count, interior_count, _, _ = self._counts
        assert self._leaf is not None and self._interior is not None  # check() came first
        # Each record field as a strided view of the buffer, and each corner as one 12-byte
        # item (``row_items``): igea_loop1's 1.6M records in 14 instead of 25 ms.
        def field(offset: int, dtype: np.dtype) -> np.ndarray:
            return np.ndarray((node_count,), dtype, buffer, layout.nodes_offset + offset,
                              (NODE_DTYPE.itemsize,))

        item = np.dtype((np.void, 12))
        box_min, box_max = field(0, item), field(12, item)
        link, count = field(24, np.dtype("<i4")), field(28, np.dtype("<i4"))
        mins, maxs = row_items(self._node_min), row_items(self._node_max)
        for a in range(0, node_count, self.chunk_nodes):
            b = min(a + self.chunk_nodes, node_count)
            box_min[a:b] = mins[a:b]
            box_max[a:b] = maxs[a:b]
            link[a:b] = (self._link[a:b] if self._link is not None else
                         np.where(self._leaf[a:b], self._first[a:b], self._right[a:b]))
            count[a:b] = self._count[a:b]
            self._final(layout.nodes_offset + 32 * a, layout.nodes_offset + 32 * b)
        end_of_interior_first = layout.interior_first_offset + 4 * interior_count
        interior_first = buffer[layout.interior_first_offset: end_of_interior_first].view("<i4")
        if self._interior_first is not None:
            interior_first[:] = self._interior_first
        else:
            np.compress(self._interior, self._first, out=interior_first)
        buffer[end_of_interior_first: layout.prim_index_offset] = 0
        self._final(layout.interior_first_offset, layout.prim_index_offset)
        buffer[layout.prim_index_offset: layout.arrays_end].view("<i4")[:] = self._prim_index

    def _write_v1(self, progress: Callable[[int], None] | None) -> memoryview:
        layout = self.layout
        assert self._stats is not None
        self.check()
        self.view = host_buffer(layout.total_length)
        self._progress = progress
        buffer = np.frombuffer(self.view, np.uint8)
        self._pack_header(buffer, len(self._stats), layout.total_length)
        stats_end = layout.stats_offset + len(self._stats)
        buffer[layout.stats_offset: stats_end] = np.frombuffer(self._stats, np.uint8)
        buffer[stats_end: layout.nodes_offset] = 0
        self._final(0, layout.nodes_offset)
        self._write_arrays(buffer)
        self._progress = None
        self._final(layout.prim_index_offset, layout.checksum_offset)
        struct.pack_into("<I", buffer, layout.checksum_offset, self._crc)
        if progress is not None:
            progress(layout.total_length)
        return self.view.toreadonly()
