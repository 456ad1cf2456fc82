"""Checks shared by the writer and the reader: the arrays' dtypes and shapes, the tree's
structure, the checksum and the padding. Each failure is a ``FormatError`` naming it."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..checksum import crc32
from ..errors import FormatError


def wire_array(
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


def byte_view(data: bytes | bytearray | memoryview) -> memoryview:
    """``data`` as a flat memoryview of bytes (any contiguous buffer; no copy)."""
    try:
        return memoryview(data).cast("B")
    except TypeError as exc:
        raise FormatError(f"a blob must be contiguous bytes, not {type(data).__name__}") from exc


def check_checksum(view: memoryview, checksum_offset: int,
                   computed: int | None = None) -> None:
    """The CRC-32 stored in the last 4 bytes must be that of every byte before them
    (``computed``: that CRC, when the caller has it already)."""
    stored = int.from_bytes(bytes(view[checksum_offset:]), "little")
    actual = crc32(view[:checksum_offset]) if computed is None else computed
    if stored != actual:
        raise FormatError(
            f"checksum mismatch (stored {stored:08x}, computed {actual:08x}): corrupted"
        )


def fail_at(bad: np.ndarray, what: str) -> None:
    """Raise naming the first node where ``bad`` holds (vectorised check, scalar message)."""
    if bad.any():
        node = int(np.flatnonzero(bad)[0])
        raise FormatError(f"node {node} {what}")


def check_structure(
    node_min: np.ndarray,
    node_max: np.ndarray,
    link: np.ndarray,
    count: np.ndarray,
    interior_first: np.ndarray,
    prim_index: np.ndarray,
    triangle_count: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Every invariant a traversal relies on: a rooted binary tree of finite boxes whose
    leaves hold every slot of ``prim_index`` once and whose indices are in range.

    ``node_min``/``node_max`` are the (N, 3) float32 boxes (views of the records are fine),
    ``link``/``count`` the records' two int32 fields (contiguous). Every box is finite with
    min <= max; children come after their parent and every node but the root has exactly
    one parent, so a traversal from node 0 terminates and visits each node once; the leaf
    ranges tile ``prim_index`` (each slot in exactly one leaf); its entries are distinct and
    < ``triangle_count`` (each triangle in at most one slot). Returns the interior nodes'
    indices and the leaf mask, which the caller reuses.
    """
    check_boxes(node_min, node_max)
    node_count = link.shape[0]
    prim_count = prim_index.shape[0]
    fail_at(count < 0, "has a negative count")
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
    check_leaves_tile(leaf_first, leaf_count, prim_count)
    if interior_first.shape[0] and (
        interior_first.min() < 0 or interior_first.max() > prim_count
    ):
        raise FormatError(f"an interior node's first lies outside [0, {prim_count}]")
    if prim_count and (prim_index.min() < 0 or prim_index.max() >= triangle_count):
        raise FormatError(f"prim_index has values outside [0, {triangle_count})")
    check_distinct(prim_index, triangle_count)
    return interior_nodes, leaf


