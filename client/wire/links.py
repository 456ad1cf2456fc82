"""``LinkDecoder``: a tree's ``left``, ``right`` and ``first``, derived from its node records
while the blob arrives, so that ``decode`` finds them made at the last byte."""

from __future__ import annotations

import numpy as np

from ..errors import FormatError
from ..memory import host_array
from .checks import byte_view
from .header import check_preamble
from .layout import (
    HEADER_STRUCT,
    INT32_MAX,
    LAYOUT_BVH2,
    NODE_DTYPE,
    Header,
    SectionLayout,
    section_layout,
)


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
        self.left = host_array((node_count,), np.int32)
        self.right = host_array((node_count,), np.int32)
        self.first = host_array((node_count,), np.int32)
        self._interior = host_array((node_count,), np.bool_)
        self._derived = 0  # records [0, _derived) are done
        self._interiors = 0
        #: The interior firsts are in ``first`` (every record done, counts consistent).
        self.complete = False

    @classmethod
    def start(cls, head: bytes | bytearray | memoryview) -> LinkDecoder | None:
        try:
            tag = check_preamble(byte_view(head))
        except FormatError:
            return None
        (_, version, _, _, _, node_count, interior_count, prim_count, _, stats_length, _,
         _) = HEADER_STRUCT.unpack_from(head, 0)
        if tag != LAYOUT_BVH2 or not cls.MIN_NODES <= node_count <= INT32_MAX \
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
            children_into(link, leaf, self.left[a:b], self.right[a:b])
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


def children_into(link: np.ndarray, leaf: np.ndarray, left: np.ndarray,
                  right: np.ndarray) -> None:
    """The records' children: ``right`` = link, -1 for leaves; ``left`` = right - 1, -1 for
    leaves (right - 1 + 1). In place, with no temporaries: about twice as fast as
    ``np.where``."""
    np.copyto(right, link)
    np.copyto(right, np.int32(-1), where=leaf)
    np.subtract(right, np.int32(1), out=left)
    np.add(left, leaf, out=left, casting="unsafe")
