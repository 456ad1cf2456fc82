"""Validation: vertex indices, then coordinates (finite, within ``MAX_ABS_COORDINATE``, compared
in float64 whatever the dtype), then the float32 triangles gathered; ``drop_invalid`` drops
bad triangles instead of refusing the mesh. Errors name the first offending triangles."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from clbvh.client.memory import host_array as new_array
from clbvh.client.memory import row_items

from ..engine.coordinates import MAX_ABS_COORDINATE
from ..engine.errors import (
    CoordinateOutOfRange,
    EmptyMesh,
    IndexOutOfRange,
    MeshError,
    MeshTooLarge,
    NonFiniteCoordinates,
)
from ..engine.threads import run_pieces

#: How many offending triangle indices an error lists in its ``details``.
MAX_REPORTED = 10


@dataclass
class Triangles:
    """Validated triangles ready for ``engine.build``."""

    #: ``(T, 3, 3)`` float32, C-contiguous, every coordinate finite and within
    #: :data:`MAX_ABS_COORDINATE`.
    array: np.ndarray
    #: Triangles dropped by ``drop_invalid=True`` (0 otherwise).
    dropped: int = 0
    #: Triangles in the source, before dropping.
    source_triangles: int = 0
    #: The format the input was read as (``None`` for in-memory arrays/meshes).
    format: str | None = None
    #: Source index of every kept triangle when some were dropped (``None`` when none
    #: were), so a caller can map ``prim_index`` back to the source.
    kept: np.ndarray | None = None

    @property
    def count(self) -> int:
        return int(self.array.shape[0])

    @property
    def source_count(self) -> int:
        """Triangles a tree built from these refers to: ``engine.build`` makes ``prim_index``
        name the source's triangles, dropped ones included (the wire header's T)."""
        return self.source_triangles if self.kept is not None else self.count


def check_limit(count: int, max_triangles: int | None) -> None:
    if max_triangles is not None and count > max_triangles:
        raise MeshTooLarge(
            f"the mesh has {count} triangles, more than the limit of {max_triangles}",
            triangles=int(count), max_triangles=int(max_triangles))


def as_vertices(vertices: Any) -> np.ndarray:
    try:
        array = np.asarray(vertices)
    except Exception as exc:
        raise MeshError(f"vertices are not an array: {exc}") from exc
    if array.dtype.kind not in "fiu" or array.ndim != 2 or array.shape[1] != 3:
        raise MeshError(f"vertices must be a real (V, 3) array, got shape {array.shape} "
                        f"dtype {array.dtype}", shape=list(array.shape))
    return array


def as_faces(faces: Any) -> np.ndarray:
    try:
        array = np.asarray(faces)
    except Exception as exc:
        raise MeshError(f"faces are not an array: {exc}") from exc
    if array.size == 0 and array.dtype.kind == "f":
        array = array.astype(np.int64)  # an empty list comes in as float64
    if array.dtype.kind not in "iu":
        raise MeshError(f"faces must be integer vertex indices, got dtype {array.dtype}",
                        dtype=str(array.dtype))
    if array.ndim != 2 or array.shape[1] != 3:
        raise MeshError(f"faces must have shape (F, 3), got {array.shape}",
                        shape=list(array.shape))
    return array


def _first(indices: Iterable[int]) -> list[int]:
    return [int(i) for i in list(indices)[:MAX_REPORTED]]


def from_indexed(vertices: np.ndarray, faces: np.ndarray, drop_invalid: bool,
                  max_triangles: int | None, fmt: str | None) -> Triangles:
    """Validate indices first (a face must name existing vertices), then coordinates per
    vertex (cheaper than per triangle corner), and gather the float32 triangles."""
    count = int(faces.shape[0])
    if count == 0:
        raise EmptyMesh("the mesh has no triangles", format=fmt, triangles_in_source=0)
    check_limit(count, max_triangles)
    nv = int(vertices.shape[0])
    if faces.min() < 0 or faces.max() >= nv:  # two reductions in the common case
        bad_index = ((faces < 0) | (faces >= nv)).any(axis=1)
        where = np.flatnonzero(bad_index)
        face = faces[where[0]]
        raise IndexOutOfRange(
            f"{where.size} of {count} faces refer to vertices that do not exist "
            f"(there are {nv} vertices; face {int(where[0])} is {face.tolist()}); "
            f"first offending triangles: {_first(where)}",
            format=fmt, triangles=_first(where), count=int(where.size), vertex_count=nv)
    bad_vertex_nonfinite, bad_vertex_range = _coordinate_masks(vertices)
    nonfinite = bad_vertex_nonfinite[faces].any(axis=1) if bad_vertex_nonfinite is not None \
        else None
    out_of_range = bad_vertex_range[faces].any(axis=1) if bad_vertex_range is not None \
        else None
    vertices32 = np.ascontiguousarray(vertices.astype(np.float32, copy=False) if (
        nonfinite is None and out_of_range is None) else _safe_float32(vertices))
    # Each vertex as one 12-byte item: a gather of items is ~2.5x faster than
    # ``vertices32[faces]``'s gather of rows (the same bytes).
    items = row_items(vertices32)

    def gather(keep: np.ndarray | None) -> np.ndarray:
        chosen = faces if keep is None else faces[keep]
        out = new_array(chosen.shape, items.dtype)
        _parallel_take(items, chosen, out)
        return out.view(np.float32).reshape(-1, 3, 3)

    return _finish(gather, count, nonfinite, out_of_range, drop_invalid, fmt)


#: Gathers of at least this many faces are split over two threads (numpy's take releases
#: the GIL).
PARALLEL_GATHER_FACES = 1 << 18


#: Pieces of a parallel gather (``threads.run_pieces``: taken as each thread gets free).
GATHER_PIECES = 8


def _parallel_take(items: np.ndarray, faces: np.ndarray, out: np.ndarray) -> None:
    """``np.take(items, faces, out=out)`` for in-range ``faces``; when it is large, in
    ``GATHER_PIECES`` pieces on this thread and the helper (``threads.run_pieces``)."""
    count = faces.shape[0]
    if count < PARALLEL_GATHER_FACES:
        np.take(items, faces, out=out, mode="clip")  # in range (checked): no buffering
        return
    bounds = [count * k // GATHER_PIECES for k in range(GATHER_PIECES + 1)]

    def take_piece(k: int) -> None:
        a, b = bounds[k], bounds[k + 1]
        np.take(items, faces[a:b], out=out[a:b], mode="clip")

    run_pieces(GATHER_PIECES, take_piece)


def from_array(array: np.ndarray, drop_invalid: bool, max_triangles: int | None,
                fmt: str | None, owned: bool = False) -> Triangles:
    """``owned``: ``array`` (a view of a buffer the caller hands over) may be used in
    place when it is writable float32."""
    if array.dtype.kind not in "fiu" or array.ndim != 3 or array.shape[1:] != (3, 3):
        raise MeshError(f"triangles must be a real (T, 3, 3) array, got shape {array.shape} "
                        f"dtype {array.dtype}", shape=list(array.shape), format=fmt)
    count = int(array.shape[0])
    if count == 0:
        raise EmptyMesh("the mesh has no triangles", format=fmt, triangles_in_source=0)
    check_limit(count, max_triangles)
    flat = array.reshape(count, 9)
    nonfinite, out_of_range = _coordinate_masks(flat)
    source = array if nonfinite is None and out_of_range is None else _safe_float32(array)

    def gather(keep: np.ndarray | None) -> np.ndarray:
        chosen = source if keep is None else source[keep]
        # Always an owned, writeable array: a raw body arrives as a read-only view of the
        # request bytes, and the engine may hand the array to OpenCL as a host pointer.
        if chosen.dtype == np.float32 and chosen.flags.c_contiguous and \
                chosen.flags.writeable and (chosen.base is None or (owned and keep is None)):
            return chosen
        return np.array(chosen, dtype=np.float32, order="C")

    return _finish(gather, count, nonfinite, out_of_range, drop_invalid, fmt)


def _coordinate_masks(rows: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Per row: any non-finite coordinate; any finite coordinate beyond the limit.

    ``None`` stands for "no row is bad", so the common case allocates nothing more. The
    range is checked on the input's values *before* any cast to float32, so 1e300 is
    reported as out of range, not as the infinity float32 would make it; and every
    comparison is made in float64, whatever the dtype and byte order: in the input's own
    dtype the limit itself may not exist (float16's 2^100 is infinity, so an infinity would
    compare within it).
    """
    if rows.size == 0:
        return None, None
    # The common case in two reductions and no temporaries: NaN propagates through
    # min/max, and an infinity or an out-of-range value lands outside the limits.
    low, high = float(rows.min()), float(rows.max())
    if low >= -MAX_ABS_COORDINATE and high <= MAX_ABS_COORDINATE:
        return None, None
    if rows.dtype.kind in "iu":
        beyond = np.abs(rows.astype(np.float64)) > MAX_ABS_COORDINATE
        return None, (beyond.any(axis=1) if beyond.any() else None)
    finite = np.isfinite(rows)
    nonfinite = None
    if not finite.all():
        nonfinite = ~finite.all(axis=1)
    out_of_range = None
    if float(np.finfo(rows.dtype).max) > MAX_ABS_COORDINATE:  # else only infinities beyond
        with np.errstate(invalid="ignore"):  # NaN compares False
            beyond = np.abs(rows) > rows.dtype.type(MAX_ABS_COORDINATE)  # exact: 2^100
        out_of_range = beyond.any(axis=1) if beyond.any() else None
    return nonfinite, out_of_range


