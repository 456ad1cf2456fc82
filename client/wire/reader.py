"""Reading a bvh2 blob: ``decode``, every check of docs/FORMAT.md, views on the bytes."""

from __future__ import annotations

import numpy as np

from ..errors import FormatError
from ..memory import host_array
from .checks import byte_view, check_checksum, check_padding, check_structure
from .header import read_header
from .layout import NODE_DTYPE, Header, SectionLayout, section_layout
from .links import LinkDecoder, children_into
from .statistics import decode_stats


def _section(buffer: bytearray | memoryview, dtype: str, length: int, offset: int) -> np.ndarray:
    """A view of ``length`` items at ``offset`` (empty sections may sit at the very end)."""
    if length == 0:
        return np.empty(0, dtype)
    return np.frombuffer(buffer, dtype, length, offset)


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
    view = byte_view(data)
    header = read_header(view)
    layout = _checked_layout(view, header)
    if verify_checksum:
        check_checksum(view, layout.checksum_offset, checksum)
    if header.node_count == 0:
        raise FormatError("a BVH needs at least one node (the root)")
    _check_paddings(view, header, layout)
    stats = decode_stats(view[layout.stats_offset: layout.stats_offset + layout.stats_length])

    records = np.frombuffer(view, NODE_DTYPE, header.node_count, layout.nodes_offset)
    interior_first = _section(view, "<i4", header.interior_count, layout.interior_first_offset)
    prim_index = _section(view, "<i4", header.prim_count, layout.prim_index_offset)
    derived = (links.arrays() if links is not None and not check_tree
               and links.matches(header, layout) else None)
    if derived is None:  # else made as the blob arrived, from these very bytes
        derived = _derive_links(records, interior_first, prim_index, header, check_tree)
    left, right, first = derived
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


def _checked_layout(view: memoryview, header: Header) -> SectionLayout:
    """The sections' offsets, after checking that the blob has the header's length and
    that the counts lay out exactly that many bytes."""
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
    return layout


def _check_paddings(view: memoryview, header: Header, layout: SectionLayout) -> None:
    """Every padding range of the version's layout is zero."""
    stats_end = layout.stats_offset + layout.stats_length
    if header.version == 1:
        check_padding(view, stats_end, layout.nodes_offset)
    else:
        check_padding(view, layout.arrays_end, layout.stats_offset)
        check_padding(view, stats_end, layout.trailer_offset)
    check_padding(view, layout.interior_first_offset + 4 * header.interior_count,
                  layout.prim_index_offset)


def _derive_links(records: np.ndarray, interior_first: np.ndarray, prim_index: np.ndarray,
                  header: Header, check_tree: bool
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``left``, ``right`` and ``first`` from the records and the interior firsts, after
    the structure checks (``check_tree``) or the one count they need."""
    # A contiguous copy of the link field: ``first`` is built in place from it.
    link = host_array((header.node_count,), np.int32)
    link[...] = records["right_or_first"]
    if check_tree:
        count = np.array(records["count"], dtype=np.int32)  # read several times
        interior_nodes, leaf = check_structure(records["min"], records["max"], link, count,
                                               interior_first, prim_index,
                                               header.triangle_count)
    else:
        leaf = records["count"] != 0
        interior_nodes = np.flatnonzero(~leaf)
        if interior_nodes.shape[0] != header.interior_count:  # else first cannot be built
            raise FormatError(
                f"inconsistent counts: {header.interior_count} interior firsts for "
                f"{interior_nodes.shape[0]} interior nodes"
            )
    left, right = host_array(link.shape, np.int32), host_array(link.shape, np.int32)
    children_into(link, leaf, left, right)
    first = link  # the leaves' firsts are already in place
    first[interior_nodes] = interior_first
    return left, right, first
