"""Raw triangles, the request body of ``application/x-clbvh-triangles``: T×3×3
little-endian float32, 36 bytes per triangle, no header."""

from __future__ import annotations

import numpy as np

from ..errors import FormatError
from ..protocol import RAW_TRIANGLE_BYTES
from .checks import byte_view


def triangles_to_bytes(triangles: np.ndarray) -> bytes:
    """(T,3,3) triangles as the raw request body: little-endian float32, 36 bytes each."""
    array = np.asarray(triangles)
    if array.ndim != 3 or array.shape[1:] != (3, 3):
        raise FormatError(f"triangles must have shape (T, 3, 3), not {array.shape}")
    return np.ascontiguousarray(array, dtype="<f4").tobytes()


def triangles_from_bytes(data: bytes | bytearray | memoryview) -> np.ndarray:
    """The inverse of :func:`triangles_to_bytes` (a read-only view when given ``bytes``)."""
    view = byte_view(data)
    if len(view) % RAW_TRIANGLE_BYTES:
        raise FormatError(f"raw triangles are {RAW_TRIANGLE_BYTES} bytes each; {len(view)} is "
                          "not a multiple")
    return np.frombuffer(view, "<f4").reshape(-1, 3, 3)
