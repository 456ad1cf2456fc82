"""Tiny meshes skip the device: the subtree kernel's algorithm, ported to float32 numpy.

A mesh of at most ``subtree_threshold`` triangles is built on the device by exactly one
work-item of ``build_subtrees`` (kernels/subtree.cl), after the bounds kernels. Below the
crossover ``HOST_MAX_TRIANGLES`` (measured by bench/bench_host.py) launching those kernels
costs more than the whole build, so this port runs on the host instead. It repeats the
kernel's float32 arithmetic operation for operation (the kernels disable contraction and
round divisions correctly), so its output bytes are the device's; tests compare them.
"""

from __future__ import annotations

import time

import numpy as np

from .geometry import area_scale, bin_scales32, bins_for, half_area32
from .options import SAH_DEPTH_LIMIT, BuildOptions
from .result import BuildResult

#: Largest mesh built on the host (bench/results/host.md shows the crossover).
HOST_MAX_TRIANGLES = 8

F32 = np.float32
_INF = F32(np.inf)


def _best_plane(lo: np.ndarray, hi: np.ndarray, cen: np.ndarray, c_lo: np.ndarray,
                scale: np.ndarray, nb: int, area_scale: np.float32
                ) -> tuple[int, int, np.ndarray | None, np.float32]:
    """bins.h accumulate_bins + best_bin_plane: (axis, plane, bin of each primitive, metric)."""
    best, best_axis, best_plane, best_bins = _INF, -1, -1, None
    for axis in range(3):
        if not scale[axis] > 0:
            continue
        b = np.minimum(((cen[:, axis] - c_lo[axis]) * scale[axis]).astype(np.int64), nb - 1)
        counts = np.bincount(b, minlength=nb)
        bin_lo = np.full((nb, 3), _INF, dtype=F32)
        bin_hi = np.full((nb, 3), -_INF, dtype=F32)
        np.minimum.at(bin_lo, b, lo)
        np.maximum.at(bin_hi, b, hi)
        # Forward scan (left sides) and backward scan (right sides).
        left_area = half_area32(np.minimum.accumulate(bin_lo)[:-1],
                               np.maximum.accumulate(bin_hi)[:-1], area_scale)
        right_area = half_area32(np.minimum.accumulate(bin_lo[::-1])[::-1][1:],
                                np.maximum.accumulate(bin_hi[::-1])[::-1][1:], area_scale)
        n_left = np.cumsum(counts)[:-1]
        n_right = counts.sum() - n_left
        metric = left_area * n_left.astype(F32) + right_area * n_right.astype(F32)
        valid = (n_left > 0) & (n_right > 0)
        if not valid.any():
            continue
        axis_best = metric[valid].min()
        plane = int(np.flatnonzero(valid & (metric == axis_best))[0])  # lowest plane on ties
        if axis_best < best:
            best, best_axis, best_plane, best_bins = axis_best, axis, plane, b
    return best_axis, best_plane, best_bins, best


