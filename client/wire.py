"""The clbvh wire format: one self-checking binary blob per BVH (docs/FORMAT.md).

Why a custom format rather than ``.npz``: the service streams it, the client decodes it with
``np.frombuffer`` views (no copy of the node records or the primitive index, so a 2M-node
tree decodes in milliseconds), and every field is little-endian and fixed so that non-Python
readers can map it directly. Version 2 layout, all integers little-endian::

    offset  size  field
    0       8     magic            b"\\x89BVH\\r\\n\\x1a\\n" (PNG-style: catches 7-bit and
                                   text-mode line-ending corruption)
    8       2     version          u16, 2 (1: statistics first, still read; docs/FORMAT.md)
    10      2     byte_order       u16 0xFEFF, i.e. bytes FF FE (little-endian; the only one)
    12      4     reserved         u32, 0
    16      8     layout           b"bvh2\\0\\0\\0\\0" (node record layout, below)
    24      4     node_count       u32, N (odd: a bvh2 tree has I interior nodes, I + 1 leaves)
    28      4     interior_count   u32, I = (N - 1) / 2
    32      4     prim_count       u32, M (length of the primitive index)
    36      4     triangle_count   u32, T (input triangles; every prim index is < T)
    40      24    reserved         0 (version 1: stats_length u64, total_length u64, 0)
    64      32·N  nodes            ``NODE_DTYPE`` records (16-byte aligned)
    ...     4·I   interior_first   i32, ``first`` of each interior node in node order; zero
                                   padding to 16 bytes
    ...     4·M   prim_index       i32 (16-byte aligned); zero padding to 16 bytes
    ...     S     statistics       a JSON object, UTF-8; zero padding to 16 bytes
    L - 16  8     stats_length     u64, S        } the trailer: everything before it is
    L - 8   4     reserved         u32, 0        } known without the statistics, so a
    L - 4   4     checksum         u32, CRC-32   } writer sends the arrays while it
                                                   computes them (CRC of bytes [0, L - 4))

Padding bytes are zero and readers check it, so every tree has exactly one encoding.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from .checksum import crc32
from .errors import FormatError
from .memory import host_array, host_buffer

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
#: The node layout tag of version 1 (32-byte records, see ``NODE_DTYPE``).
LAYOUT_BVH2 = b"bvh2\0\0\0\0"
#: Media type of a blob (HTTP ``Content-Type``/``Accept``).
BVH_MEDIA_TYPE = "application/x-clbvh-bvh"
#: The layout tag of a two-level container (``encode_instanced``; docs/FORMAT.md).
LAYOUT_INSTANCED = b"inst\0\0\0\0"
#: Media type of a two-level container.
INSTANCED_MEDIA_TYPE = "application/x-clbvh-instanced"
#: Media type of raw triangles: little-endian float32, T×3×3, 36 bytes per triangle.
TRIANGLES_MEDIA_TYPE = "application/x-clbvh-triangles"

ALIGNMENT = 16
CHECKSUM_SIZE = 4
#: Version 2 ends in a 16-byte trailer: u64 stats_length, u32 reserved (0), u32 checksum.
_TRAILER = struct.Struct("<QII")
TRAILER_SIZE = _TRAILER.size  # 16
#: Room a version 2 writer leaves for the statistics before it knows them (more is copied).
_STATS_ROOM = 64 << 10
_HEADER = struct.Struct("<8sH2sI8sIIIIQQQ")
HEADER_SIZE = _HEADER.size  # 64
_UINT32_MAX = 2**32 - 1
_INT32_MAX = 2**31 - 1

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

#: The engine's seven arrays (``service/result.py``), in wire order.
ARRAY_NAMES = ("node_min", "node_max", "left", "right", "first", "count", "prim_index")


#: ``new_buffer(size)``: a writable ``memoryview`` for a blob (or a request body) and
#: ``new_array(shape, dtype)``: an uninitialised array; large ones from the host pool
#: (``memory.py``: pages mapped up front, reused once let go), contents undefined, so the
#: caller writes every byte it uses.
new_buffer = host_buffer
new_array = host_array


def _align(offset: int) -> int:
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
        nodes_offset = _align(stats_offset + stats_length)
    else:
        nodes_offset = HEADER_SIZE
    interior_first_offset = nodes_offset + NODE_DTYPE.itemsize * node_count
    prim_index_offset = _align(interior_first_offset + 4 * interior_count)
    arrays_end = prim_index_offset + 4 * prim_count
    if version == 1:
        checksum_offset = arrays_end
    else:
        stats_offset = _align(arrays_end)
        checksum_offset = _align(stats_offset + stats_length) + TRAILER_SIZE - CHECKSUM_SIZE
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


# ---------------------------------------------------------------------------------------
# encode


def _json_default(value: object) -> object:
    """Let numpy scalars and arrays in the statistics serialise as plain JSON."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"statistics value of type {type(value).__name__} is not JSON")


def encode_stats(stats: Mapping[str, object] | None) -> bytes:
    """Statistics as strict (RFC 8259) UTF-8 JSON: NaN/inf are refused, not written."""
    try:
        text = json.dumps(
            dict(stats or {}), ensure_ascii=False, allow_nan=False,
            separators=(",", ":"), default=_json_default,
        )
    except (TypeError, ValueError) as exc:
        raise FormatError(f"statistics are not strict JSON: {exc}") from exc
    return text.encode("utf-8")


