"""The coordinate range the engine builds over, and its last check before the device.

``input/meshio.py`` validates every source against :data:`MAX_ABS_COORDINATE` and names the
offending triangles; :func:`check_device_coordinates` is the engine's own guard on the
float32 array it is about to upload, so a caller that skipped validation (or a parser that
got it wrong for some dtype) gets a typed error instead of a kernel reading infinities.
"""

from __future__ import annotations

import numpy as np

from .errors import CoordinateOutOfRange, NonFiniteCoordinates

#: Largest accepted ``|coordinate|``. Why 2^100 and not float32's ~2^128: the engine
#: normalises surface areas by the root box's extent, and works with sums of coordinates
#: (centroids are sums of three vertices, box extents are differences of two). With every
#: coordinate at most 2^100, an extent is at most 2^101 and a three-vertex sum at most
#: 2^102, so float32 keeps ~2^26 of headroom for the sums the kernels form before
#: normalising; nothing overflows to infinity mid-build. Real meshes are nowhere near it.
MAX_ABS_COORDINATE = 2.0**100


def check_device_coordinates(array: np.ndarray) -> None:
    """Raise unless every coordinate of ``array`` is finite and within the limit.

    Two reductions and no temporaries (NaN propagates through min/max, an infinity lands
    outside the limits); the comparison is made in float64 whatever the array's dtype.
    """
    if array.size == 0:
        return
    low, high = float(array.min()), float(array.max())
    if low >= -MAX_ABS_COORDINATE and high <= MAX_ABS_COORDINATE:
        return
    if not (np.isfinite(low) and np.isfinite(high)):
        raise NonFiniteCoordinates(
            "the triangles handed to the device have NaN or infinite coordinates "
            "(load them with clbvh.service.meshio.load_triangles, which names the "
            "offending triangles)")
    raise CoordinateOutOfRange(
        f"the triangles handed to the device have coordinates beyond ±2^100 (from {low:.6g} "
        f"to {high:.6g})", low=low, high=high, max_abs_coordinate=MAX_ABS_COORDINATE)