def build_on_host(triangles: np.ndarray, options: BuildOptions) -> BuildResult:
    """The device's output for a mesh of at most ``subtree_threshold`` triangles."""
    start = time.perf_counter()
    tri = np.ascontiguousarray(triangles, dtype=F32)
    n_tri = tri.shape[0]
    pos_lo, pos_hi = tri.min(axis=1), tri.max(axis=1)
    idx = np.arange(n_tri, dtype=np.int32)
    cen = F32(0.5) * pos_lo + F32(0.5) * pos_hi
    root_lo, root_hi = pos_lo.min(axis=0), pos_hi.max(axis=0)
    scale = F32(area_scale(root_lo.astype(np.float64), root_hi.astype(np.float64)))
    c_trav, c_isect = F32(options.c_trav), F32(options.c_isect)

    # Node records in the kernel's local numbering (root 0, children allocated in pairs).
    lo, hi = [root_lo], [root_hi]
    first, count, left = [0], [n_tri], [-1]
    stack = [(0, 0, cen.min(axis=0), cen.max(axis=0))]
    while stack and n_tri > 1:
        here, depth, c_lo, c_hi = stack.pop()
        begin, n = first[here], count[here]
        if n == 1:
            continue
        extent = c_hi - c_lo
        node_area = half_area32(lo[here], hi[here], scale)
        mode, goes_left = "leaf", None
        if depth >= SAH_DEPTH_LIMIT or not np.any(extent > 0):
            mode = "leaf" if n <= options.max_leaf_size else "median"
        else:
            nb = bins_for(n, options.bins, options.adaptive_bins)
            s = slice(begin, begin + n)
            axis, plane, bins, best = _best_plane(pos_lo[s], pos_hi[s], cen[s], c_lo,
                                                  bin_scales32(extent, nb), nb, scale)
            if axis < 0:
                mode = "leaf" if n <= options.max_leaf_size else "median"
            elif n <= options.max_leaf_size and (
                    c_isect * F32(n) * node_area <= c_trav * node_area + c_isect * best):
                mode = "leaf"
            else:
                mode, goes_left = "bins", bins <= plane
        if mode == "leaf":
            continue
        if mode == "median":
            goes_left = np.arange(n) < n // 2
        # Stable partition of the range, boxes travelling with the indices.
        order = np.concatenate([np.flatnonzero(goes_left), np.flatnonzero(~goes_left)]) + begin
        idx[begin:begin + n] = idx[order]
        pos_lo[begin:begin + n], pos_hi[begin:begin + n] = pos_lo[order], pos_hi[order]
        cen[begin:begin + n] = cen[order]
        n_left = int(goes_left.sum())
        child = len(lo)
        left[here], count[here] = child, 0
        children = []
        for c_begin, c_n in ((begin, n_left), (begin + n_left, n - n_left)):
            cs = slice(c_begin, c_begin + c_n)
            lo.append(pos_lo[cs].min(axis=0))
            hi.append(pos_hi[cs].max(axis=0))
            first.append(c_begin)
            count.append(c_n)
            left.append(-1)
            children.append((cen[cs].min(axis=0), cen[cs].max(axis=0)))
        stack.append((child + 1, depth + 1, *children[1]))
        stack.append((child, depth + 1, *children[0]))

    left_arr = np.array(left, dtype=np.int32)
    result = BuildResult(
        node_min=np.array(lo, dtype=F32).reshape(-1, 3),
        node_max=np.array(hi, dtype=F32).reshape(-1, 3),
        left=left_arr, right=np.where(left_arr >= 0, left_arr + 1, -1).astype(np.int32),
        first=np.array(first, dtype=np.int32), count=np.array(count, dtype=np.int32),
        prim_index=idx)
    result.stats = {
        "build_seconds": time.perf_counter() - start,
        "device": "host (float32 port of the subtree kernel)",
        "device_sums": _cost_sums(result, scale),
    }
    return result


def _cost_sums(result: BuildResult, scale: np.float32) -> dict[str, float]:
    """stats.cl node_sums + fold_sums: Kahan-compensated float32 sums, in node order."""
    area = half_area32(result.node_min, result.node_max, scale)
    root_area = float(area[0])
    if root_area == 0.0:
        area = np.ones_like(area)
    sums = [F32(0), F32(0)]
    carry = [F32(0), F32(0)]
    for i in range(result.node_count):
        which = 0 if result.left[i] >= 0 else 1
        value = area[i] if which == 0 else area[i] * F32(result.count[i])
        y = value - carry[which]
        t = sums[which] + y
        carry[which] = (t - sums[which]) - y
        sums[which] = t
    root_area = root_area or 1.0
    return {"interior_area_sum": float(sums[0]) / root_area,
            "leaf_area_count_sum": float(sums[1]) / root_area}