def _safe_float32(values: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):
        return values.astype(np.float32)


def _finish(gather: Any, count: int, nonfinite: np.ndarray | None,
            out_of_range: np.ndarray | None, drop_invalid: bool,
            fmt: str | None) -> Triangles:
    if nonfinite is None and out_of_range is None:
        return Triangles(gather(None), 0, count, fmt)
    if not drop_invalid:
        if nonfinite is not None:
            where = np.flatnonzero(nonfinite)
            raise NonFiniteCoordinates(
                f"{where.size} of {count} triangles have NaN or infinite coordinates; "
                f"first offending triangles: {_first(where)} (drop_invalid drops them)",
                format=fmt, triangles=_first(where), count=int(where.size))
        where = np.flatnonzero(out_of_range)
        raise CoordinateOutOfRange(
            f"{where.size} of {count} triangles have coordinates beyond ±2^100 "
            f"(|x| ≤ {MAX_ABS_COORDINATE:.6g}); first offending triangles: {_first(where)} "
            "(drop_invalid drops them)",
            format=fmt, triangles=_first(where), count=int(where.size),
            max_abs_coordinate=MAX_ABS_COORDINATE)
    bad = np.zeros(count, dtype=bool)
    for mask in (nonfinite, out_of_range):
        if mask is not None:
            bad |= mask
    keep = np.flatnonzero(~bad)
    dropped = count - int(keep.size)
    if keep.size == 0:
        raise EmptyMesh(f"all {count} triangles have non-finite or out-of-range "
                        "coordinates and were dropped: no triangles left",
                        format=fmt, triangles_in_source=count, dropped=dropped)
    return Triangles(gather(keep), dropped, count, fmt, keep.astype(np.int64))