def _wire_array(
    arrays: Mapping[str, np.ndarray], name: str, dtype: type, shape: tuple[int, ...]
) -> np.ndarray:
    """``arrays[name]`` as ``dtype`` of ``shape`` (-1 = any), refusing lossy conversion."""
    if name not in arrays:
        raise FormatError(f"missing array {name!r}")
    value = np.asarray(arrays[name])
    if value.ndim != len(shape) or any(
        want not in (-1, got) for want, got in zip(shape, value.shape, strict=True)
    ):
        raise FormatError(f"{name} has shape {value.shape}, expected {shape} (-1 = any)")
    if value.dtype == dtype:
        return value
    kind = np.dtype(dtype).kind
    if value.dtype.kind not in ("iu" if kind == "i" else "iuf"):
        raise FormatError(f"{name} has dtype {value.dtype}, expected {np.dtype(dtype)}")
    with np.errstate(over="ignore", invalid="ignore"):
        converted = value.astype(dtype)
    if not np.array_equal(converted, value, equal_nan=kind == "f"):
        raise FormatError(f"{name} does not convert to {np.dtype(dtype)} without loss")
    return converted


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
    calls it before any byte is final. The buffer (``new_buffer``) is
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
        left = _wire_array(arrays, "left", np.int32, (-1,))
        node_count = left.shape[0]
        self._node_min = _wire_array(arrays, "node_min", np.float32, (node_count, 3))
        self._node_max = _wire_array(arrays, "node_max", np.float32, (node_count, 3))
        right = _wire_array(arrays, "right", np.int32, (node_count,))
        first = _wire_array(arrays, "first", np.int32, (node_count,))
        count = _wire_array(arrays, "count", np.int32, (node_count,))
        prim_index = _wire_array(arrays, "prim_index", np.int32, (-1,))
        prim_count = prim_index.shape[0]
        if triangle_count is None:
            triangle_count = prim_count
        if node_count == 0:
            raise FormatError("a BVH needs at least one node (the root)")
        for label, value in (("nodes", node_count), ("prims", prim_count),
                             ("triangles", triangle_count)):
            if not 0 <= value <= _INT32_MAX:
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
        _fail_at(leaf & (right != -1), "is a leaf (left = -1) but right != -1")
        _fail_at(leaf & (count < 1), "is a leaf but its count is < 1")
        _fail_at(interior & (right != left + 1), "has right != left + 1 (siblings not adjacent)")
        _fail_at(interior & (count != 0), "is interior but its count is not 0")
        if self._check_tree:
            self._link = np.where(leaf, first, right)
            self._interior_first = np.compress(interior, first)
            _check_tree(self._link, count, self._interior_first, self._prim_index,
                        self._counts[3])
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
                else _align(layout.arrays_end) + _STATS_ROOM + TRAILER_SIZE)
        self.view = new_buffer(room)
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
            grown = new_buffer(total)
            grown[: layout.arrays_end] = self.view[: layout.arrays_end]
            self.view = grown
        buffer = np.frombuffer(self.view, np.uint8)
        stats_end = layout.stats_offset + len(encoded)
        buffer[layout.arrays_end: layout.stats_offset] = 0
        buffer[layout.stats_offset: stats_end] = np.frombuffer(encoded, np.uint8)
        buffer[stats_end: layout.trailer_offset] = 0
        _TRAILER.pack_into(buffer, layout.trailer_offset, len(encoded), 0, 0)  # CRC below
        self.total_length = total
        progress, self._progress = self._progress, None
        self._final(layout.arrays_end, layout.checksum_offset)
        struct.pack_into("<I", buffer, layout.checksum_offset, self._crc)
        if progress is not None:
            progress(total)
        return self.view[:total].toreadonly()

    def _pack_header(self, buffer: np.ndarray, stats_length: int, total_length: int) -> None:
        node_count, interior_count, prim_count, triangle_count = self._counts
        _HEADER.pack_into(buffer, 0, MAGIC, self.version, BYTE_ORDER_MARK, 0, LAYOUT_BVH2,
                          node_count, interior_count, prim_count, triangle_count,
                          stats_length, total_length, 0)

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
        self.view = new_buffer(layout.total_length)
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


def row_items(rows: np.ndarray) -> np.ndarray:
    """(N, 3) rows of 4-byte values (float32 corners, int32 faces) as N opaque 12-byte
    items: a view, strided like the rows, for copies of whole rows. numpy copies an item in
    one move but a row of 3 values one by one, so whole-row copies between differently
    strided arrays (records, float4s, file records) run about 2.5x faster this way. Rows
    whose 3 values are not adjacent are made so first."""
    if rows.strides[1] != rows.itemsize:
        rows = np.ascontiguousarray(rows)
    return rows.view(np.dtype((np.void, 3 * rows.itemsize)))[:, 0]


def _section(buffer: bytearray | memoryview, dtype: str, length: int, offset: int) -> np.ndarray:
    """A view of ``length`` items at ``offset`` (empty sections may sit at the very end)."""
    if length == 0:
        return np.empty(0, dtype)
    return np.frombuffer(buffer, dtype, length, offset)


