"""Closest-hit ray queries over a BVH in the engine's node layout, in float64 numpy.

This module is both the backend of :meth:`clbvh.client.bvh.BVH.intersect` and the float64
*twin* of the OpenCL kernel ``kernels/raycast.cl``: it runs the same traversal (same box
test, same triangle test, same child order, same counters) so that the two can be compared
ray by ray. It needs numpy only (the client package never imports pyopencl or trimesh).

Node layout (see ``clbvh.service.result``): ``node_min``/``node_max`` (N, 3) boxes,
``left``/``right`` children (-1 for a leaf), ``first``/``count`` a leaf's slots in
``prim_index`` (``count == 0`` for interior nodes), ``prim_index`` triangle indices into
``triangles`` (T, 3, 3).

Robustness, in the order a ray meets the tests:

* **Ray setup.** Direction components with magnitude below the smallest normal float32
  (``FLT_MIN``) are flushed to exactly zero, as the kernel does, so both sides agree on
  which slabs a ray is parallel to. Rays with a non-finite origin or direction, or a zero
  direction, miss everything and visit no node.
* **Ray-box: conservative slab test** (pbrt-v4 ``Bounds3::IntersectP``, after Ize,
  "Robust BVH Ray Traversal", JCGT 2013). Each slab's far distance is scaled by
  ``1 + 2*gamma(3)``, which covers the three roundings of ``(bound - o) * (1/d)`` on both
  the near and the far side, so a box the exact ray touches is never culled. A direction
  component of exactly 0 would give ``0 * inf = NaN`` at a slab plane through the origin;
  that axis is decided by the exact test ``lo <= o <= hi`` instead.
* **Ray-triangle: watertight test** (Woop, Benthin, Wald, "Watertight Ray/Triangle
  Intersection", JCGT 2013). The ray is turned into +z by a permutation and a shear, the
  three 2D edge functions U, V, W are evaluated on vertices translated by the origin, and a
  point is inside when all three have the same sign (zero included). Two triangles sharing
  an edge evaluate that edge's function from the same two sheared vertices with opposite
  signs, so a ray through the edge is never lost between them.
* **Zero-area triangles never hit.** For a ray through the supporting line of a collinear
  (or point-like) triangle, U, V and W are rounding noise around 0 that may share a sign,
  and ``t = T / det`` with a noise ``det`` lands anywhere on the ray, far off the triangle.
  A triangle whose edge cross product is exactly zero has no area and cannot be hit, so a
  hit the sign test accepts is dropped when :func:`zero_area` holds for the triangle as
  given (before any translation or scaling). :func:`zero_area` is an exact predicate (see
  there), so the kernel, the float32 mode and the float64 paths agree on it whatever their
  arithmetic; it runs only on hits the sign test accepted, so rejected tests pay nothing.
  A triangle with a tiny but non-zero area (a vertex one ulp off the line) is a real
  triangle and keeps the usual float rounding of the test, noise included.
* **A power-of-two frame** (float32 mode and the kernel). The edge functions are products of
  two coordinates relative to the origin: float32 overflows them beyond ~2^64 (meshio
  accepts coordinates up to 2^100) and loses their sign below ~1e-19 (products under
  FLT_MIN). Triangles, node boxes, origins and ``t_max`` are therefore multiplied by
  ``s = frame_scale(root box)``, a power of two that brings the root box's largest extent
  into [0.5, 1); directions are left alone, so every distance is ``s * t`` in that frame and
  the result is divided by ``s`` in float64 (exact). Multiplying by a power of two is exact
  unless a value leaves the float32 range, and bringing the scene to unit size is precisely
  what keeps the products inside it; a mesh scaled by 2^k gives the same frame, hence the
  same hits, visits and tests, with ``t`` scaled by exactly 2^k. float64 needs no frame: the
  products of float32 coordinates (2^-298 .. 2^256) are far inside its range.

Traversal (identical in the kernel): the root box is tested first; at an interior node both
children's boxes are tested (``node_visits += 2``), the nearer hit child is visited next
and the farther one is pushed with its entry distance; a popped entry whose entry distance
already exceeds the closest hit is dropped without another test. At a leaf every triangle
is tested (``tri_tests += count``); a hit counts when ``0 < t < best_t`` (strict, so among
equal distances the first one tested wins).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["GAMMA3_F32", "GAMMA3_F64", "brute_force_closest_hit", "closest_hit",
           "frame_scale", "prepare_rays", "relative_vertices", "slab_test", "watertight",
           "zero_area"]

#: pbrt-v4's gamma(3) = 3u / (1 - 3u), u the unit roundoff of the arithmetic.
GAMMA3_F64 = 3.0 * 2.0**-53 / (1.0 - 3.0 * 2.0**-53)
GAMMA3_F32 = 3.0 * 2.0**-24 / (1.0 - 3.0 * 2.0**-24)

#: Direction components below this magnitude are treated as exactly 0 (float32 FLT_MIN).
_FLT_MIN = float(np.finfo(np.float32).tiny)

#: Bounds of the frame scale's exponent: 2^±126 are normal float32 values (the kernel
#: receives the scale as a float).
FRAME_SCALE_EXPONENT = 126


# --------------------------------------------------------------------------- the frame


def frame_scale(root_lo: np.ndarray, root_hi: np.ndarray) -> float:
    """The power of two the float32 query multiplies positions by: ``2^-e`` for the root
    box's largest extent ``m * 2^e`` (0.5 <= m < 1), so the scaled extent is in [0.5, 1).

    The rule of ``clbvh.service.twin.area_scale`` (the builder's area scale), clamped to
    ``2^±126`` on both sides (area_scale caps only the upside; extents beyond 2^126 are
    outside meshio's range anyway). 1 for an empty, flat-to-a-point or non-finite box.
    """
    lo = np.asarray(root_lo, dtype=np.float64)
    hi = np.asarray(root_hi, dtype=np.float64)
    extent = float(np.max(hi - lo)) if lo.size else 0.0
    if not extent > 0.0 or not math.isfinite(extent):
        return 1.0
    _, exponent = math.frexp(extent)
    return math.ldexp(1.0, max(-FRAME_SCALE_EXPONENT, min(-exponent, FRAME_SCALE_EXPONENT)))


# --------------------------------------------------------------------------- zero area

_U64 = 2.0**-53
_SPLITTER = 134217729.0  # 2^27 + 1, Dekker's split of a double into two 26-bit halves


def _two_sum(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Knuth's TwoSum: s = fl(a + b) and the exact error, a + b = s + e."""
    s = a + b
    bv = s - a
    av = s - bv
    return s, (a - av) + (b - bv)


def _two_product(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dekker's TwoProduct: p = fl(a * b) and the exact error (0 for float32 inputs, whose
    products are exact in double; exact for doubles too unless |a|, |b| > 2^996 or the
    product is near double's underflow)."""
    p = a * b
    c = _SPLITTER * a
    ah = c - (c - a)
    al = a - ah
    c = _SPLITTER * b
    bh = c - (c - b)
    bl = b - bh
    return p, ((ah * bh - p) + ah * bl + al * bh) + al * bl


def _sum_is_zero(terms: list[np.ndarray]) -> np.ndarray:
    """Whether the exact sum of the terms is 0, elementwise: Shewchuk's Grow-Expansion keeps
    the running sum as a non-overlapping expansion, which is 0 iff every component is
    (its largest non-zero component outweighs all the smaller ones together)."""
    h: list[np.ndarray] = []
    for q in terms:
        for j in range(len(h)):
            q, h[j] = _two_sum(q, h[j])
        h.append(q)
    return np.logical_and.reduce([x == 0 for x in h])


def _orientation_is_zero(tri: np.ndarray, i: int, j: int) -> np.ndarray:
    """Whether the triangles' projections onto the (i, j) plane have exactly zero signed
    area: a_i b_j - a_j b_i + b_i c_j - b_j c_i + c_i a_j - c_j a_i == 0 (the cross product
    component of the third axis, written without differences, which would round)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    pairs = ((a[:, i], b[:, j]), (b[:, i], c[:, j]), (c[:, i], a[:, j]),
             (-a[:, j], b[:, i]), (-b[:, j], c[:, i]), (-c[:, j], a[:, i]))
    products = [x * y for x, y in pairs]
    # A cheap filter: the double sum is within 8u sum|p| (+ underflow) of the exact one, so
    # a larger value is certainly non-zero; the rest goes through the exact expansion.
    approx = products[0] + products[1] + products[2] + products[3] + products[4] + products[5]
    magnitude = sum(np.abs(p) for p in products)
    zero = np.abs(approx) <= 16.0 * _U64 * magnitude + 2.0**-1060
    unsure = np.flatnonzero(zero)
    if unsure.size:
        terms = []
        for x, y in pairs:
            p, e = _two_product(x[unsure], y[unsure])
            terms += [p, e]
        zero[unsure] = _sum_is_zero(terms)
    return zero


def zero_area(triangles: np.ndarray) -> np.ndarray:
    """Whether each triangle (..., 3, 3) has exactly zero area: its edge cross product
    (b - a) x (c - a) is the zero vector (coincident or collinear vertices), decided exactly.

    The cross product's components are the signed areas of the three axis-plane projections;
    each is evaluated as a sum of six products of coordinates, made exact with TwoProduct
    and summed exactly (:func:`_sum_is_zero`). Exact for float32 coordinates (the kernel's
    ``zero_area`` computes the same predicate in double), so every implementation agrees.
    """
    tri = np.asarray(triangles, dtype=np.float64)
    shape = tri.shape[:-2]
    tri = tri.reshape(-1, 3, 3)
    flat = np.ones(tri.shape[0], dtype=bool)
    for i, j in ((1, 2), (2, 0), (0, 1)):  # x, y, z components of the cross product
        todo = np.flatnonzero(flat)
        if todo.size == 0:
            break
        flat[todo] = _orientation_is_zero(tri[todo], i, j)
    return flat.reshape(shape)


# --------------------------------------------------------------------------- ray setup


def prepare_rays(origins: np.ndarray, directions: np.ndarray,
                  dtype: type = np.float64, scale: float = 1.0) -> dict[str, np.ndarray]:
    """Per-ray constants of both tests: flushed direction, slab reciprocals, shear.

    ``scale`` (a power of two, see :func:`frame_scale`) multiplies the origins after their
    rounding to ``dtype``, in ``dtype`` as the kernel does; an origin that overflows there
    makes the ray invalid (it lies 2^24 scene sizes or more away: float32 cannot resolve the
    scene from it anyway).

    The watertight test's permutation: ``kz`` is the axis of the largest |d| (first one on
    ties, like ``np.argmax`` and the kernel), ``kx``, ``ky`` follow cyclically and are
    swapped when ``d[kz] < 0`` to keep the triangles' winding.
    """
    o = np.ascontiguousarray(origins, dtype=dtype).reshape(-1, 3)
    d = np.array(directions, dtype=dtype, copy=True).reshape(-1, 3)
    if o.shape != d.shape:
        raise ValueError(f"origins {o.shape} and directions {d.shape} differ")
    if scale != 1.0:
        with np.errstate(over="ignore"):
            o = o * o.dtype.type(scale)
    d[np.abs(d) < _FLT_MIN] = 0
    one = d.dtype.type(1)
    rays = np.arange(o.shape[0])
    valid = np.isfinite(o).all(axis=1) & np.isfinite(d).all(axis=1) & (d != 0).any(axis=1)

    kz = np.argmax(np.abs(d), axis=1)
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    flip = d[rays, kz] < 0
    kx, ky = np.where(flip, ky, kx), np.where(flip, kx, ky)
    with np.errstate(divide="ignore", invalid="ignore"):
        dz = d[rays, kz]
        sx = d[rays, kx] / dz
        sy = d[rays, ky] / dz
        sz = one / dz
        inv_d = one / d
    return {
        "o": o, "d": d, "valid": valid, "inv_d": inv_d, "zero": d == 0,
        "perm": np.stack([kx, ky, kz], axis=1), "sx": sx, "sy": sy, "sz": sz,
    }


# --------------------------------------------------------------------------- the two tests


def slab_test(o: np.ndarray, inv_d: np.ndarray, zero: np.ndarray, lo: np.ndarray,
               hi: np.ndarray, t_far: np.ndarray, gamma3: float = GAMMA3_F64
               ) -> tuple[np.ndarray, np.ndarray]:
    """Conservative ray-box test of K rays against K boxes: (hit, entry distance).

    All arguments are (K, 3) except ``t_far`` (K,), the end of the ray segment (the closest
    hit so far). The entry distance is clamped at 0 (origin inside the box: 0).
    """
    with np.errstate(invalid="ignore", over="ignore"):
        t0 = (lo - o) * inv_d
        t1 = (hi - o) * inv_d
    t_near_axis = np.minimum(t0, t1)
    t_far_axis = np.maximum(t0, t1) * o.dtype.type(1.0 + 2.0 * gamma3)
    # A zero direction component: the ray stays in the slab for all t or never enters it.
    inside = (lo <= o) & (o <= hi)
    t_near_axis = np.where(zero, np.where(inside, -np.inf, np.inf), t_near_axis)
    t_far_axis = np.where(zero, np.where(inside, np.inf, -np.inf), t_far_axis)
    t_near = np.maximum(t_near_axis.max(axis=1), o.dtype.type(0))
    t_far_box = np.minimum(t_far_axis.min(axis=1), t_far)
    return t_near <= t_far_box, t_near


def watertight(rel: np.ndarray, sx: np.ndarray, sy: np.ndarray, sz: np.ndarray,
                triangles: np.ndarray) -> np.ndarray:
    """Woop-Benthin-Wald watertight test; ``t`` of the plane hit, ``inf`` for a miss.

    ``rel`` is (..., 3, 3): the triangle's vertices minus the ray origin, coordinates already
    permuted into the ray's (kx, ky, kz) frame; ``sx``, ``sy``, ``sz`` broadcast against
    ``rel[..., 0, 0]``. ``triangles`` are the same triangles as given (not translated, not
    scaled; broadcastable to ``rel``): a hit on one of zero area (:func:`zero_area`) is a
    miss. No t-range check here: callers keep ``0 < t < t_far``.
    """
    ax, ay, az = rel[..., 0, 0], rel[..., 0, 1], rel[..., 0, 2]
    bx, by, bz = rel[..., 1, 0], rel[..., 1, 1], rel[..., 1, 2]
    cx, cy, cz = rel[..., 2, 0], rel[..., 2, 1], rel[..., 2, 2]
    # Step 1: shear the vertices so that the ray runs along +z through the 2D origin.
    ax = ax - sx * az
    ay = ay - sy * az
    bx = bx - sx * bz
    by = by - sy * bz
    cx = cx - sx * cz
    cy = cy - sy * cz
    # Step 2: the scaled barycentric coordinates are the 2D edge functions at the origin.
    u = cx * by - cy * bx
    v = ax * cy - ay * cx
    w = bx * ay - by * ax
    if u.dtype == np.float32:
        # The kernel's fallback: an edge function that rounds to 0 in float is recomputed
        # from the exact float*float products in double (its sign is then exact).
        redo = (u == 0) | (v == 0) | (w == 0)
        if redo.any():
            f = [np.asarray(x, dtype=np.float64)[redo] for x in (ax, ay, bx, by, cx, cy)]
            u, v, w = u.copy(), v.copy(), w.copy()
            u[redo] = (f[4] * f[3] - f[5] * f[2]).astype(np.float32)
            v[redo] = (f[0] * f[5] - f[1] * f[4]).astype(np.float32)
            w[redo] = (f[2] * f[1] - f[3] * f[0]).astype(np.float32)
    # Step 3: inside iff all three share a sign (zero counts as either: edges are closed).
    outside = ((u < 0) | (v < 0) | (w < 0)) & ((u > 0) | (v > 0) | (w > 0))
    det = u + v + w
    # Step 4: the hit distance, interpolating the scaled z of the vertices.
    t_scaled = u * (sz * az) + v * (sz * bz) + w * (sz * cz)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t = t_scaled / det
    t = np.where(outside | (det == 0) | ~np.isfinite(t), np.inf, t)
    # Step 5: zero-area triangles have no inside; noise U, V, W of one sign are not a hit.
    # Decided only for the (few) hits left, on the triangles as given.
    hit = np.isfinite(t)
    if hit.any():
        flat = zero_area(np.broadcast_to(triangles, rel.shape)[hit])
        if flat.any():
            t[hit] = np.where(flat, np.inf, t[hit])
    return t


def relative_vertices(triangles: np.ndarray, o: np.ndarray, perm: np.ndarray) -> np.ndarray:
    """``triangles - o`` with the coordinate axis permuted into each ray's frame.

    ``triangles`` (..., 3, 3) float64, ``o`` and ``perm`` broadcast as (..., 1, 3).
    """
    rel = triangles - o
    return np.take_along_axis(rel, np.broadcast_to(perm, rel.shape), axis=-1)


# --------------------------------------------------------------------------- brute force


def brute_force_closest_hit(triangles: np.ndarray, origins: np.ndarray,
                            directions: np.ndarray, t_max: float | np.ndarray = np.inf,
                            chunk_elements: int = 1 << 19) -> dict[str, np.ndarray]:
    """Every ray against every triangle, float64, with the same watertight test.

    The reference for the traversal: no BVH, no box test. Ties in ``t`` go to the lowest
    triangle index. Returns ``t`` (inf for a miss) and ``prim`` (-1 for a miss). Work is
    chunked over triangles so that a chunk holds about ``chunk_elements`` ray-triangle pairs.
    """
    tris = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    rays = prepare_rays(origins, directions)
    n_rays = rays["o"].shape[0]
    best_t = np.broadcast_to(np.asarray(t_max, dtype=np.float64), (n_rays,)).copy()
    best_prim = np.full(n_rays, -1, dtype=np.int32)
    live = np.flatnonzero(rays["valid"])
    if live.size == 0 or tris.shape[0] == 0:
        return {"t": np.full(n_rays, np.inf), "prim": best_prim}

    o = rays["o"][live][:, None, None, :]
    perm = rays["perm"][live][:, None, None, :]
    sx, sy, sz = (rays[k][live][:, None] for k in ("sx", "sy", "sz"))
    step = max(1, chunk_elements // live.size)
    for start in range(0, tris.shape[0], step):
        chunk = tris[None, start:start + step]
        t = watertight(relative_vertices(chunk, o, perm), sx, sy, sz, chunk)
        t = np.where(t > 0, t, np.inf)
        # argmin returns the first minimum: the lowest index wins ties within the chunk,
        # and the strict < below keeps the earlier chunk on ties across chunks.
        j = np.argmin(t, axis=1)
        t_j = t[np.arange(live.size), j]
        better = t_j < best_t[live]
        best_t[live[better]] = t_j[better]
        best_prim[live[better]] = (start + j[better]).astype(np.int32)
    return {"t": np.where(best_prim >= 0, best_t, np.inf), "prim": best_prim}


# --------------------------------------------------------------------------- traversal


def closest_hit(node_min: np.ndarray, node_max: np.ndarray, left: np.ndarray,
                right: np.ndarray, first: np.ndarray, count: np.ndarray,
                prim_index: np.ndarray, triangles: np.ndarray, origins: np.ndarray,
                directions: np.ndarray, t_max: float | np.ndarray = np.inf, *,
                dtype: type = np.float64) -> dict[str, np.ndarray]:
    """Closest hit of each ray, traversing the BVH for all rays at once (float64).

    The rays advance in lock step: every iteration moves each live ray by one node (an
    interior node's two child boxes, or a leaf's triangles), with an explicit stack per ray
    (a row of an (R, S) array). Returns ``t`` float64 (inf for a miss), ``prim`` int32
    (triangle index, -1 for a miss), ``node_visits`` (nodes whose box was tested) and
    ``tri_tests`` (triangle tests), both int64.

    ``dtype=np.float32`` runs every operation in float32 in the kernel's order (with its
    double fallback for zero edge functions), in the kernel's frame scaled by
    :func:`frame_scale` of the root box: the result is then the device's bit for bit, which
    separates precision effects from traversal bugs in tests.
    """
    dtype = np.dtype(dtype).type
    if dtype not in (np.float32, np.float64):
        raise ValueError("dtype must be float32 or float64")
    tree = _QueryTree(node_min, node_max, left, right, first, count, prim_index, triangles,
                      dtype)
    walk = _Traversal(tree, prepare_rays(origins, directions, dtype, tree.scale), t_max)
    live = walk.enter_root()
    while live.size:
        current = walk.node[live]
        leaf = tree.left[current] < 0
        walk.descend(live[~leaf], current[~leaf])
        walk.test_leaves(live[leaf], current[leaf])
        walk.pop(live[walk.node[live] < 0])
        live = live[walk.node[live] >= 0]
    return walk.result()


class _QueryTree:
    """The tree's arrays as the traversal reads them: indices as int64, boxes and triangles
    in the query's dtype and (float32 only) the kernel's frame."""

    def __init__(self, node_min: np.ndarray, node_max: np.ndarray, left: np.ndarray,
                 right: np.ndarray, first: np.ndarray, count: np.ndarray,
                 prim_index: np.ndarray, triangles: np.ndarray, dtype: type) -> None:
        self.dtype = dtype
        self.gamma3 = GAMMA3_F32 if dtype is np.float32 else GAMMA3_F64
        self.lo = np.asarray(node_min, dtype=dtype).reshape(-1, 3)
        self.hi = np.asarray(node_max, dtype=dtype).reshape(-1, 3)
        self.left = np.asarray(left, dtype=np.int64)
        self.right = np.asarray(right, dtype=np.int64)
        self.first = np.asarray(first, dtype=np.int64)
        self.count = np.asarray(count, dtype=np.int64)
        self.prim_index = np.asarray(prim_index, dtype=np.int64)
        #: As given: what :func:`zero_area` decides on.
        self.triangles = np.asarray(triangles, dtype=dtype).reshape(-1, 3, 3)
        # The kernel's frame (float32 only): positions times a power of two from the root
        # box, in float32 like the kernel; distances in the frame are scale * t.
        self.scale = (frame_scale(self.lo[0], self.hi[0])
                      if dtype is np.float32 and self.left.size else 1.0)
        self.frame_triangles = self.triangles
        if self.scale != 1.0:
            s32 = np.float32(self.scale)
            self.lo, self.hi = self.lo * s32, self.hi * s32
            self.frame_triangles = self.triangles * s32


class _Traversal:
    """Every ray's state in the lock-step walk: its next node, closest hit, counters and
    stack of far children. Each step method moves the rays it is given by one node."""

    #: Initial stack depth per ray; a tree of depth D never holds more than D entries, and
    #: the stacks grow if a deeper tree comes along.
    STACK = 64

    def __init__(self, tree: _QueryTree, rays: dict[str, np.ndarray],
                 t_max: float | np.ndarray) -> None:
        self.tree, self.rays = tree, rays
        n_rays = rays["o"].shape[0]
        dtype = tree.dtype
        self.best_t = np.broadcast_to(np.asarray(t_max, dtype=dtype), (n_rays,)).copy()
        if tree.scale != 1.0:
            with np.errstate(over="ignore"):
                self.best_t *= dtype(tree.scale)
        self.best_prim = np.full(n_rays, -1, dtype=np.int32)
        self.visits = np.zeros(n_rays, dtype=np.int64)
        self.tests = np.zeros(n_rays, dtype=np.int64)
        self.node = np.full(n_rays, -1, dtype=np.int64)
        self.stack_node = np.zeros((n_rays, self.STACK), dtype=np.int64)
        self.stack_t = np.zeros((n_rays, self.STACK), dtype=dtype)
        self.sp = np.zeros(n_rays, dtype=np.int64)

    def boxes(self, ray: np.ndarray, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Slab test of rays ``ray`` against nodes ``nodes``: (hit, entry distance)."""
        rays, tree = self.rays, self.tree
        return slab_test(rays["o"][ray], rays["inv_d"][ray], rays["zero"][ray],
                         tree.lo[nodes], tree.hi[nodes], self.best_t[ray], tree.gamma3)

    def enter_root(self) -> np.ndarray:
        """Step 1: the root box. A ray that misses it is finished with one visit; returns
        the rays that go on."""
        live = (np.flatnonzero(self.rays["valid"]) if self.tree.left.size
                else np.empty(0, dtype=np.int64))
        self.visits[live] = 1
        hit, _ = self.boxes(live, np.zeros(live.size, dtype=np.int64))
        live = live[hit]
        self.node[live] = 0
        return live

    def descend(self, ray: np.ndarray, at: np.ndarray) -> None:
        """Step 2: rays at interior nodes test both children, go on to the nearer hit one
        and push the farther one with its entry distance when both are hit."""
        if not ray.size:
            return
        c0, c1 = self.tree.left[at], self.tree.right[at]
        self.visits[ray] += 2
        hit0, t0 = self.boxes(ray, c0)
        hit1, t1 = self.boxes(ray, c1)
        first_is_near = t0 <= t1
        near = np.where(first_is_near, c0, c1)
        far = np.where(first_is_near, c1, c0)
        far_t = np.where(first_is_near, t1, t0)
        both = hit0 & hit1
        push = ray[both]
        if push.size and self.sp[push].max() >= self.stack_node.shape[1]:
            self._grow_stacks()
        self.stack_node[push, self.sp[push]] = far[both]
        self.stack_t[push, self.sp[push]] = far_t[both]
        self.sp[push] += 1
        self.node[ray] = np.where(both, near, np.where(hit0, c0, np.where(hit1, c1, -1)))

    def _grow_stacks(self) -> None:
        grow = self.stack_node.shape[1]
        self.stack_node = np.concatenate([self.stack_node, np.zeros_like(self.stack_node)],
                                         axis=1)
        self.stack_t = np.concatenate(
            [self.stack_t, np.zeros((self.stack_t.shape[0], grow), self.tree.dtype)], axis=1)

    def test_leaves(self, ray: np.ndarray, at: np.ndarray) -> None:
        """Step 3: rays at leaves test all the leaf's triangles; the nearest new hit in
        slot order wins. The rays then have no next node."""
        if not ray.size:
            return
        tree, rays = self.tree, self.rays
        n_tri = tree.count[at]
        self.tests[ray] += n_tri
        pair_ray = np.repeat(ray, n_tri)
        seg_start = np.cumsum(n_tri) - n_tri
        slot = np.repeat(tree.first[at] - seg_start, n_tri) + np.arange(pair_ray.size)
        prim = tree.prim_index[slot]
        nearest_in_leaves(rays, pair_ray, prim, tree.frame_triangles, tree.triangles, seg_start,
                          n_tri, self.best_t, self.best_prim)
        self.node[ray] = -1

    def pop(self, need: np.ndarray) -> None:
        """Step 4: rays without a next node pop until an entry nearer than their best hit
        (or an empty stack: the ray is done)."""
        while need.size:
            need = need[self.sp[need] > 0]
            self.sp[need] -= 1
            cand = self.stack_node[need, self.sp[need]]
            cand_t = self.stack_t[need, self.sp[need]]
            ok = cand_t <= self.best_t[need]
            self.node[need[ok]] = cand[ok]
            need = need[~ok]

    def result(self) -> dict[str, np.ndarray]:
        scale = self.tree.scale
        return {
            # Back from the frame: dividing by a power of two is exact in float64.
            "t": np.where(self.best_prim >= 0, self.best_t.astype(np.float64) / scale,
                          np.inf),
            "prim": self.best_prim,
            "node_visits": self.visits,
            "tri_tests": self.tests,
        }


def nearest_in_leaves(rays: np.ndarray, pair_ray: np.ndarray, prim: np.ndarray,
                      frame_triangles: np.ndarray, triangles: np.ndarray,
                      seg_start: np.ndarray, n_tri: np.ndarray, best_t: np.ndarray,
                      best_prim: np.ndarray) -> None:
    """Test every (ray, triangle) pair of the leaves entered at once, each ray's pairs one
    segment (``seg_start``, ``n_tri``), and keep each ray's nearest hit below its best so far
    in ``best_t``/``best_prim`` (the first of equal ones). ``frame_triangles`` are the
    triangles in the query's frame (``relative_vertices``), ``triangles`` as given."""
    rel = relative_vertices(frame_triangles[prim], rays["o"][pair_ray][:, None, :],
                            rays["perm"][pair_ray][:, None, :])
    t = watertight(rel, rays["sx"][pair_ray], rays["sy"][pair_ray], rays["sz"][pair_ray],
                   triangles[prim])
    t = np.where((t > 0) & (t < best_t[pair_ray]), t, np.inf)
    if not t.size:
        return
    seg_min = np.minimum.reduceat(t, seg_start)
    winner = np.flatnonzero(np.isfinite(t) & (t == np.repeat(seg_min, n_tri)))
    # The first winning pair of each ray: np.unique keeps first occurrences.
    winner_ray, first_at = np.unique(pair_ray[winner], return_index=True)
    best_t[winner_ray] = t[winner[first_at]]
    best_prim[winner_ray] = prim[winner[first_at]].astype(np.int32)
