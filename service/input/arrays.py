"""Array formats: raw little-endian float32 triangles (36 bytes each, no header) and ``.npy``
(a ``(T, 3, 3)`` array of real numbers, never unpickled)."""

from __future__ import annotations

import io
import math

import numpy as np
from clbvh.client.protocol import RAW_TRIANGLE_BYTES

from ..engine.errors import (
    MeshError,
    UnreadableMesh,
)
from .validate import Triangles, check_limit, from_array


def from_raw(data: bytes | memoryview, drop_invalid: bool, max_triangles: int | None,
              copy: bool = True) -> Triangles:
    if len(data) % RAW_TRIANGLE_BYTES:
        raise UnreadableMesh(
            f"raw triangle data must be a multiple of {RAW_TRIANGLE_BYTES} bytes "
            f"(3 vertices × 3 little-endian float32); got {len(data)} bytes, "
            f"{len(data) % RAW_TRIANGLE_BYTES} left over", format="raw", bytes=len(data))
    count = len(data) // RAW_TRIANGLE_BYTES
    check_limit(count, max_triangles)
    array = np.frombuffer(data, dtype="<f4").reshape(count, 3, 3)
    # A writable buffer handed over (copy=False) is used in place; bytes are read-only.
    return from_array(array, drop_invalid, max_triangles, "raw",
                       owned=not copy and array.flags.writeable)


def from_npy(data: bytes, drop_invalid: bool, max_triangles: int | None) -> Triangles:
    stream = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            shape, _fortran, dtype = np.lib.format.read_array_header_1_0(stream)
        else:
            shape, _fortran, dtype = np.lib.format.read_array_header_2_0(stream)
    except Exception as exc:  # numpy raises ValueError, but a bad header can raise others
        raise UnreadableMesh(f"not a readable .npy array: {exc}", format="npy") from exc
    if dtype.hasobject or dtype.kind not in "fiu":
        raise UnreadableMesh(f".npy array must be real numbers, got dtype {dtype}",
                             format="npy", dtype=str(dtype))
    if len(shape) != 3 or shape[1:] != (3, 3):
        raise MeshError(f".npy array must have shape (T, 3, 3), got {tuple(shape)}",
                        format="npy", shape=list(shape))
    check_limit(int(shape[0]), max_triangles)
    needed = math.prod(shape) * dtype.itemsize
    body = len(data) - stream.tell()
    if needed > body:
        raise UnreadableMesh(
            f".npy header declares {tuple(shape)} {dtype} ({needed} bytes) but only "
            f"{body} bytes follow: truncated", format="npy")
    try:
        array = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as exc:
        raise UnreadableMesh(f"not a readable .npy array: {exc}", format="npy") from exc
    return from_array(array, drop_invalid, max_triangles, "npy")