def check_boxes(node_min: np.ndarray, node_max: np.ndarray) -> None:
    """Every node's box is finite with min <= max on each axis."""
    # Fast path: max - min is >= 0 and < inf on every axis only if both are finite (NaN
    # and inf propagate) and min <= max. It fails for finite boxes wider than float32's
    # range too, which the exact check below then accepts. One axis at a time: long
    # strided loops, ~1.5x faster than on (N, 3) rows.
    extent = np.empty(node_min.shape[0], np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        for axis in range(3):
            np.subtract(node_max[:, axis], node_min[:, axis], out=extent)
            if not (extent.min(initial=0.0) >= 0 and extent.max(initial=0.0) < np.inf):
                break
        else:
            return
    finite = np.isfinite(node_min).all(axis=1) & np.isfinite(node_max).all(axis=1)
    fail_at(~finite, "has a box that is not finite")
    fail_at((node_min > node_max).any(axis=1), "has a box with min > max")


def check_leaves_tile(leaf_first: np.ndarray, leaf_count: np.ndarray, prim_count: int) -> None:
    """The leaves' ranges, each inside ``[0, prim_count)`` and ``prim_count`` slots in all,
    cover every slot exactly once.

    They do iff the starts are distinct, the ends are distinct, and the starts with
    ``prim_count`` are the ends with 0: following each range to the one starting at its end
    then walks from 0 to ``prim_count`` through every range (boolean marks, no sort).
    """
    leaf_end = leaf_first + leaf_count
    starts = np.zeros(prim_count + 1, dtype=bool)
    ends = np.zeros(prim_count + 1, dtype=bool)
    starts[leaf_first] = True
    ends[leaf_end] = True
    leaves = leaf_first.shape[0]
    if (np.count_nonzero(starts) == leaves and np.count_nonzero(ends) == leaves
            and starts[0] and ends[prim_count]
            and np.array_equal(starts[1:prim_count], ends[1:prim_count])):
        return
    opened = np.bincount(leaf_first, minlength=prim_count + 1)
    closed = np.bincount(leaf_end, minlength=prim_count + 1)
    depth = np.cumsum(opened[:prim_count] - closed[:prim_count])  # leaves holding each slot
    slot = int(np.flatnonzero(depth != 1)[0])
    raise FormatError(f"the leaves do not tile prim_index: slot {slot} is in "
                      f"{int(depth[slot])} leaves (leaf ranges overlap)")


def check_distinct(prim_index: np.ndarray, triangle_count: int) -> None:
    """No triangle index appears twice in ``prim_index`` (entries in ``[0, triangle_count)``)."""
    prim_count = prim_index.shape[0]
    if prim_count < 2:
        return
    if triangle_count <= 4 * prim_count:  # a mask of T bytes is cheaper than a sort
        seen = np.zeros(triangle_count, dtype=bool)
        seen[prim_index] = True
        if int(np.count_nonzero(seen)) == prim_count:
            return
    ordered = np.sort(prim_index)
    repeated = np.flatnonzero(ordered[1:] == ordered[:-1])
    if repeated.size:
        raise FormatError(f"triangle {int(ordered[repeated[0]])} appears more than once in "
                          "prim_index (each triangle is in at most one leaf slot)")


def check_padding(view: memoryview, start: int, end: int) -> None:
    if any(view[start:end]):
        raise FormatError(f"padding bytes [{start}, {end}) are not zero")


def check_arrays(arrays: Mapping[str, np.ndarray], triangle_count: int | None = None) -> None:
    """Raise :class:`FormatError` unless the seven arrays are a tree a traversal can trust:
    what ``decode`` checks with ``check_tree=True`` (``encode`` with ``check_tree``), for
    arrays at hand (e.g. a tree decoded with ``check_tree=False``)."""
    left = wire_array(arrays, "left", np.int32, (-1,))
    node_count = left.shape[0]
    node_min = wire_array(arrays, "node_min", np.float32, (node_count, 3))
    node_max = wire_array(arrays, "node_max", np.float32, (node_count, 3))
    right = wire_array(arrays, "right", np.int32, (node_count,))
    first = wire_array(arrays, "first", np.int32, (node_count,))
    count = np.ascontiguousarray(wire_array(arrays, "count", np.int32, (node_count,)))
    prim_index = wire_array(arrays, "prim_index", np.int32, (-1,))
    if node_count == 0:
        raise FormatError("a BVH needs at least one node (the root)")
    leaf = left == -1
    fail_at(leaf != (count != 0), "has a count that does not match its children")
    fail_at(~leaf & (right != left + 1), "has right != left + 1 (siblings not adjacent)")
    check_structure(node_min, node_max, np.where(leaf, first, right), count,
                    np.compress(~leaf, first), prim_index,
                    prim_index.shape[0] if triangle_count is None else triangle_count)
