"""Two-level containers (layout "inst", docs/FORMAT.md): bvh2 blobs for the TLAS and each
BLAS, one record per instance, the container's statistics and checksum."""

from __future__ import annotations

import struct
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..checksum import crc32
from ..errors import FormatError
from .checks import byte_view, check_checksum, check_padding
from .header import peek_layout, read_header
from .layout import (
    BYTE_ORDER_MARK,
    CHECKSUM_SIZE,
    FORMAT_VERSION,
    HEADER_SIZE,
    HEADER_STRUCT,
    INT32_MAX,
    LAYOUT_INSTANCED,
    MAGIC,
    align16,
)
from .reader import decode
from .statistics import decode_stats, encode_stats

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
    instances_offset = align16(stats_offset + stats_length)
    directory_offset = instances_offset + INSTANCE_DTYPE.itemsize * instance_count
    end = directory_offset + 8 * len(blob_lengths)
    offsets = []
    for length in blob_lengths:
        start = align16(end)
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
    if count > INT32_MAX or blas_count > INT32_MAX:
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
    header = HEADER_STRUCT.pack(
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
    view = byte_view(data)
    layout_tag = peek_layout(view)
    if layout_tag != LAYOUT_INSTANCED:
        raise FormatError("this is a bvh2 tree, not a two-level instanced container: decode "
                          "it with decode (BVH.from_bytes)")
    (_, _, _, reserved0, _, blas_count, instance_count, reserved1, reserved2, stats_length,
     total_length, reserved3) = HEADER_STRUCT.unpack_from(view, 0)
    if reserved0 or reserved1 or reserved2 or reserved3:
        raise FormatError("reserved header fields are not zero")
    if blas_count > INT32_MAX or instance_count > INT32_MAX:
        raise FormatError("instance or BLAS count exceeds the int32 indices of the format")
    if len(view) != total_length:
        problem = "truncated" if len(view) < total_length else "trailing bytes"
        raise FormatError(f"{problem}: {len(view)} bytes, the header says {total_length}")
    directory_offset = (align16(HEADER_SIZE + stats_length)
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
        check_checksum(view, layout.checksum_offset)
    check_padding(view, layout.stats_offset + stats_length, layout.instances_offset)
    end = directory_end
    for offset, length in zip(layout.blob_offsets, layout.blob_lengths, strict=True):
        check_padding(view, end, offset)
        end = offset + length
    stats = decode_stats(view[layout.stats_offset: layout.stats_offset + stats_length])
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