# ---------------------------------------------------------------------------------------
# validation shared by encode and decode


def _check_checksum(view: memoryview, checksum_offset: int,
                    computed: int | None = None) -> None:
    """The CRC-32 stored in the last 4 bytes must be that of every byte before them
    (``computed``: that CRC, when the caller has it already)."""
    stored = int.from_bytes(bytes(view[checksum_offset:]), "little")
    actual = crc32(view[:checksum_offset]) if computed is None else computed
    if stored != actual:
        raise FormatError(
            f"checksum mismatch (stored {stored:08x}, computed {actual:08x}): corrupted"
        )


def _fail_at(bad: np.ndarray, what: str) -> None:
    """Raise naming the first node where ``bad`` holds (vectorised check, scalar message)."""
    if bad.any():
        node = int(np.flatnonzero(bad)[0])
        raise FormatError(f"node {node} {what}")


def _check_tree(
    link: np.ndarray,
    count: np.ndarray,
    interior_first: np.ndarray,
    prim_index: np.ndarray,
    triangle_count: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Every invariant a traversal relies on: a rooted binary tree whose indices are in range.

    ``link``/``count`` are the records' two int32 fields (contiguous). Children come after
    their parent and every node but the root has exactly one parent, so a traversal from
    node 0 terminates and visits each node once; leaf ranges lie inside ``prim_index`` and
    their counts add up to its length; prim indices are < ``triangle_count``. Returns the
    interior nodes' indices and the leaf mask, which the caller reuses.
    """
    node_count = link.shape[0]
    prim_count = prim_index.shape[0]
    _fail_at(count < 0, "has a negative count")
    leaf = count != 0
    interior_nodes = np.flatnonzero(~leaf)
    if node_count != 2 * interior_nodes.shape[0] + 1:
        raise FormatError(
            f"{node_count} nodes with {interior_nodes.shape[0]} interior nodes is not a "
            "binary tree (N must be 2·I + 1)"
        )
    if interior_first.shape[0] != interior_nodes.shape[0]:
        raise FormatError(
            f"inconsistent counts: {interior_first.shape[0]} interior firsts for "
            f"{interior_nodes.shape[0]} interior nodes"
        )
    second = link[interior_nodes]
    bad = (second <= interior_nodes + 1) | (second >= node_count)
    if bad.any():
        node = int(interior_nodes[np.flatnonzero(bad)[0]])
        raise FormatError(f"node {node} has children outside ({node}, {node_count - 1}]")
    # N - 1 child slots all land in [1, N - 1]; if every such node is hit, each is hit once.
    has_parent = np.zeros(node_count, dtype=bool)
    has_parent[second] = True
    has_parent[second - 1] = True
    if not has_parent[1:].all():
        node = int(np.flatnonzero(~has_parent[1:])[0]) + 1
        raise FormatError(f"node {node} has no parent (another node has two)")
    leaf_first = link[leaf]
    leaf_count = count[leaf]
    if ((leaf_first < 0) | (leaf_first > prim_count - leaf_count)).any():
        raise FormatError(f"a leaf's primitive range lies outside prim_index [0, {prim_count})")
    held = int(leaf_count.sum(dtype=np.int64))
    if held != prim_count:
        raise FormatError(f"leaves hold {held} primitives, prim_index has {prim_count}")
    if interior_first.shape[0] and (
        interior_first.min() < 0 or interior_first.max() > prim_count
    ):
        raise FormatError(f"an interior node's first lies outside [0, {prim_count}]")
    if prim_count and (prim_index.min() < 0 or prim_index.max() >= triangle_count):
        raise FormatError(f"prim_index has values outside [0, {triangle_count})")
    return interior_nodes, leaf


# ---------------------------------------------------------------------------------------
# decode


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


def _explain_bad_magic(head: bytes) -> str:
    if head.lstrip()[:1] in (b"{", b"["):
        return "this is JSON, not a BVH blob (statistics or an error body?)"
    if head[1:4] == b"BVH":
        return (f"the magic is damaged ({head[:8]!r}): line endings or the high bit were "
                "rewritten (text-mode transfer?)")
    return f"not a clbvh BVH blob (magic {head[:8]!r}, expected {MAGIC!r})"


def _check_preamble(view: memoryview) -> bytes:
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
    view = _byte_view(data)
    _check_preamble(view)
    (_magic, version, _byte_order, reserved0, layout, node_count, interior_count, prim_count,
     triangle_count, stats_length, total_length, reserved1) = _HEADER.unpack_from(view, 0)
    if layout == LAYOUT_INSTANCED:
        raise FormatError("this is a two-level instanced blob (layout 'inst'), not a bvh2 "
                          "tree: decode it with decode_instanced (InstancedBVH.from_bytes)")
    if layout != LAYOUT_BVH2:
        raise FormatError(f"unknown node layout {layout!r}, expected {LAYOUT_BVH2!r}")
    if reserved0 or reserved1 or (version == 2 and (stats_length or total_length)):
        raise FormatError("reserved header fields are not zero")
    for label, value in (("node", node_count), ("prim", prim_count),
                         ("triangle", triangle_count)):
        if value > _INT32_MAX:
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
    stats_length, reserved, _ = _TRAILER.unpack_from(view, len(view) - TRAILER_SIZE)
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
    view = _byte_view(head)
    layout_tag = _check_preamble(view)
    (_, version, _, _, _, node_count, interior_count, prim_count, _, _, total_length,
     _) = _HEADER.unpack_from(view, 0)
    if version == 1 or layout_tag != LAYOUT_BVH2:
        return int(total_length)
    arrays = section_layout(node_count, interior_count, prim_count, 0, 2)
    return arrays.total_length + _STATS_ROOM


def _byte_view(data: bytes | bytearray | memoryview) -> memoryview:
    try:
        return memoryview(data).cast("B")
    except TypeError as exc:
        raise FormatError(f"a blob must be contiguous bytes, not {type(data).__name__}") from exc


def decode(
    data: bytes | bytearray | memoryview,
    *,
    verify_checksum: bool = True,
    check_tree: bool = True,
    checksum: int | None = None,
    links: LinkDecoder | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, object]]:
    """The seven arrays and the statistics of a blob; raises :class:`FormatError` if invalid.

    ``node_min``, ``node_max``, ``count`` and ``prim_index`` are views on ``data`` (read-only
    when ``data`` is ``bytes``; ``node_min``/``node_max``/``count`` are strided, stride 32);
    ``left``, ``right`` and ``first`` are new arrays.

    Always checked: the header (magic, byte order, version, layout, reserved fields,
    counts), the length against ``total_length`` and the sections, the padding and the
    statistics; and, unless ``verify_checksum=False`` (for blobs verified once already),
    the CRC-32. ``checksum``: the CRC-32 of bytes ``[0, L - 4)`` when the caller computed
    it already (the client does while the blob arrives), compared with the stored one
    instead of computing it again.

    ``links``: a :class:`LinkDecoder` that was fed this very blob as it arrived: its
    ``left``/``right``/``first`` are used when it completed (``check_tree=False`` only).

    ``check_tree`` (default): also the structure a traversal relies on (:func:`check_arrays`:
    a rooted binary tree, children after parents, ranges and indices in bounds), a walk over
    the whole tree. A blob whose checksum was verified is the writer's tree byte for byte,
    so ``check_tree=False`` is for blobs of a trusted writer (the service's answers, which
    ``Client`` decodes so; ``BVH.intersect`` runs the check itself before it traverses).
    """
    view = _byte_view(data)
    header = read_header(view)
    if len(view) != header.total_length:
        problem = "truncated" if len(view) < header.total_length else "trailing bytes"
        raise FormatError(f"{problem}: {len(view)} bytes, the header says {header.total_length}")
    layout = section_layout(header.node_count, header.interior_count, header.prim_count,
                            header.stats_length, header.version)
    if layout.total_length != header.total_length:
        raise FormatError(
            f"inconsistent counts: nodes={header.node_count}, interior={header.interior_count}, "
            f"prims={header.prim_count}, stats={header.stats_length} bytes need "
            f"{layout.total_length} bytes, the header says {header.total_length}"
        )
    if verify_checksum:
        _check_checksum(view, layout.checksum_offset, checksum)
    if header.node_count == 0:
        raise FormatError("a BVH needs at least one node (the root)")
    stats_end = layout.stats_offset + layout.stats_length
    if header.version == 1:
        _check_padding(view, stats_end, layout.nodes_offset)
    else:
        _check_padding(view, layout.arrays_end, layout.stats_offset)
        _check_padding(view, stats_end, layout.trailer_offset)
    _check_padding(view, layout.interior_first_offset + 4 * header.interior_count,
                   layout.prim_index_offset)
    stats = _decode_stats(view[layout.stats_offset : layout.stats_offset + layout.stats_length])

    records = np.frombuffer(view, NODE_DTYPE, header.node_count, layout.nodes_offset)
    interior_first = _section(view, "<i4", header.interior_count, layout.interior_first_offset)
    prim_index = _section(view, "<i4", header.prim_count, layout.prim_index_offset)
    derived = (links.arrays() if links is not None and not check_tree
               and links.matches(header, layout) else None)
    if derived is not None:
        left, right, first = derived  # made as the blob arrived, from these very bytes
        return {"node_min": records["min"], "node_max": records["max"], "left": left,
                "right": right, "first": first, "count": records["count"],
                "prim_index": prim_index}, stats
    # A contiguous copy of the link field: ``first`` is built in place from it.
    link = new_array((header.node_count,), np.int32)
    link[...] = records["right_or_first"]
    if check_tree:
        count = np.array(records["count"], dtype=np.int32)  # read several times
        interior_nodes, leaf = _check_tree(link, count, interior_first, prim_index,
                                           header.triangle_count)
    else:
        leaf = records["count"] != 0
        interior_nodes = np.flatnonzero(~leaf)
        if interior_nodes.shape[0] != header.interior_count:  # else first cannot be built
            raise FormatError(
                f"inconsistent counts: {header.interior_count} interior firsts for "
                f"{interior_nodes.shape[0]} interior nodes"
            )

    left, right = new_array(link.shape, np.int32), new_array(link.shape, np.int32)
    _children_into(link, leaf, left, right)
    first = link  # the leaves' firsts are already in place
    first[interior_nodes] = interior_first
    arrays = {
        "node_min": records["min"],
        "node_max": records["max"],
        "left": left,
        "right": right,
        "first": first,
        "count": records["count"],
        "prim_index": prim_index,
    }
    return arrays, stats


class LinkDecoder:
    """``left``, ``right`` and ``first`` of a bvh2 blob, derived from its records range by
    range while the blob arrives (the client's ``BlobSink`` feeds it), so that
    :func:`decode` finds them made at the last byte instead of deriving them then (15 ms
    for 1.6M nodes). Nothing here is trusted: ``decode`` takes the arrays only after it
    has checked the whole blob, and only if they were derived from every record and the
    interior count agrees with the header; otherwise it derives them itself.

    ``head``: the blob's first ``HEADER_SIZE`` bytes; :meth:`start` returns None for
    anything but a bvh2 blob of a known version (the decoder will say what is wrong) and
    for trees of fewer than ``MIN_NODES`` nodes.
    """

    #: Records per derivation step: few enough steps that their overhead stays small.
    STEP_NODES = 1 << 16
    #: Smaller trees are left to ``decode`` (under a millisecond there; the decoder's own
    #: setup would cost small answers ~2%).
    MIN_NODES = 1 << 16

    def __init__(self, node_count: int, interior_count: int, layout: SectionLayout) -> None:
        self.node_count, self.interior_count, self.layout = node_count, interior_count, layout
        self.left = new_array((node_count,), np.int32)
        self.right = new_array((node_count,), np.int32)
        self.first = new_array((node_count,), np.int32)
        self._interior = new_array((node_count,), np.bool_)
        self._derived = 0  # records [0, _derived) are done
        self._interiors = 0
        #: The interior firsts are in ``first`` (every record done, counts consistent).
        self.complete = False

    @classmethod
    def start(cls, head: bytes | bytearray | memoryview) -> LinkDecoder | None:
        try:
            tag = _check_preamble(_byte_view(head))
        except FormatError:
            return None
        (_, version, _, _, _, node_count, interior_count, prim_count, _, stats_length, _,
         _) = _HEADER.unpack_from(head, 0)
        if tag != LAYOUT_BVH2 or not cls.MIN_NODES <= node_count <= _INT32_MAX \
                or node_count != 2 * interior_count + 1:
            return None
        layout = section_layout(node_count, interior_count, prim_count,
                                stats_length if version == 1 else 0, version)
        return cls(node_count, interior_count, layout)

    def feed(self, buffer: memoryview, received: int) -> None:
        """Derive what bytes ``[0, received)`` of ``buffer`` (the blob so far) allow."""
        if self.complete:
            return
        nodes_offset = self.layout.nodes_offset
        ready = min(self.node_count, max(0, (received - nodes_offset) // NODE_DTYPE.itemsize))
        while ready - self._derived >= self.STEP_NODES or (
                ready == self.node_count and self._derived < ready):
            a = self._derived
            b = min(ready, a + self.STEP_NODES)
            records = np.frombuffer(buffer, NODE_DTYPE, b - a, nodes_offset + 32 * a)
            leaf = records["count"] != 0
            link = self.first[a:b]
            link[...] = records["right_or_first"]  # a leaf's first; the interiors' below
            _children_into(link, leaf, self.left[a:b], self.right[a:b])
            np.logical_not(leaf, out=self._interior[a:b])
            self._interiors += (b - a) - int(np.count_nonzero(leaf))
            self._derived = b
        if self._derived < self.node_count or self._interiors != self.interior_count:
            return
        start = self.layout.interior_first_offset
        if received >= start + 4 * self.interior_count:
            interior_first = np.frombuffer(buffer, "<i4", self.interior_count, start)
            self.first[self._interior] = interior_first
            self.complete = True

    def matches(self, header: Header, layout: SectionLayout) -> bool:
        """Whether this decoder read the records where ``header``/``layout`` put them."""
        return (self.node_count, self.interior_count, self.layout.nodes_offset,
                self.layout.interior_first_offset) == (
                    header.node_count, header.interior_count, layout.nodes_offset,
                    layout.interior_first_offset)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(left, right, first) once complete, else None."""
        return (self.left, self.right, self.first) if self.complete else None


def _children_into(link: np.ndarray, leaf: np.ndarray, left: np.ndarray,
                   right: np.ndarray) -> None:
    """The records' children: ``right`` = link, -1 for leaves; ``left`` = right - 1, -1 for
    leaves (right - 1 + 1). In place, with no temporaries: about twice as fast as
    ``np.where``."""
    np.copyto(right, link)
    np.copyto(right, np.int32(-1), where=leaf)
    np.subtract(right, np.int32(1), out=left)
    np.add(left, leaf, out=left, casting="unsafe")


def check_arrays(arrays: Mapping[str, np.ndarray], triangle_count: int | None = None) -> None:
    """Raise :class:`FormatError` unless the seven arrays are a tree a traversal can trust:
    what ``decode`` checks with ``check_tree=True`` (``encode`` with ``check_tree``), for
    arrays at hand (e.g. a tree decoded with ``check_tree=False``)."""
    left = _wire_array(arrays, "left", np.int32, (-1,))
    node_count = left.shape[0]
    right = _wire_array(arrays, "right", np.int32, (node_count,))
    first = _wire_array(arrays, "first", np.int32, (node_count,))
    count = np.ascontiguousarray(_wire_array(arrays, "count", np.int32, (node_count,)))
    prim_index = _wire_array(arrays, "prim_index", np.int32, (-1,))
    if node_count == 0:
        raise FormatError("a BVH needs at least one node (the root)")
    leaf = left == -1
    _fail_at(leaf != (count != 0), "has a count that does not match its children")
    _fail_at(~leaf & (right != left + 1), "has right != left + 1 (siblings not adjacent)")
    _check_tree(np.where(leaf, first, right), count, np.compress(~leaf, first), prim_index,
                prim_index.shape[0] if triangle_count is None else triangle_count)


def decode_triangle_count(data: bytes | bytearray | memoryview) -> int:
    """The number of input triangles a blob's ``prim_index`` refers to (header only)."""
    return read_header(data).triangle_count


def _check_padding(view: memoryview, start: int, end: int) -> None:
    if any(view[start:end]):
        raise FormatError(f"padding bytes [{start}, {end}) are not zero")


def _decode_stats(raw: memoryview) -> dict[str, object]:
    try:
        stats = json.loads(bytes(raw).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise FormatError(f"statistics are not UTF-8 JSON: {exc}") from exc
    if not isinstance(stats, dict):
        raise FormatError(f"statistics must be a JSON object, not {type(stats).__name__}")
    return stats


# ---------------------------------------------------------------------------------------
# raw triangles (request bodies)


def triangles_to_bytes(triangles: np.ndarray) -> bytes:
    """(T,3,3) triangles as the raw request body: little-endian float32, 36 bytes each."""
    array = np.asarray(triangles)
    if array.ndim != 3 or array.shape[1:] != (3, 3):
        raise FormatError(f"triangles must have shape (T, 3, 3), not {array.shape}")
    return np.ascontiguousarray(array, dtype="<f4").tobytes()


def triangles_from_bytes(data: bytes | bytearray | memoryview) -> np.ndarray:
    """The inverse of :func:`triangles_to_bytes` (a read-only view when given ``bytes``)."""
    view = _byte_view(data)
    if len(view) % 36:
        raise FormatError(f"raw triangles are 36 bytes each; {len(view)} is not a multiple")
    return np.frombuffer(view, "<f4").reshape(-1, 3, 3)


# ---------------------------------------------------------------------------------------
# two-level containers (layout "inst"): instanced scenes


INSTANCE_DTYPE = np.dtype(
    [
        ("transform", "<f4", (3, 4)),
        ("inverse", "<f4", (3, 4)),
        ("min", "<f4", (3,)),
        ("max", "<f4", (3,)),
        ("blas", "<i4"),
        ("reserved", "<u4"),
    ]
)
"""One instance record of an "inst" container, 128 bytes, little-endian:

======  ====  =========  =======  ===========================================================
offset  size  field      type     meaning
======  ====  =========  =======  ===========================================================
0       48    transform  3×4 f32  object → world, row-major: ``world = M[:, :3] @ p + M[:, 3]``
48      48    inverse    3×4 f32  world → object (float64 inverse of ``transform``, rounded)
96      12    min        3×f32    lower corner of the instance's world box
108     12    max        3×f32    upper corner of the instance's world box
120     4     blas       i32      index of the bottom-level tree (0 ≤ blas < B)
124     4     reserved   u32      0
======  ====  =========  =======  ===========================================================
"""
assert INSTANCE_DTYPE.itemsize == 128


@dataclass(frozen=True)
class InstancedLayout:
    """Byte offsets of an "inst" container, derived from its counts and blob lengths."""

    stats_offset: int
    stats_length: int
    instances_offset: int
    directory_offset: int
    #: Where each embedded bvh2 blob starts: the TLAS first, then BLAS 0 … B − 1.
    blob_offsets: tuple[int, ...]
    blob_lengths: tuple[int, ...]
    checksum_offset: int
    total_length: int


def instanced_layout(
    instance_count: int, stats_length: int, blob_lengths: tuple[int, ...]
) -> InstancedLayout:
    """Where each section of an "inst" container starts (the single source of its layout)."""
    stats_offset = HEADER_SIZE
    instances_offset = _align(stats_offset + stats_length)
    directory_offset = instances_offset + INSTANCE_DTYPE.itemsize * instance_count
    end = directory_offset + 8 * len(blob_lengths)
    offsets = []
    for length in blob_lengths:
        start = _align(end)
        offsets.append(start)
        end = start + length
    return InstancedLayout(
        stats_offset=stats_offset,
        stats_length=stats_length,
        instances_offset=instances_offset,
        directory_offset=directory_offset,
        blob_offsets=tuple(offsets),
        blob_lengths=tuple(int(n) for n in blob_lengths),
        checksum_offset=end,
        total_length=end + CHECKSUM_SIZE,
    )


@dataclass(frozen=True)
class DecodedTree:
    """One embedded bvh2 tree: the seven arrays (views), its statistics and its T."""

    arrays: dict[str, np.ndarray]
    stats: dict[str, object]
    triangle_count: int


@dataclass(frozen=True)
class DecodedInstanced:
    """A decoded "inst" container. ``instances`` is a view of ``INSTANCE_DTYPE`` records."""

    tlas: DecodedTree
    blas: list[DecodedTree]
    instances: np.ndarray
    stats: dict[str, object]


def peek_layout(data: bytes | bytearray | memoryview) -> bytes:
    """The layout tag of a blob (``LAYOUT_BVH2`` or ``LAYOUT_INSTANCED``), after checking
    its magic, byte order and version; the rest is not looked at."""
    layout = _check_preamble(_byte_view(data))
    if layout not in (LAYOUT_BVH2, LAYOUT_INSTANCED):
        raise FormatError(f"unknown layout {layout!r}, expected {LAYOUT_BVH2!r} or "
                          f"{LAYOUT_INSTANCED!r}")
    return layout


def _decode_tree(view: memoryview, what: str, verify_checksum: bool) -> DecodedTree:
    try:
        arrays, stats = decode(view, verify_checksum=verify_checksum)
        count = read_header(view).triangle_count
    except FormatError as exc:
        raise FormatError(f"{what}: {exc}") from exc
    return DecodedTree(arrays, stats, count)


def _check_instanced(tlas: DecodedTree, blas_count: int, instances: np.ndarray) -> None:
    """Every invariant a two-level traversal relies on (docs/FORMAT.md, "inst")."""
    count = instances.shape[0]
    if count == 0 or blas_count == 0:
        raise FormatError(f"a container needs at least one instance and one BLAS, has "
                          f"{count} and {blas_count}")
    if count > _INT32_MAX or blas_count > _INT32_MAX:
        raise FormatError("instance or BLAS count exceeds the int32 indices of the format")
    if (instances["reserved"] != 0).any():
        raise FormatError("reserved instance fields are not zero")
    blas = instances["blas"]
    bad = (blas < 0) | (blas >= blas_count)
    if bad.any():
        raise FormatError(f"instance {int(np.flatnonzero(bad)[0])} names BLAS "
                          f"{int(blas[bad][0])}, outside [0, {blas_count})")
    unused = np.flatnonzero(np.bincount(blas, minlength=blas_count) == 0)
    if unused.size:
        raise FormatError(f"BLAS {int(unused[0])} is used by no instance")
    for field in ("transform", "inverse", "min", "max"):
        values = instances[field].reshape(count, -1)
        if not np.isfinite(values).all():
            where = int(np.flatnonzero(~np.isfinite(values).all(axis=1))[0])
            raise FormatError(f"instance {where} has a non-finite {field}")
    lo, hi = instances["min"], instances["max"]
    inverted = (lo > hi).any(axis=1)
    if inverted.any():
        raise FormatError(f"instance {int(np.flatnonzero(inverted)[0])} has min > max")

    arrays = tlas.arrays
    prim_index = arrays["prim_index"]
    if tlas.triangle_count != count or prim_index.shape[0] != count:
        raise FormatError(f"the TLAS is over {tlas.triangle_count} primitives with "
                          f"{prim_index.shape[0]} slots, there are {count} instances")
    if not (np.bincount(prim_index, minlength=count) == 1).all():
        raise FormatError("the TLAS does not hold every instance exactly once")
    left, count_arr, first = arrays["left"], arrays["count"], arrays["first"]
    node_min, node_max = arrays["node_min"], arrays["node_max"]
    leaves = np.flatnonzero(left < 0)
    sizes = count_arr[leaves].astype(np.int64)
    starts = np.cumsum(sizes) - sizes
    slots = np.repeat(first[leaves].astype(np.int64) - starts, sizes) + np.arange(count)
    covered = np.zeros(count, dtype=bool)
    covered[slots] = True
    if not covered.all():
        raise FormatError("the TLAS leaves' ranges overlap (some instance is in no leaf)")
    slot_leaf = np.repeat(leaves, sizes)
    inst = prim_index[slots]
    outside = ((lo[inst] < node_min[slot_leaf]) | (hi[inst] > node_max[slot_leaf])).any(axis=1)
    if outside.any():
        where = int(np.flatnonzero(outside)[0])
        raise FormatError(f"instance {int(inst[where])}'s world box is not inside its TLAS "
                          f"leaf {int(slot_leaf[where])}")
    interior = np.flatnonzero(left >= 0)
    for kid in (left[interior], left[interior] + 1):
        escapes = ((node_min[kid] < node_min[interior])
                   | (node_max[kid] > node_max[interior])).any(axis=1)
        if escapes.any():
            raise FormatError(f"TLAS node {int(kid[np.flatnonzero(escapes)[0]])}'s box is "
                              "not inside its parent's")


def encode_instanced(
    tlas: bytes,
    blas: list[bytes] | tuple[bytes, ...],
    instances: np.ndarray,
    stats: Mapping[str, object] | None = None,
) -> bytes:
    """One "inst" container from encoded bvh2 blobs: the TLAS (whose primitives are the
    instances) and the BLAS, the ``INSTANCE_DTYPE`` records and the container statistics.

    Everything is checked as :func:`decode_instanced` checks it (each blob decoded, checksum
    included), so a container that would be refused is never written.
    """
    records = np.asarray(instances)
    if records.dtype != INSTANCE_DTYPE or records.ndim != 1:
        raise FormatError(f"instances must be a 1-D INSTANCE_DTYPE array, not {records.dtype}"
                          f" with shape {records.shape}")
    blobs = [bytes(tlas), *(bytes(b) for b in blas)]
    tlas_tree = _decode_tree(memoryview(blobs[0]), "TLAS", True)
    for index, blob in enumerate(blobs[1:]):
        _decode_tree(memoryview(blob), f"BLAS {index}", True)
    _check_instanced(tlas_tree, len(blobs) - 1, records)

    stats_bytes = encode_stats(stats)
    layout = instanced_layout(records.shape[0], len(stats_bytes),
                              tuple(len(b) for b in blobs))
    header = _HEADER.pack(
        MAGIC, FORMAT_VERSION, BYTE_ORDER_MARK, 0, LAYOUT_INSTANCED, len(blobs) - 1,
        records.shape[0], 0, 0, len(stats_bytes), layout.total_length, 0,
    )
    directory = np.array(layout.blob_lengths, dtype="<u8")
    parts: list[bytes | np.ndarray] = [
        header, stats_bytes,
        bytes(layout.instances_offset - layout.stats_offset - len(stats_bytes)),
        np.ascontiguousarray(records), directory,
    ]
    end = layout.directory_offset + directory.nbytes
    for offset, blob in zip(layout.blob_offsets, blobs, strict=True):
        parts += [bytes(offset - end), blob]
        end = offset + len(blob)
    checksum = 0
    for part in parts:
        checksum = crc32(part, checksum)
    out = b"".join([*parts, struct.pack("<I", checksum)])
    if len(out) != layout.total_length:  # pragma: no cover - guards instanced_layout
        raise AssertionError("instanced_layout disagrees with the encoder")
    return out


def decode_instanced(
    data: bytes | bytearray | memoryview, *, verify_checksum: bool = True
) -> DecodedInstanced:
    """The trees, instances and statistics of an "inst" container (views on ``data``);
    raises :class:`FormatError` if it is invalid. ``verify_checksum=False`` skips only the
    CRC-32s (the container's and the embedded blobs'); the structure is always checked."""
    view = _byte_view(data)
    layout_tag = peek_layout(view)
    if layout_tag != LAYOUT_INSTANCED:
        raise FormatError("this is a bvh2 tree, not a two-level instanced container: decode "
                          "it with decode (BVH.from_bytes)")
    (_, _, _, reserved0, _, blas_count, instance_count, reserved1, reserved2, stats_length,
     total_length, reserved3) = _HEADER.unpack_from(view, 0)
    if reserved0 or reserved1 or reserved2 or reserved3:
        raise FormatError("reserved header fields are not zero")
    if blas_count > _INT32_MAX or instance_count > _INT32_MAX:
        raise FormatError("instance or BLAS count exceeds the int32 indices of the format")
    if len(view) != total_length:
        problem = "truncated" if len(view) < total_length else "trailing bytes"
        raise FormatError(f"{problem}: {len(view)} bytes, the header says {total_length}")
    directory_offset = (_align(HEADER_SIZE + stats_length)
                        + INSTANCE_DTYPE.itemsize * instance_count)
    directory_end = directory_offset + 8 * (blas_count + 1)
    if directory_end > total_length:
        raise FormatError(f"inconsistent counts: {instance_count} instances, {blas_count} "
                          f"BLAS and {stats_length} bytes of statistics do not fit in "
                          f"{total_length} bytes")
    lengths = np.frombuffer(view, "<u8", blas_count + 1, directory_offset)
    if (lengths > total_length).any():
        raise FormatError("a blob length in the directory exceeds the container")
    layout = instanced_layout(instance_count, stats_length, tuple(int(n) for n in lengths))
    if layout.total_length != total_length:
        raise FormatError(f"inconsistent counts: the sections need {layout.total_length} "
                          f"bytes, the header says {total_length}")
    if verify_checksum:
        _check_checksum(view, layout.checksum_offset)
    _check_padding(view, layout.stats_offset + stats_length, layout.instances_offset)
    end = directory_end
    for offset, length in zip(layout.blob_offsets, layout.blob_lengths, strict=True):
        _check_padding(view, end, offset)
        end = offset + length
    stats = _decode_stats(view[layout.stats_offset: layout.stats_offset + stats_length])
    instances = (np.frombuffer(view, INSTANCE_DTYPE, instance_count, layout.instances_offset)
                 if instance_count else np.empty(0, INSTANCE_DTYPE))
    trees = [
        _decode_tree(view[offset: offset + length], "TLAS" if i == 0 else f"BLAS {i - 1}",
                     verify_checksum)
        for i, (offset, length) in enumerate(
            zip(layout.blob_offsets, layout.blob_lengths, strict=True))
    ]
    _check_instanced(trees[0], blas_count, instances)
    return DecodedInstanced(trees[0], trees[1:], instances, stats)
