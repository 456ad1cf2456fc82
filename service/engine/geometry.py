"""Box formulas every builder shares: the power-of-two area scale, half areas, bin counts.

One definition each, in float64 (the reference and the host statistics) and in float32 with
the kernels' operation order (kernels/common.h), so the host builder, the device builder's
host side and the statistics compute the same numbers the kernels do.
"""

from __future__ import annotations

import math

import numpy as np

F32 = np.float32
_INF32 = F32(np.inf)

#: Largest area scale: the device holds the scale in float32 (max about 2^128). A root
#: extent below 2^-126 (subnormal scenes) is scaled up by 2^126 only; its areas stay far
#: above float32's smallest normal, so costs stay finite and ordered.
MAX_AREA_SCALE_EXPONENT = 126


def _power_of_two_below(root_lo: object, root_hi: object, lowest: int, highest: int) -> float:
    """2^-e for the largest root extent m·2^e (0.5 <= m < 1), e clamped to [lowest, highest];
    1 for an empty, point-like or non-finite box. Scaling by it is exact."""
    lo = np.asarray(root_lo, dtype=np.float64)
    hi = np.asarray(root_hi, dtype=np.float64)
    extent = float(np.max(hi - lo)) if lo.size else 0.0
    if not extent > 0.0 or not math.isfinite(extent):
        return 1.0
    _, exponent = math.frexp(extent)
    return math.ldexp(1.0, max(lowest, min(-exponent, highest)))


def area_scale(root_lo: object, root_hi: object) -> float:
    """The builders' area scale: a power of two near 1/max(root extent), so that areas stay
    in range for scenes at 1e-18 or 1e18."""
    return _power_of_two_below(root_lo, root_hi, -(2**31), MAX_AREA_SCALE_EXPONENT)


def frame_scale(root_lo: object, root_hi: object) -> float:
    """The ray query's frame (kernels/raycast.cl): the area scale's rule, clamped to 2^±126
    on both sides. The client's numpy traversal keeps its own copy (it cannot import the
    engine); tests check that the two agree."""
    return _power_of_two_below(root_lo, root_hi, -MAX_AREA_SCALE_EXPONENT,
                               MAX_AREA_SCALE_EXPONENT)


def half_area(lo: np.ndarray, hi: np.ndarray, scale: float) -> np.ndarray:
    """Half the surface area of boxes (..., 3) after scaling, in float64; empty boxes
    (lo > hi) give 0."""
    d = np.subtract(hi, lo, dtype=np.float64)
    d *= scale
    np.maximum(d, 0.0, out=d)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return x * y + y * z + z * x


def half_area32(lo: np.ndarray, hi: np.ndarray, scale: np.float32) -> np.ndarray:
    """common.h ``half_area``: float32, the kernel's operation order, on (..., 3) boxes or
    (..., 4) float4 rows (w unused); one temporary, worked on in place."""
    d = np.subtract(hi, lo)
    d *= scale
    np.maximum(d, F32(0), out=d)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    area = x * y
    area += y * z
    area += z * x
    return area


def bins_for(n: int, bins: int, adaptive: bool) -> int:
    """Bins of a node of n primitives (common.h ``bins_for``): small nodes cannot use many."""
    return min(bins, 4 + n // 16) if adaptive else bins


def bin_scale(extent: float, bins: int) -> float:
    """bins / extent in float64, or 0 for an axis that cannot be binned: no extent, or one so
    small that the device's float32 ``bins / extent`` overflows (common.h ``bin_scale``)."""
    with np.errstate(divide="ignore", over="ignore"):
        k32 = np.float32(bins) / np.float32(extent)
    return bins / extent if extent > 0.0 and np.isfinite(k32) else 0.0


def bin_scales32(extent: np.ndarray, bins: int) -> np.ndarray:
    """common.h ``bin_scale`` on float32 extents, per axis (0 where an axis cannot be
    binned)."""
    with np.errstate(divide="ignore", over="ignore"):
        k = F32(bins) / extent
    return np.where((extent > 0) & (k < _INF32), k, F32(0)).astype(F32)
