"""Each build kernel run alone on small inputs prepared as device buffers, against numpy.

The references are the float64 twin's pieces (``twin.primitive_bounds``, ``bin_indices``,
``best_binned_split``, ``build_twin``) and, where the kernel's contract is bit-exact float32
(centroids, bin positions, areas), a float32 numpy port of the formula in ``kernels/*.h``
(FP_CONTRACT is off and divisions are correctly rounded, so numpy's IEEE float32 gives the
same bits). Each kernel's inputs are made by numpy, not by the previous kernel, so a
failure names one kernel; argument lists follow ``kernels/*.cl``.

Layouts (kernels/*.cl): boxes are float4 with w = 0; ``chunks`` rows are int4
(node, begin, end, fresh bin slot or -1) and ``chunk_runs`` int2 (first slot, end slot;
stride 2); ``run_bins`` holds, per bin slot, 3·BINS float16 records (lo, -hi of the boxes,
lo, -hi of the centroids; the count's int bits in lane 3) and ``runs`` each slot's count;
``level`` is int[8] {begin, end, n_chunks, n_small, next_end, n_nodes, n_fresh, ...}.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

import numpy as np
import pyopencl as cl
import pytest
from clbvh.service.engine.builder import CHUNK, kernels_for
from clbvh.service.engine.device import Device, default_device
from clbvh.service.engine.options import SAH_DEPTH_LIMIT, BuildOptions
from clbvh.service.engine.result import BuildResult
from clbvh.service.engine.stats import node_depths, tree_statistics
from clbvh.service.engine.twin import (
    area_scale,
    best_binned_split,
    bin_indices,
    bin_scale,
    bins_for,
    build_twin,
    half_area,
    primitive_bounds,
)
from conftest import random_soup, sphere_triangles
from invariants import check_tree

F32, I32 = np.float32, np.int32
MODE_LEAF, MODE_BIN, MODE_MEDIAN, MODE_SMALL, MODE_SPLIT_BIN = 0, 1, 2, 3, 4
#: kernels/bins.h: binned nodes of at most DIRECT_BIN_MAX primitives are binned from their
#: primitives (chunk_runs = DIRECT_RUNS).
DIRECT_BIN_MAX, DIRECT_RUNS = 256, -2
SENTINEL_INT = -777
SENTINEL_FLOAT = F32(-12345.0)


# -- kernel signatures --------------------------------------------------------------------

@cache
def kernel_params(name: str) -> tuple[str, ...]:
    """Parameter names of ``__kernel void name(...)`` in kernels/*.cl, in order."""
    for source in sorted(resources.files("clbvh.kernels").iterdir(), key=lambda p: p.name):
        if not source.name.endswith(".cl"):
            continue
        text = re.sub(r"/\*.*?\*/", " ", source.read_text(encoding="utf-8"), flags=re.S)
        text = re.sub(r"//[^\n]*", " ", text)
        match = re.search(rf"__kernel\s+void\s+{name}\s*\(([^)]*)\)", text)
        if match:
            return tuple(re.findall(r"\w+", p)[-1] for p in match.group(1).split(","))
    raise LookupError(f"no kernel {name} in kernels/*.cl")


# -- device helpers -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def device() -> Device:
    return default_device()


@dataclass
class Dev:
    """Upload/download helpers bound to one device, and kernel calls by parameter name."""

    device: Device

    def buf(self, array: np.ndarray) -> cl.Buffer:
        """A read-write device copy of ``array`` (16 bytes when empty)."""
        array = np.ascontiguousarray(array)
        mf = cl.mem_flags
        if array.nbytes == 0:
            return cl.Buffer(self.device.context, mf.READ_WRITE, 16)
        return cl.Buffer(self.device.context, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=array)

    def read(self, buffer: cl.Buffer, like: np.ndarray) -> np.ndarray:
        out = np.empty_like(np.ascontiguousarray(like))
        cl.enqueue_copy(self.device.queue, out, buffer, is_blocking=True)
        return out

    def call(self, bins: int, name: str, n: int, **args: Any) -> None:
        """Run kernel ``name`` (compiled for ``bins``) over n work-items, its arguments
        given by their names in kernels/*.cl (extra names are ignored: they serve other
        versions of a signature, e.g. ``order``; a missing one fails the test)."""
        params = kernel_params(name)
        missing = [p for p in params if p not in args]
        if missing:
            pytest.fail(f"kernel {name}({', '.join(params)}): this test does not prepare "
                        f"{missing}; update it to the new signature")
        kernel = getattr(kernels_for(self.device, bins), name)
        assert kernel.parameters == params, "the program's parameters are the source's"
        kernel(self.device.queue, n, **{p: args[p] for p in params})
        self.device.queue.finish()


@pytest.fixture(scope="module")
def dev(device: Device) -> Dev:
    return Dev(device)


def even_odd_buffers(dev: Dev, idx: Any, pos_lo: Any, pos_hi: Any, n_tri: int
                     ) -> dict[str, Any]:
    """build_subtrees' two position buffers: the data in the even one (node_odd = 0 for
    every node), scratch in the odd one."""
    return {"node_odd": dev.buf(np.zeros(4 * n_tri + 16, np.uint8)), "idx_even": idx,
            "lo_even": pos_lo, "hi_even": pos_hi,
            "idx_odd": dev.buf(np.zeros(n_tri, I32)),
            "lo_odd": dev.buf(np.zeros((n_tri, 4), F32)),
            "hi_odd": dev.buf(np.zeros((n_tri, 4), F32))}


def float4(xyz: np.ndarray) -> np.ndarray:
    out = np.zeros((xyz.shape[0], 4), dtype=F32)
    out[:, :3] = xyz
    return out


def ints(values: Any) -> np.ndarray:
    return np.ascontiguousarray(values, dtype=I32)


# -- float32 ports of the kernel formulas (common.h) --------------------------------------

def centroid32(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """box_centroid: 0.5f * lo + 0.5f * hi."""
    return F32(0.5) * lo.astype(F32) + F32(0.5) * hi.astype(F32)


def bin_scale32(extent: F32, nb: int) -> F32:
    """bin_scale: nb / extent, or 0 when there is no extent or the quotient overflows."""
    with np.errstate(divide="ignore", over="ignore"):
        k = F32(nb) / F32(extent)
    return k if F32(extent) > 0 and k < np.inf else F32(0)


def bin_of32(c: np.ndarray, c_lo: F32, extent: F32, bins: int) -> np.ndarray:
    """bin_of with bin_scale: (int)((c - c_lo) * k), clamped to nb - 1."""
    q = (c.astype(F32) - F32(c_lo)) * bin_scale32(extent, bins)
    return np.minimum(q.astype(np.int64), bins - 1)


def prim_boxes(tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float32 (T, 3) primitive boxes from the twin (min/max is exact)."""
    lo, hi = primitive_bounds(tri)
    return lo.astype(F32), hi.astype(F32)


def dyadic_soup(n: int, seed: int, flat_z: bool = False) -> np.ndarray:
    """Triangles with coordinates on a 1/64 grid in [0, 4): bin positions are exact in
    float32 and float64 alike (power-of-two bins), so the twin's bins are the device's."""
    rng = np.random.default_rng(seed)
    tri = rng.integers(0, 256, size=(n, 3, 3)).astype(np.float64) / 64.0
    if flat_z:
        tri[:, :, 2] = 1.5
    return tri.astype(F32)


def relative(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


# -- bounds.cl ----------------------------------------------------------------------------

@pytest.mark.parametrize("n_tri", [1, CHUNK, 2 * CHUNK + 77])
def test_primitive_bounds_and_root_bounds(dev: Dev, n_tri: int) -> None:
    """Boxes exact (twin.primitive_bounds), chunk partials and the root exact; positions
    follow ``order`` where the kernel takes one (a permutation here)."""
    tri = random_soup(n_tri, seed=n_tri) - F32(0.5)
    tri[n_tri // 2] = tri[n_tri // 2, :1]  # a zero-area triangle (three equal vertices)
    takes_order = "order" in kernel_params("primitive_bounds")
    order = (np.random.default_rng(n_tri).permutation(n_tri) if takes_order
             else np.arange(n_tri)).astype(I32)
    n_chunks = (n_tri + CHUNK - 1) // CHUNK
    prim_lo = dev.buf(np.full((n_tri, 4), SENTINEL_FLOAT, dtype=F32))
    prim_hi = dev.buf(np.full((n_tri, 4), SENTINEL_FLOAT, dtype=F32))
    part_host = np.zeros((4 * n_chunks, 4), dtype=F32)
    part = dev.buf(part_host)
    dev.call(16, "primitive_bounds", n_chunks, tri=dev.buf(tri), order=dev.buf(order),
             n_tri=I32(n_tri), prim_lo=prim_lo, prim_hi=prim_hi, part=part)

    lo, hi = primitive_bounds(tri[order])  # position order
    got_lo = dev.read(prim_lo, np.zeros((n_tri, 4), F32))
    got_hi = dev.read(prim_hi, np.zeros((n_tri, 4), F32))
    assert np.array_equal(got_lo[:, :3], lo.astype(F32))  # exact
    assert np.array_equal(got_hi[:, :3], hi.astype(F32))
    assert np.all(got_lo[:, 3] == 0) and np.all(got_hi[:, 3] == 0)
    cen = centroid32(lo, hi)
    parts = dev.read(part, part_host).reshape(n_chunks, 4, 4)
    for c in range(n_chunks):
        s = slice(c * CHUNK, min((c + 1) * CHUNK, n_tri))
        expected = [lo[s].min(0), hi[s].max(0), cen[s].min(0), cen[s].max(0)]
        for k in range(4):
            assert np.array_equal(parts[c, k, :3], F32(expected[k])), (c, k)

    nodes = 3
    node = {name: dev.buf(np.full((nodes, 4), SENTINEL_FLOAT, F32))
            for name in ("lo", "hi", "clo", "chi")}
    first, count, left = (dev.buf(np.full(nodes, SENTINEL_INT, I32)) for _ in range(3))
    dev.call(16, "root_bounds", 1, part=part, n_chunks=I32(n_chunks), n_tri=I32(n_tri),
             node_lo=node["lo"], node_hi=node["hi"], node_clo=node["clo"],
             node_chi=node["chi"], node_first=first, node_count=count, node_left=left)
    expected = {"lo": lo.min(0), "hi": hi.max(0), "clo": cen.min(0), "chi": cen.max(0)}
    for name, value in expected.items():
        got = dev.read(node[name], np.zeros((nodes, 4), F32))
        assert np.array_equal(got[0, :3], F32(value)), name
        assert np.all(got[1:] == SENTINEL_FLOAT), f"root_bounds wrote past node 0 ({name})"
    scalars = np.zeros(nodes, I32)
    assert dev.read(first, scalars).tolist() == [0, SENTINEL_INT, SENTINEL_INT]
    assert dev.read(count, scalars).tolist() == [n_tri, SENTINEL_INT, SENTINEL_INT]
    assert dev.read(left, scalars).tolist() == [-1, SENTINEL_INT, SENTINEL_INT]


def test_forest_roots(dev: Dev) -> None:
    """One root record per (first, count) range: exact boxes and centroid boxes."""
    try:
        kernel_params("forest_roots")
        kernels_for(dev.device, 16).forest_roots  # noqa: B018 - is it compiled?
    except (LookupError, AttributeError):
        pytest.skip("no forest_roots kernel in this version")
    lo, hi = prim_boxes(random_soup(500, seed=3))
    roots = ints([[0, 120], [120, 1], [121, 379]])
    n = len(roots) + 2
    names = ("node_lo", "node_hi", "node_clo", "node_chi")
    boxes = {name: dev.buf(np.full((n, 4), SENTINEL_FLOAT, F32)) for name in names}
    scal = {name: dev.buf(np.full(n, SENTINEL_INT, I32))
            for name in ("node_first", "node_count", "node_left")}
    dev.call(16, "forest_roots", len(roots), roots=dev.buf(roots), n_roots=I32(len(roots)),
             pos_lo=dev.buf(float4(lo)), pos_hi=dev.buf(float4(hi)), **boxes, **scal)
    cen = centroid32(lo, hi)
    got = {name: dev.read(buf, np.zeros((n, 4), F32)) for name, buf in boxes.items()}
    for r, (f, c) in enumerate(roots.tolist()):
        s = slice(f, f + c)
        want = (lo[s].min(0), hi[s].max(0), cen[s].min(0), cen[s].max(0))
        for name, value in zip(names, want, strict=True):
            assert np.array_equal(got[name][r, :3], value), (r, name)
    for name in names:
        assert np.all(got[name][len(roots):] == SENTINEL_FLOAT)
    assert dev.read(scal["node_first"], np.zeros(n, I32))[:3].tolist() == roots[:, 0].tolist()
    assert dev.read(scal["node_count"], np.zeros(n, I32))[:3].tolist() == roots[:, 1].tolist()
    assert dev.read(scal["node_left"], np.zeros(n, I32)).tolist() == [-1, -1, -1,
                                                                       SENTINEL_INT,
                                                                       SENTINEL_INT]


# -- binning.cl ---------------------------------------------------------------------------

def twin_bins(c: np.ndarray, c_lo: F32, c_hi: F32, nb: int) -> np.ndarray:
    k = bin_scale(float(c_hi) - float(c_lo), nb)
    return bin_indices(c.astype(np.float64), float(c_lo), k, nb)


def port_bins(c: np.ndarray, c_lo: F32, c_hi: F32, nb: int) -> np.ndarray:
    return bin_of32(c, c_lo, F32(F32(c_hi) - F32(c_lo)), nb)


def histogram(lo: np.ndarray, hi: np.ndarray, c_lo: np.ndarray, c_hi: np.ndarray, nb: int,
              bin_index: Any = port_bins) -> tuple[np.ndarray, ...]:
    """(3, nb) counts, (3, nb, 3) boxes (lo, hi) and (3, nb, 3) centroid boxes (lo, hi) of
    the primitives in each bin; on an axis of zero centroid extent (bin scale 0) every
    primitive lands in bin 0, as in accumulate_level_bins, which updates all axes without a
    branch (level_best_plane skips such axes)."""
    cen = centroid32(lo, hi)
    counts = np.zeros((3, nb), dtype=np.int64)
    boxes = [np.full((3, nb, 3), v, dtype=F32) for v in (np.inf, -np.inf, np.inf, -np.inf)]
    for axis in range(3):
        if c_hi[axis] > c_lo[axis]:
            b = bin_index(cen[:, axis], c_lo[axis], c_hi[axis], nb)
        else:
            b = np.zeros(cen.shape[0], dtype=np.int64)
        np.add.at(counts[axis], b, 1)
        np.minimum.at(boxes[0][axis], b, lo)
        np.maximum.at(boxes[1][axis], b, hi)
        np.minimum.at(boxes[2][axis], b, cen)
        np.maximum.at(boxes[3][axis], b, cen)
    return (counts, *boxes)


def run_slot(counts: np.ndarray, blo: np.ndarray, bhi: np.ndarray, clo: np.ndarray,
             chi: np.ndarray, bins: int) -> np.ndarray:
    """One bin slot in run_bins layout, (3·BINS, 16); records beyond nb stay zero."""
    nb = counts.shape[1]
    rec = np.zeros((3, bins, 16), dtype=F32)
    rec[:, :nb, 0:3], rec[:, :nb, 4:7] = blo, -bhi
    rec[:, :nb, 8:11], rec[:, :nb, 12:15] = clo, -chi
    rec[:, :nb, 3] = counts.astype(I32).view(F32)
    return rec.reshape(-1, 16)


def slot_parts(rec: np.ndarray) -> tuple[np.ndarray, ...]:
    """(counts, box lo, box hi, centroid lo, centroid hi) of (..., 16) records."""
    return (rec[..., 3].view(I32), rec[..., 0:3], -rec[..., 4:7], rec[..., 8:11],
            -rec[..., 12:15])


@pytest.mark.parametrize(("bins", "adaptive"), [(2, False), (16, False), (64, True),
                                                (256, True)])
def test_bin_chunks_matches_twin_histogram(dev: Dev, bins: int, adaptive: bool) -> None:
    """Two multi-chunk nodes and a chunk without a fresh slot (w = -1: binned by a
    partition, must be skipped). Node B is flat (zero centroid extent on z: that axis keeps
    everything in bin 0). Counts, boxes and centroid boxes match the float32 bin formula
    bit for bit, and twin.bin_indices up to boundary rounding; runs gets each slot's count.
    The maximal centroid lies on the upper bound and lands in the last bin. With adaptive
    bins and BINS = 256, these nodes get bins_for(n) < 256 bins."""
    a = dyadic_soup(CHUNK + 300, seed=1)
    b = dyadic_soup(2 * CHUNK + 10, seed=2, flat_z=True)
    lo_a, hi_a = prim_boxes(a)
    lo_b, hi_b = prim_boxes(b)
    lo, hi = np.concatenate([lo_a, lo_b]), np.concatenate([hi_a, hi_b])
    na, nb_ = a.shape[0], b.shape[0]
    cen = centroid32(lo, hi)
    node_clo = np.stack([cen[:na].min(0), cen[na:].min(0)])
    node_chi = np.stack([cen[:na].max(0), cen[na:].max(0)])
    assert node_chi[1, 2] == node_clo[1, 2]  # zero extent on z for node B
    node_count = ints([na, nb_])
    # chunks: node A in 2 chunks (slots 0, 1), node B in 3 chunks (slots 2, -1, 3):
    # the middle one has no slot and must be left alone.
    chunks = ints([[0, 0, CHUNK, 0], [0, CHUNK, na, 1],
                   [1, na, na + CHUNK, 2], [1, na + CHUNK, na + 2 * CHUNK, -1],
                   [1, na + 2 * CHUNK, na + nb_, 3]])
    n_slots = 4
    out_host = np.full(((n_slots + 1) * 3 * bins, 16), SENTINEL_FLOAT, dtype=F32)
    out = dev.buf(out_host)
    runs = dev.buf(np.full(n_slots + 1, SENTINEL_INT, I32))
    dev.call(bins, "bin_chunks", len(chunks), chunks=dev.buf(chunks),
             node_count=dev.buf(node_count), adaptive=I32(adaptive),
             node_clo=dev.buf(float4(node_clo)), node_chi=dev.buf(float4(node_chi)),
             pos_lo=dev.buf(float4(lo)), pos_hi=dev.buf(float4(hi)), run_bins=out, runs=runs,
             n_chunks=I32(len(chunks)))
    got = dev.read(out, out_host).reshape(n_slots + 1, 3, bins, 16)
    got_runs = dev.read(runs, np.zeros(n_slots + 1, I32))
    for node, begin, end, slot in chunks.tolist():
        if slot < 0:
            continue
        assert got_runs[slot] == end - begin
        nb = bins_for(int(node_count[node]), bins, adaptive)
        assert nb == bins or adaptive
        s = slice(begin, end)
        want = histogram(lo[s], hi[s], node_clo[node], node_chi[node], nb)
        # The twin's float64 bins may differ by rounding at bin boundaries only.
        twin = histogram(lo[s], hi[s], node_clo[node], node_chi[node], nb, twin_bins)
        assert np.abs(twin[0] - want[0]).sum() <= 2e-2 * want[0].sum()
        for got_part, want_part in zip(slot_parts(got[slot, :, :nb]), want, strict=True):
            assert np.array_equal(got_part, want_part), (node, slot)
        # The chunk holding the node's maximal centroid has it in the last bin.
        for axis in range(3 if node == 0 else 2):
            if np.any(cen[s, axis] == node_chi[node, axis]):
                assert want[0][axis, -1] > 0
    assert np.all(got[n_slots] == SENTINEL_FLOAT), "bin_chunks wrote to an unused slot"
    assert got_runs[n_slots] == SENTINEL_INT
    counts = slot_parts(got)[0]
    nb_b = bins_for(nb_, bins, adaptive)
    # node B, z (no extent): everything in bin 0
    assert counts[2, 2, 0] == CHUNK
    assert np.all(counts[2, 2, 1:nb_b] == 0)
    nb_a = bins_for(na, bins, adaptive)
    assert np.all(counts[0, :, :nb_a].sum(axis=1) == CHUNK)  # once per axis


def test_bin_position_port_agrees_with_twin_bins_except_at_boundaries() -> None:
    """On arbitrary floats, the float32 bin formula (the kernel's) and twin.bin_indices
    differ only for centroids within float32 rounding of a bin boundary; the centroid on
    the upper bound goes to the last bin in both."""
    rng = np.random.default_rng(5)
    c = rng.standard_normal(20000).astype(F32) * F32(3.7)
    c_lo, c_hi = c.min(), c.max()
    for nb in (2, 5, 16, 37, 64):
        ours, theirs = port_bins(c, c_lo, c_hi, nb), twin_bins(c, c_lo, c_hi, nb)
        assert ours[np.argmax(c)] == nb - 1 and theirs[np.argmax(c)] == nb - 1
        assert ours.min() == 0 and theirs.min() == 0
        differ = ours != theirs
        exact = (c[differ].astype(np.float64) - float(c_lo)) / (float(c_hi) - float(c_lo)) * nb
        assert np.all(np.abs(exact - np.round(exact)) < 1e-5 * nb), exact
        assert differ.mean() < 1e-3


# -- split.cl -----------------------------------------------------------------------------

@dataclass
class Level:
    """Nodes over contiguous position ranges, with their float32 records."""

    lo: np.ndarray  # (T, 3) primitive boxes in position order
    hi: np.ndarray
    first: np.ndarray
    count: np.ndarray
    node_lo: np.ndarray  # (K, 3)
    node_hi: np.ndarray
    node_clo: np.ndarray
    node_chi: np.ndarray

    @classmethod
    def of(cls, groups: list[np.ndarray]) -> Level:
        boxes = [prim_boxes(g) for g in groups]
        lo = np.concatenate([b[0] for b in boxes])
        hi = np.concatenate([b[1] for b in boxes])
        count = ints([g.shape[0] for g in groups])
        first = ints(np.concatenate([[0], np.cumsum(count)[:-1]]))
        cen = centroid32(lo, hi)
        ranges = [slice(f, f + n) for f, n in zip(first.tolist(), count.tolist(), strict=True)]
        return cls(lo, hi, first, count,
                   np.stack([lo[s].min(0) for s in ranges]),
                   np.stack([hi[s].max(0) for s in ranges]),
                   np.stack([cen[s].min(0) for s in ranges]),
                   np.stack([cen[s].max(0) for s in ranges]))

    def ids(self, k: int) -> slice:
        return slice(int(self.first[k]), int(self.first[k] + self.count[k]))

    def runs(self, nodes: list[int], binned: list[int], bins: int, adaptive: bool
             ) -> Runs:
        """Chunks of CHUNK positions for ``nodes`` (as plan_binned_level makes them), and
        for those among ``binned`` their runs: one slot per chunk, except the first chunk of
        a multi-chunk node, which holds three runs (a third, an empty one whose slot is left
        garbage, the rest) as a chunk grouped from a parent's runs does. Slots go by 2 (a
        parent chunk writes two), the odd ones unused; run_bins from the numpy histogram
        in each node's bin frame."""
        rows: list[list[int]] = []
        chunk_runs: list[list[int]] = []
        spans: list[tuple[int, int, int]] = []  # (node, begin, end) per run, slot = 2 * index
        begin, end = np.zeros(len(self.count), I32), np.zeros(len(self.count), I32)
        for k in range(len(self.count)):
            begin[k] = len(rows)
            if k in nodes:
                n, f = int(self.count[k]), int(self.first[k])
                for b in range(0, n, CHUNK):
                    lo, hi = f + b, f + min(b + CHUNK, n)
                    rows.append([k, lo, hi, -1])
                    if k not in binned:
                        chunk_runs.append([-1, 1])
                        continue
                    cuts = [lo, lo + (hi - lo) // 3, lo + (hi - lo) // 3, hi] \
                        if b == 0 and n > CHUNK else [lo, hi]
                    first_slot = 2 * len(spans)
                    spans += [(k, x, y) for x, y in itertools.pairwise(cuts)]
                    chunk_runs.append([first_slot, 2 * len(spans)])
            end[k] = len(rows)
        n_slots = 2 * len(spans) + 2
        runs = np.full(n_slots, 1 << 20, I32)  # odd slots: absurd counts, never read
        run_bins = np.full((n_slots * 3 * bins, 16), SENTINEL_FLOAT, F32)
        for j, (k, x, y) in enumerate(spans):
            runs[2 * j] = y - x
            if y > x:
                nb = bins_for(int(self.count[k]), bins, adaptive)
                hist = histogram(self.lo[x:y], self.hi[x:y], self.node_clo[k],
                                 self.node_chi[k], nb)
                run_bins[2 * j * 3 * bins:(2 * j + 1) * 3 * bins] = run_slot(*hist, bins)
        return Runs(ints(rows).reshape(-1, 4), ints(chunk_runs).reshape(-1, 2), runs, run_bins,
                    begin, end, len(spans))


@dataclass
class Runs:
    """A level's chunks with the runs and bins of its binned nodes (Level.runs)."""

    chunks: np.ndarray
    chunk_runs: np.ndarray
    runs: np.ndarray
    run_bins: np.ndarray
    c_begin: np.ndarray
    c_end: np.ndarray
    n_runs: int

    def buffers(self, dev: Dev) -> dict[str, Any]:
        return {"chunks": dev.buf(self.chunks), "chunk_runs": dev.buf(self.chunk_runs),
                "runs": dev.buf(self.runs), "run_bins": dev.buf(self.run_bins),
                "node_chunk_begin": dev.buf(self.c_begin), "node_chunk_end": dev.buf(self.c_end)}


def twin_decision(lev: Level, k: int, nb: int, scale: float, options: BuildOptions
                  ) -> tuple[int, tuple[float, int, int, np.ndarray] | None, float, float]:
    """The twin's split and leaf decision for node k: (mode, split, leaf cost, split cost)."""
    s = lev.ids(k)
    lo, hi = lev.lo[s].astype(np.float64), lev.hi[s].astype(np.float64)
    cen = 0.5 * lo + 0.5 * hi
    split = best_binned_split(lo, hi, cen, nb, scale)
    n = int(lev.count[k])
    area = float(half_area(lev.node_lo[k].astype(np.float64),
                           lev.node_hi[k].astype(np.float64), scale))
    if split is None:
        return (MODE_LEAF if n <= options.max_leaf_size else MODE_MEDIAN), None, 0.0, 0.0
    leaf_cost = options.c_isect * n * area
    split_cost = options.c_trav * area + options.c_isect * split[0]
    leaf = n <= options.max_leaf_size and leaf_cost <= split_cost
    return (MODE_LEAF if leaf else MODE_SPLIT_BIN), split, leaf_cost, split_cost


def partition_metric(lo: np.ndarray, hi: np.ndarray, goes_left: np.ndarray, scale: float
                     ) -> float:
    """float64 SA(L)·N(L) + SA(R)·N(R) of a partition."""
    total = 0.0
    for side in (goes_left, ~goes_left):
        if side.any():
            total += float(half_area(lo[side].min(0).astype(np.float64),
                                     hi[side].max(0).astype(np.float64), scale)) * side.sum()
    return total


def overlapping(n: int) -> np.ndarray:
    """n copies of one big triangle shifted by 1/1000 of its size: any split leaves both
    children nearly as big as the node, so a leaf is cheaper."""
    tri = np.repeat(np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 1]]], F32), n, axis=0)
    return (tri + (np.arange(n, dtype=F32) * F32(1e-3))[:, None, None]).astype(F32)


@pytest.mark.parametrize(("bins", "adaptive", "direct"), [
    (4, False, False), (16, False, False), (16, True, False), (64, True, False),
    (16, True, True), (64, False, True)])
def test_evaluate_splits_matches_twin(dev: Dev, bins: int, adaptive: bool,
                                      direct: bool) -> None:
    """A level of one-chunk nodes and a multi-chunk node whose first chunk holds three runs
    (one empty, with garbage bins), merged from run_bins prepared here from numpy
    histograms, against
    twin.best_binned_split with bins_for(n) bins: the same axis and plane, or (a float32
    near-tie) a plane whose float64 metric equals the twin's within 1e-6; the same leaf
    decision unless the leaf test is a near-tie. Leaf- and small-mode nodes in the range
    are left alone."""
    options = BuildOptions(bins=bins, adaptive_bins=adaptive, c_trav=0.5, c_isect=1.0,
                           max_leaf_size=8)
    rng = np.random.default_rng(bins)
    sphere = sphere_triangles(2)
    groups = [random_soup(n, seed=n, size=0.02) for n in (2, 3, 6, 8, 9, 40, 300)]
    groups += [sphere[rng.permutation(len(sphere))[:7]] * F32(0.01) + F32(0.5),  # clustered
               np.repeat(sphere[:1], 5, axis=0),  # a leaf-mode node
               random_soup(2 * CHUNK + 100, seed=3),  # multi-chunk
               random_soup(20, seed=4),  # a small-mode node
               overlapping(6), overlapping(8),  # splitting cannot pay: leaves
               overlapping(9)]  # the same, over max_leaf_size: must split
    lev = Level.of(groups)
    n_nodes = len(groups)
    modes = np.full(n_nodes, MODE_BIN, I32)
    modes[8], modes[10] = MODE_LEAF, MODE_SMALL
    binned = [k for k in range(n_nodes) if modes[k] == MODE_BIN]
    layout = lev.runs(binned, binned, bins, adaptive)
    assert layout.n_runs == len(layout.chunks) + 2  # the multi-chunk node's first has 3
    if direct:  # small nodes binned from their primitives; their runs' bins made garbage
        for k in binned:
            if lev.count[k] <= DIRECT_BIN_MAX:
                c = layout.c_begin[k]
                first_slot = layout.chunk_runs[c, 0]
                layout.run_bins[first_slot * 3 * bins:(first_slot + 1) * 3 * bins] = 7.0
                layout.chunk_runs[c] = DIRECT_RUNS
    scale = area_scale(lev.lo.min(0).astype(np.float64), lev.hi.max(0).astype(np.float64))
    level = ints([0, n_nodes, len(layout.chunks), 0, n_nodes, 0, 0, 0])
    mode_buf = dev.buf(modes)
    axis_buf = dev.buf(np.full(n_nodes, SENTINEL_INT, I32))
    plane_buf = dev.buf(np.full(n_nodes, SENTINEL_INT, I32))
    n_left_buf = dev.buf(np.full(n_nodes, SENTINEL_INT, I32))
    split_cen_host = np.full((4 * len(layout.chunks), 4), SENTINEL_FLOAT, F32)
    split_cen = dev.buf(split_cen_host)
    dev.call(bins, "evaluate_splits", n_nodes, level=dev.buf(level), area_scale=F32(scale),
             c_trav=F32(options.c_trav), c_isect=F32(options.c_isect),
             max_leaf=I32(options.max_leaf_size), adaptive=I32(adaptive), node_mode=mode_buf,
             node_axis=axis_buf, node_plane=plane_buf, node_count=dev.buf(lev.count),
             node_lo=dev.buf(float4(lev.node_lo)), node_hi=dev.buf(float4(lev.node_hi)),
             node_clo=dev.buf(float4(lev.node_clo)), node_chi=dev.buf(float4(lev.node_chi)),
             node_n_left=n_left_buf, split_cen=split_cen, pos_lo=dev.buf(float4(lev.lo)),
             pos_hi=dev.buf(float4(lev.hi)), **layout.buffers(dev))
    got_cen = dev.read(split_cen, split_cen_host).reshape(-1, 4, 4)[:, :, :3]
    got_mode = dev.read(mode_buf, modes)
    got_axis = dev.read(axis_buf, modes)
    got_plane = dev.read(plane_buf, modes)
    got_n_left = dev.read(n_left_buf, modes)
    assert got_mode[8] == MODE_LEAF and got_mode[10] == MODE_SMALL
    assert got_axis[8] == got_axis[10] == SENTINEL_INT, "a non-binned node was evaluated"
    decisions = set()
    for k in binned:
        nb = bins_for(int(lev.count[k]), bins, adaptive)
        mode, split, leaf_cost, split_cost = twin_decision(lev, k, nb, scale, options)
        if got_mode[k] != mode:  # only a float32 near-tie of the leaf test may flip it
            assert relative(leaf_cost, split_cost) < 1e-5, (k, got_mode[k], mode)
        decisions.add(mode)
        assert split is not None  # every binned node here has centroid extent
        metric, axis, plane, _ = split
        assert 0 <= got_axis[k] < 3 and 0 <= got_plane[k] < nb - 1, (k, nb)
        s = lev.ids(k)
        a = int(got_axis[k])
        cen = centroid32(lev.lo[s], lev.hi[s])[:, a]
        mine = port_bins(cen, lev.node_clo[k, a], lev.node_chi[k, a], nb) <= got_plane[k]
        # For a bin split: the left count of the chosen plane (the partition of a one-chunk
        # node uses it), and the children's centroid boxes at the node's first chunk.
        assert 0 < mine.sum() < len(mine)
        if got_mode[k] == MODE_SPLIT_BIN:
            assert got_n_left[k] == mine.sum(), k
            all_cen = centroid32(lev.lo[s], lev.hi[s])
            want = [all_cen[mine].min(0), all_cen[mine].max(0), all_cen[~mine].min(0),
                    all_cen[~mine].max(0)]
            assert np.array_equal(got_cen[layout.c_begin[k]], np.stack(want)), k
        if (got_axis[k], got_plane[k]) != (axis, plane):
            assert relative(partition_metric(lev.lo[s], lev.hi[s], mine, scale), metric) < 1e-6, \
                (k, (got_axis[k], got_plane[k]), (axis, plane))
    assert {MODE_LEAF, MODE_SPLIT_BIN} <= decisions, decisions  # both outcomes exercised
    # n == max_leaf_size may be a leaf, n == max_leaf_size + 1 may not.
    assert got_mode[12] == MODE_LEAF and got_mode[13] == MODE_SPLIT_BIN


# -- partition.cl -------------------------------------------------------------------------

BINS_PARTITION = 16


@dataclass
class PartitionCase:
    lev: Level
    modes: np.ndarray
    axis: np.ndarray
    plane: np.ndarray
    node_left: np.ndarray  # over level nodes + their children
    layout: Runs  # chunks, and the bin splits' runs
    idx: np.ndarray
    bins: int = BINS_PARTITION
    adaptive: bool = True

    @property
    def chunks(self) -> np.ndarray:
        return self.layout.chunks

    @property
    def c_begin(self) -> np.ndarray:
        return self.layout.c_begin

    @property
    def c_end(self) -> np.ndarray:
        return self.layout.c_end

    @property
    def n_level(self) -> int:
        return len(self.lev.count)

    @property
    def n_total(self) -> int:
        return len(self.node_left)

    def splits(self) -> list[int]:
        return [k for k in range(self.n_level) if self.node_left[k] >= 0]

    def goes_left(self, k: int) -> np.ndarray:
        """The partition rule of partition.cl goes_left, in numpy."""
        s = self.lev.ids(k)
        n = int(self.lev.count[k])
        if self.modes[k] == MODE_MEDIAN:
            return np.arange(n) < n // 2
        a = int(self.axis[k])
        cen = centroid32(self.lev.lo[s], self.lev.hi[s])[:, a]
        nb = bins_for(n, self.bins, self.adaptive)
        return port_bins(cen, self.lev.node_clo[k, a], self.lev.node_chi[k, a], nb) \
            <= self.plane[k]

    def padded(self, values: np.ndarray, fill: Any) -> np.ndarray:
        """Level-node values followed by ``fill`` for the children's rows."""
        pad = np.full((self.n_total - len(values), *values.shape[1:]), fill, values.dtype)
        return np.concatenate([values, pad])


@pytest.fixture(scope="module")
def partition_case() -> PartitionCase:
    """Level nodes: a leaf, a one-chunk bin split, a 3-chunk index split (n/2 crosses a
    chunk border), a leaf, a 3-chunk bin split on z (left counts from its runs' bins), a
    small node, and a bin split with bins_for(64) = 8 adaptive bins whose plane takes all
    but the last bin. Positions hold a shuffled idx, so indices and boxes moving together
    is visible."""
    groups = [random_soup(3, seed=0),
              random_soup(300, seed=1), random_soup(2 * CHUNK + 333, seed=2),
              random_soup(5, seed=3), random_soup(2 * CHUNK + 500, seed=4),
              random_soup(40, seed=5), random_soup(64, seed=6)]
    lev = Level.of(groups)
    modes = ints([MODE_LEAF, MODE_SPLIT_BIN, MODE_MEDIAN, MODE_LEAF, MODE_SPLIT_BIN,
                  MODE_SMALL, MODE_SPLIT_BIN])
    last = bins_for(64, BINS_PARTITION, True) - 2
    axis = ints([-1, 0, -1, -1, 2, -1, 1])
    plane = ints([-1, 3, -1, -1, 7, -1, last])
    split = [k for k in range(len(groups)) if modes[k] in (MODE_SPLIT_BIN, MODE_MEDIAN)]
    binned = [k for k in split if modes[k] == MODE_SPLIT_BIN]
    node_left = np.full(len(groups) + 2 * len(split), -1, I32)
    for j, k in enumerate(split):
        node_left[k] = len(groups) + 2 * j
    layout = lev.runs(split, binned, BINS_PARTITION, True)
    idx = np.random.default_rng(9).permutation(lev.lo.shape[0]).astype(I32)
    case = PartitionCase(lev, modes, axis, plane, node_left, layout, idx)
    for k in split:  # every split separates something
        mask = case.goes_left(k)
        assert 0 < mask.sum() < len(mask), k
    return case


def chunk_masks(case: PartitionCase) -> list[np.ndarray]:
    """goes_left of each chunk's positions."""
    first = case.lev.first
    return [case.goes_left(node)[begin - first[node]:end - first[node]]
            for node, begin, end, _ in case.chunks.tolist()]


def reference_boxes(case: PartitionCase) -> np.ndarray:
    """The 8 side boxes (xyz) of each chunk: lo, hi, centroid lo, centroid hi, left then
    right; an empty side is (+inf, -inf)."""
    lev = case.lev
    cen = centroid32(lev.lo, lev.hi)
    boxes = np.zeros((len(case.chunks), 8, 3), F32)
    for c, ((_, begin, end, _), mask) in enumerate(zip(case.chunks.tolist(),
                                                        chunk_masks(case), strict=True)):
        s = slice(begin, end)
        for side, m in enumerate((mask, ~mask)):
            for j, v in enumerate((lev.lo[s][m], lev.hi[s][m], cen[s][m], cen[s][m])):
                lower = j % 2 == 0
                if len(v) == 0:
                    boxes[c, 4 * side + j] = np.inf if lower else -np.inf
                else:
                    boxes[c, 4 * side + j] = v.min(0) if lower else v.max(0)
    return boxes


def reference_offsets(case: PartitionCase) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                     np.ndarray]:
    """After emit_offsets: chunk_left (per-node exclusive scans of the chunks' left
    counts), node_n_left, node_first and node_count (children filled, parents 0)."""
    lev = case.lev
    per_chunk = np.array([m.sum() for m in chunk_masks(case)], dtype=I32)
    scan = np.full(len(case.chunks), SENTINEL_INT, I32)
    n_left = np.full(case.n_total, SENTINEL_INT, I32)
    first = case.padded(lev.first, SENTINEL_INT)
    count = case.padded(lev.count, SENTINEL_INT)
    for k in case.splits():
        rows = np.arange(case.c_begin[k], case.c_end[k])
        scan[rows] = np.concatenate([[0], np.cumsum(per_chunk[rows])[:-1]])
        n_left[k] = per_chunk[rows].sum()
        child = case.node_left[k]
        first[child], count[child] = first[k], n_left[k]
        first[child + 1], count[child + 1] = first[k] + n_left[k], count[k] - n_left[k]
        count[k] = 0
    return scan, n_left, first, count


def stable_partition(case: PartitionCase) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """idx and boxes after the numpy stable partition of every splitting node's range."""
    lev = case.lev
    idx, lo, hi = case.idx.copy(), lev.lo.copy(), lev.hi.copy()
    for k in case.splits():
        s = lev.ids(k)
        mask = case.goes_left(k)
        order = np.concatenate([np.flatnonzero(mask), np.flatnonzero(~mask)])
        idx[s], lo[s], hi[s] = case.idx[s][order], lev.lo[s][order], lev.hi[s][order]
    return idx, lo, hi


def split_positions(case: PartitionCase) -> np.ndarray:
    split = np.zeros(case.lev.lo.shape[0], bool)
    for k in case.splits():
        split[case.lev.ids(k)] = True
    return split


def child_centroid_boxes(case: PartitionCase) -> tuple[np.ndarray, np.ndarray]:
    """node_clo/node_chi over level nodes and children: the children of bin splits get
    their centroid boxes (as emit_offsets writes them), those of index splits a sentinel
    (their boxes come later, from finish_children)."""
    lev = case.lev
    clo = case.padded(lev.node_clo, SENTINEL_FLOAT)
    chi = case.padded(lev.node_chi, SENTINEL_FLOAT)
    for k in case.splits():
        if case.modes[k] != MODE_SPLIT_BIN:
            continue
        s = lev.ids(k)
        cen = centroid32(lev.lo[s], lev.hi[s])
        mask, child = case.goes_left(k), case.node_left[k]
        for node, m in ((child, mask), (child + 1, ~mask)):
            clo[node], chi[node] = cen[m].min(0), cen[m].max(0)
    return clo, chi


def test_emit_offsets(dev: Dev, partition_case: PartitionCase) -> None:
    """Left counts from the index (median), from evaluate_splits' node_n_left (one-chunk
    bin split) and from the runs' bins (multi-chunk bin split, one chunk of three runs);
    their per-node exclusive scans; the child ranges; for bin splits the children's
    centroid boxes (from split_cen) and runs (the slots 2c, 2c + 1 of the node's chunks),
    for index splits no runs."""
    case, lev = partition_case, partition_case.lev
    want_scan, want_n_left, want_first, want_count = reference_offsets(case)
    want_clo, want_chi = child_centroid_boxes(case)
    n_left_in = np.full(case.n_total, SENTINEL_INT, I32)
    split_cen = np.full((len(case.chunks), 4, 4), SENTINEL_FLOAT, F32)
    for k in case.splits():  # evaluate_splits leaves each bin split's left count here
        if case.modes[k] == MODE_SPLIT_BIN:
            n_left_in[k] = want_n_left[k]
            child = case.node_left[k]
            split_cen[case.c_begin[k], :, :3] = [want_clo[child], want_chi[child],
                                                 want_clo[child + 1], want_chi[child + 1]]
    n_left = dev.buf(n_left_in)
    first = dev.buf(case.padded(lev.first, SENTINEL_INT))
    count = dev.buf(case.padded(lev.count, SENTINEL_INT))
    clo = dev.buf(case.padded(float4(lev.node_clo), SENTINEL_FLOAT))
    chi = dev.buf(case.padded(float4(lev.node_chi), SENTINEL_FLOAT))
    chunk_left = dev.buf(np.full(len(case.chunks), SENTINEL_INT, I32))
    buffers = case.layout.buffers(dev)
    buffers["node_chunk_begin"] = c_begin = dev.buf(case.padded(case.c_begin, SENTINEL_INT))
    buffers["node_chunk_end"] = c_end = dev.buf(case.padded(case.c_end, SENTINEL_INT))
    level = ints([0, case.n_level, len(case.chunks), 0, case.n_total, 0, 0, 0])
    dev.call(case.bins, "emit_offsets", case.n_level, level=dev.buf(level),
             node_mode=dev.buf(case.modes), node_axis=dev.buf(case.axis),
             node_plane=dev.buf(case.plane), node_left=dev.buf(case.node_left),
             split_cen=dev.buf(split_cen.reshape(-1, 4)), node_first=first, node_count=count,
             node_n_left=n_left, node_clo=clo, node_chi=chi, chunk_left=chunk_left, **buffers)
    assert np.array_equal(dev.read(chunk_left, want_scan), want_scan)
    assert np.array_equal(dev.read(n_left, want_n_left), want_n_left)
    assert np.array_equal(dev.read(first, want_first), want_first)
    assert np.array_equal(dev.read(count, want_count), want_count)
    assert want_n_left[2] == lev.count[2] // 2  # the index split
    got_clo = dev.read(clo, np.zeros((case.n_total, 4), F32))[:, :3]
    got_chi = dev.read(chi, np.zeros((case.n_total, 4), F32))[:, :3]
    got_begin, got_end = dev.read(c_begin, want_first), dev.read(c_end, want_first)
    for k in case.splits():
        child = case.node_left[k]
        if case.modes[k] == MODE_SPLIT_BIN:
            for side in (0, 1):
                node = child + side
                assert np.array_equal(got_clo[node], want_clo[node])
                assert np.array_equal(got_chi[node], want_chi[node])
                assert got_begin[node] == 2 * case.c_begin[k] + side
                assert got_end[node] == 2 * case.c_end[k] + side
        else:
            assert got_begin[child] == got_begin[child + 1] == -1
            assert np.all(got_clo[child:child + 2] == SENTINEL_FLOAT)


#: partition_scatter's plan rule for the children: depth 3 + 1, deferred at <= 100.
SCATTER_DEPTH, SCATTER_THRESHOLD, SCATTER_MAX_LEAF = 3, 100, 8


def test_partition_scatter(dev: Dev, partition_case: PartitionCase) -> None:
    """The stable partition into the tmp arrays (indices and boxes), each chunk's side
    boxes, and each chunk's runs: both sides' counts, and for the children the next level
    bins (bin splits' children above the threshold) the bins of the side, in the child's
    frame; nothing written outside splitting nodes, no bins for other children."""
    case, lev = partition_case, partition_case.lev
    n_chunks, n_tri, bins = len(case.chunks), lev.lo.shape[0], case.bins
    scan, n_left, first, count = reference_offsets(case)
    clo, chi = child_centroid_boxes(case)
    idx_tmp = dev.buf(np.full(n_tri, SENTINEL_INT, I32))
    tmp_lo = dev.buf(np.full((n_tri, 4), SENTINEL_FLOAT, F32))
    tmp_hi = dev.buf(np.full((n_tri, 4), SENTINEL_FLOAT, F32))
    boxes_host = np.full((8 * n_chunks, 4), SENTINEL_FLOAT, F32)
    boxes = dev.buf(boxes_host)
    runs_host = np.full(2 * n_chunks, SENTINEL_INT, I32)
    runs = dev.buf(runs_host)
    bins_host = np.full((2 * n_chunks * 3 * bins, 16), SENTINEL_FLOAT, F32)
    run_bins = dev.buf(bins_host)
    dev.call(bins, "partition_scatter", n_chunks, chunks=dev.buf(case.chunks),
             n_chunks=I32(n_chunks), adaptive=I32(case.adaptive), depth=I32(SCATTER_DEPTH),
             subtree_threshold=I32(SCATTER_THRESHOLD), max_leaf=I32(SCATTER_MAX_LEAF),
             node_mode=dev.buf(case.modes), node_axis=dev.buf(case.axis),
             node_plane=dev.buf(case.plane), node_first=dev.buf(first),
             node_left=dev.buf(case.node_left), node_count=dev.buf(count),
             node_n_left=dev.buf(n_left), node_clo=dev.buf(float4(clo)),
             node_chi=dev.buf(float4(chi)), idx=dev.buf(case.idx),
             pos_lo=dev.buf(float4(lev.lo)), pos_hi=dev.buf(float4(lev.hi)),
             chunk_left=dev.buf(scan), idx_tmp=idx_tmp, tmp_lo=tmp_lo, tmp_hi=tmp_hi,
             chunk_boxes=boxes, runs=runs, run_bins=run_bins)
    want_idx, want_lo, want_hi = stable_partition(case)
    got_idx = dev.read(idx_tmp, case.idx)
    got_lo = dev.read(tmp_lo, np.zeros((n_tri, 4), F32))
    got_hi = dev.read(tmp_hi, np.zeros((n_tri, 4), F32))
    split = split_positions(case)
    assert np.array_equal(got_idx[split], want_idx[split])
    assert np.array_equal(got_lo[split, :3], want_lo[split])
    assert np.array_equal(got_hi[split, :3], want_hi[split])
    assert np.all(got_idx[~split] == SENTINEL_INT), "scatter wrote outside splitting nodes"
    assert np.all(got_lo[~split] == SENTINEL_FLOAT)
    got_boxes = dev.read(boxes, boxes_host).reshape(n_chunks, 8, 4)[:, :, :3]
    assert np.array_equal(got_boxes, reference_boxes(case))
    got_runs = dev.read(runs, runs_host)
    got_bins = dev.read(run_bins, bins_host).reshape(2 * n_chunks, 3, bins, 16)
    binned_runs = 0
    for c, ((node, begin, end, _), mask) in enumerate(zip(case.chunks.tolist(),
                                                          chunk_masks(case), strict=True)):
        if case.node_left[node] < 0:
            assert got_runs[2 * c] == got_runs[2 * c + 1] == SENTINEL_INT
            continue
        for side, m in enumerate((mask, ~mask)):
            slot, child = 2 * c + side, case.node_left[node] + side
            n_child = int(count[child])
            # Run-binned: the next level bins the child from runs (larger ones than
            # DIRECT_BIN_MAX); only those runs are written.
            binned = (case.modes[node] == MODE_SPLIT_BIN and n_child > SCATTER_THRESHOLD
                      and n_child > DIRECT_BIN_MAX and np.any(chi[child] > clo[child]))
            if not binned:
                assert got_runs[slot] == SENTINEL_INT, (c, side)
                assert np.all(got_bins[slot] == SENTINEL_FLOAT), (c, side)
                continue
            assert got_runs[slot] == m.sum(), (c, side)
            if not m.any():
                assert np.all(got_bins[slot] == SENTINEL_FLOAT), (c, side)
                continue
            binned_runs += 1
            nb = bins_for(n_child, bins, case.adaptive)
            s = slice(begin, end)
            want = histogram(lev.lo[s][m], lev.hi[s][m], clo[child], chi[child], nb)
            for got_part, want_part in zip(slot_parts(got_bins[slot, :, :nb]), want,
                                           strict=True):
                assert np.array_equal(got_part, want_part), (c, side)
    assert binned_runs >= 4  # both children of node 4 over its chunks, and node 1's right


def test_finish_children(dev: Dev, partition_case: PartitionCase) -> None:
    """Child boxes and centroid boxes: the fold of the chunks' side boxes, which must be
    the exact unions of the children's primitives."""
    case, lev = partition_case, partition_case.lev
    chunk_boxes = np.zeros((len(case.chunks), 8, 4), F32)
    chunk_boxes[:, :, :3] = reference_boxes(case)
    names = ("node_lo", "node_hi", "node_clo", "node_chi")
    boxes = {name: dev.buf(case.padded(float4(getattr(lev, name)), SENTINEL_FLOAT))
             for name in names}
    level = ints([0, case.n_level, len(case.chunks), 0, case.n_total, 0, 0, 0])
    dev.call(case.bins, "finish_children", case.n_level, level=dev.buf(level),
             node_mode=dev.buf(case.modes), node_left=dev.buf(case.node_left),
             node_chunk_begin=dev.buf(case.c_begin), node_chunk_end=dev.buf(case.c_end),
             **boxes, chunk_boxes=dev.buf(chunk_boxes.reshape(-1, 4)))
    got = {name: dev.read(buf, np.zeros((case.n_total, 4), F32))[:, :3]
           for name, buf in boxes.items()}
    for name in names:  # level nodes keep their boxes
        assert np.array_equal(got[name][:case.n_level], getattr(lev, name)), name
    for k in case.splits():
        child = case.node_left[k]
        mask = case.goes_left(k)
        s = lev.ids(k)
        cen = centroid32(lev.lo[s], lev.hi[s])
        for node, m in ((child, mask), (child + 1, ~mask)):
            assert np.array_equal(got["node_lo"][node], lev.lo[s][m].min(0))
            assert np.array_equal(got["node_hi"][node], lev.hi[s][m].max(0))
            assert np.array_equal(got["node_clo"][node], cen[m].min(0))
            assert np.array_equal(got["node_chi"][node], cen[m].max(0))


def test_gather_index() -> None:
    """gather_index copies the odd buffer's indices home for leaves made at an odd level,
    and leaves interior nodes, even nodes and small nodes (build_subtrees brings those
    home itself) alone."""
    device = default_device()
    dev = Dev(device)
    n_tri = 40
    # Five level nodes: 0 interior (odd), 1 leaf even [0, 10), 2 leaf odd [10, 22),
    # 3 small odd [22, 40), 4 interior even.
    node_left = ints([3, -1, -1, -1, 5])
    node_mode = ints([MODE_SPLIT_BIN, MODE_LEAF, MODE_LEAF, MODE_SMALL, MODE_SPLIT_BIN])
    node_odd = np.array([1, 0, 1, 1, 0], np.uint8)
    node_first = ints([0, 0, 10, 22, 0])
    node_count = ints([0, 10, 12, 18, 0])
    odd_idx = np.arange(1000, 1000 + n_tri, dtype=I32)
    even = dev.buf(np.full(n_tri, SENTINEL_INT, I32))
    dev.call(16, "gather_index", 5, n_level_nodes=I32(5), with_small=I32(0),
             node_left=dev.buf(node_left),
             node_mode=dev.buf(node_mode),
             node_odd=dev.buf(node_odd), node_first=dev.buf(node_first),
             node_count=dev.buf(node_count), idx_odd=dev.buf(odd_idx), idx_even=even)
    got = dev.read(even, np.zeros(n_tri, I32))
    assert np.all(got[:10] == SENTINEL_INT)  # even leaf: already home
    assert np.array_equal(got[10:22], odd_idx[10:22])  # odd leaf
    assert np.all(got[22:] == SENTINEL_INT)  # small node: build_subtrees' business
    # A shared build's top levels hand small nodes out unbuilt: with_small brings them too.
    dev.call(16, "gather_index", 5, n_level_nodes=I32(5), with_small=I32(1),
             node_left=dev.buf(node_left), node_mode=dev.buf(node_mode),
             node_odd=dev.buf(node_odd), node_first=dev.buf(node_first),
             node_count=dev.buf(node_count), idx_odd=dev.buf(odd_idx), idx_even=even)
    got = dev.read(even, np.zeros(n_tri, I32))
    assert np.all(got[:10] == SENTINEL_INT) and np.array_equal(got[10:], odd_idx[10:])


# -- plan.cl ------------------------------------------------------------------------------

@pytest.mark.parametrize("depth", [3, SAH_DEPTH_LIMIT])
def test_plan_level_and_allocate_children(dev: Dev, depth: int) -> None:
    """plan_level's rules (one primitive: leaf; <= threshold: small; no centroid extent or
    too deep: leaf or index split by max_leaf; else bin), its chunk rows (no bin slots),
    the small list (appended after the 5 already there) and the level record;
    allocate_children numbers the children of splitting nodes in level order after the
    level's end."""
    threshold, max_leaf = 100, 4
    counts = ints([7, 1, 50, 3000, 6, 3, 150, 2 * CHUNK])  # nodes 2..9 form the level
    flat = [False, False, False, False, True, True, False, True]
    n_level, begin = len(counts), 2
    n_nodes = begin + 3 * n_level
    first = np.zeros(n_nodes, I32)
    count = np.zeros(n_nodes, I32)
    count[begin:begin + n_level] = counts
    first[begin:begin + n_level] = np.concatenate([[0], np.cumsum(counts)[:-1]])
    clo = np.zeros((n_nodes, 4), F32)
    chi = np.zeros((n_nodes, 4), F32)
    chi[begin:begin + n_level, 1] = np.where(flat, 0.0, 1.0)
    level = dev.buf(ints([0, begin, 0, 5, begin + n_level, 0, 0, 0]))
    mode = dev.buf(np.full(n_nodes, SENTINEL_INT, I32))
    c_begin, c_end = (dev.buf(np.zeros(n_nodes, I32)) for _ in range(2))
    chunks = dev.buf(np.zeros((64, 4), I32))
    small_nodes, small_depth = (dev.buf(np.full(16, SENTINEL_INT, I32)) for _ in range(2))
    node_odd = dev.buf(np.full(n_nodes, 7, np.uint8))
    dev.call(16, "plan_level", 1, level=level, depth=I32(depth), odd=I32(depth & 1),
             subtree_threshold=I32(threshold), max_leaf=I32(max_leaf),
             node_first=dev.buf(first), node_count=dev.buf(count), node_clo=dev.buf(clo),
             node_chi=dev.buf(chi), node_mode=mode, node_chunk_begin=c_begin,
             node_chunk_end=c_end, chunks=chunks, small_nodes=small_nodes,
             small_depth=small_depth, node_odd=node_odd)
    got_odd = dev.read(node_odd, np.zeros(n_nodes, np.uint8))
    assert np.all(got_odd[begin:begin + n_level] == (depth & 1))  # the level's buffer
    assert np.all(got_odd[:begin] == 7) and np.all(got_odd[begin + n_level:] == 7)
    want_mode, want_small = [], []
    for k, (n, is_flat) in enumerate(zip(counts.tolist(), flat, strict=True)):
        if n == 1:
            m = MODE_LEAF
        elif n <= threshold:
            m = MODE_SMALL
            want_small.append(begin + k)
        elif depth >= SAH_DEPTH_LIMIT or is_flat:
            m = MODE_LEAF if n <= max_leaf else MODE_MEDIAN
        else:
            m = MODE_BIN
        want_mode.append(m)
    want_chunks: list[list[int]] = []
    for k, m in enumerate(want_mode):
        if m in (MODE_BIN, MODE_MEDIAN):
            n, f = int(counts[k]), int(first[begin + k])
            for b in range(0, n, CHUNK):
                want_chunks.append([begin + k, f + b, f + min(b + CHUNK, n), -1])
    got_level = dev.read(level, np.zeros(8, I32))
    assert got_level[:4].tolist() == [begin, begin + n_level, len(want_chunks),
                                      5 + len(want_small)]
    got_mode = dev.read(mode, np.zeros(n_nodes, I32))
    assert got_mode[begin:begin + n_level].tolist() == want_mode
    assert np.all(got_mode[:begin] == SENTINEL_INT)
    assert dev.read(chunks, np.zeros((64, 4), I32))[:len(want_chunks)].tolist() == want_chunks
    got_small = dev.read(small_nodes, np.zeros(16, I32))
    assert got_small[5:5 + len(want_small)].tolist() == want_small
    assert np.all(dev.read(small_depth, np.zeros(16, I32))[5:5 + len(want_small)] == depth)
    got_begin, got_end = dev.read(c_begin, first), dev.read(c_end, first)
    rows = [sum(1 for r in want_chunks if r[0] == begin + k) for k in range(n_level)]
    assert (got_end - got_begin)[begin:begin + n_level].tolist() == rows
    assert got_begin[begin:begin + n_level].tolist() == np.concatenate(
        [[0], np.cumsum(rows)[:-1]]).tolist()

    # allocate_children after evaluate_splits: binned nodes became SPLIT_BIN, except
    # node begin + 6 made a LEAF here (no children).
    decided = got_mode.copy()
    decided[decided == MODE_BIN] = MODE_SPLIT_BIN
    decided[begin + 6] = MODE_LEAF
    node_left = dev.buf(np.full(n_nodes, SENTINEL_INT, I32))
    dev.call(16, "allocate_children", 1, level=level, node_mode=dev.buf(decided),
             node_left=node_left)
    got_left = dev.read(node_left, first)
    next_child = begin + n_level
    for k in range(begin, begin + n_level):
        if decided[k] in (MODE_SPLIT_BIN, MODE_MEDIAN):
            assert got_left[k] == next_child
            next_child += 2
        else:
            assert got_left[k] == -1
    assert next_child > begin + n_level + 2  # several splitting nodes
    assert dev.read(level, np.zeros(8, I32))[4] == next_child


@pytest.mark.parametrize("first_level", [0, 1])
def test_plan_binned_level_groups_runs(dev: Dev, first_level: int) -> None:
    """plan_binned_level: a binned node with runs gets chunks of consecutive runs up to
    CHUNK primitives (a run never split, empty runs carried along) named by chunk_runs; a
    binned node without runs (node_chunk_begin -1, or every node on the first level) gets
    CHUNK chunks with fresh slots from 2 * the previous level's run-binned chunk count
    (level[7]; level[6] counts them); an index split plain chunks; leaves and small nodes
    none; a binned node of at most DIRECT_BIN_MAX primitives one chunk marked DIRECT_RUNS,
    after all the others (level[7] counts the others)."""
    threshold, max_leaf, prev_chunks = 100, 4, 7
    run_counts = [600, 500, 0, 300, 1024, 10]
    counts = ints([sum(run_counts), 2 * CHUNK + 5, 1, 50, 3000, 200])
    flat = [False, False, False, False, True, False]
    n_level, begin = len(counts), 3
    n_nodes = begin + 3 * n_level
    first = np.zeros(n_nodes, I32)
    count = np.zeros(n_nodes, I32)
    count[begin:begin + n_level] = counts
    first[begin:begin + n_level] = np.concatenate([[0], np.cumsum(counts)[:-1]])
    clo, chi = np.zeros((n_nodes, 4), F32), np.zeros((n_nodes, 4), F32)
    chi[begin:begin + n_level, 0] = np.where(flat, 0.0, 1.0)
    run_first = 4  # node begin's runs: slots 4, 6, ..., 14 (a parent's left children)
    runs = np.full(32, 1 << 20, I32)
    runs[run_first:run_first + 2 * len(run_counts):2] = run_counts
    node_begin = np.full(n_nodes, -1, I32)
    node_end = np.full(n_nodes, SENTINEL_INT, I32)
    node_begin[begin], node_end[begin] = run_first, run_first + 2 * len(run_counts)
    c_begin, c_end = dev.buf(node_begin), dev.buf(node_end)
    level = dev.buf(ints([0, begin, SENTINEL_INT, 5, begin + n_level, 0, SENTINEL_INT,
                          prev_chunks]))
    chunks = dev.buf(np.full((64, 4), SENTINEL_INT, I32))
    chunk_runs = dev.buf(np.full((64, 2), SENTINEL_INT, I32))
    small_nodes, small_depth = (dev.buf(np.full(16, SENTINEL_INT, I32)) for _ in range(2))
    mode = dev.buf(np.full(n_nodes, SENTINEL_INT, I32))
    dev.call(16, "plan_binned_level", 1, level=level, depth=I32(2), odd=I32(0),
             subtree_threshold=I32(threshold), max_leaf=I32(max_leaf),
             first_level=I32(first_level), node_first=dev.buf(first),
             node_count=dev.buf(count), node_clo=dev.buf(clo), node_chi=dev.buf(chi),
             node_mode=mode, node_chunk_begin=c_begin, node_chunk_end=c_end, chunks=chunks,
             chunk_runs=chunk_runs, runs=dev.buf(runs), small_nodes=small_nodes,
             small_depth=small_depth, node_odd=dev.buf(np.zeros(n_nodes, np.uint8)))
    fresh = 2 * prev_chunks
    want_rows: list[list[int]] = []
    want_runs: list[list[int]] = []

    def plain(node: int, slotted: bool) -> None:
        nonlocal fresh
        n, f = int(count[node]), int(first[node])
        for b in range(0, n, CHUNK):
            slot = fresh if slotted else -1
            fresh += slotted
            want_rows.append([node, f + b, f + min(b + CHUNK, n), slot])
            want_runs.append([slot, slot + 2])

    if first_level:
        plain(begin, True)
    else:  # groups: [600] [500, 0, 300] [1024] [10]
        at = 0
        for size, (r0, r1) in zip((600, 800, 1024, 10), ((0, 1), (1, 4), (4, 5), (5, 6)),
                                  strict=True):
            want_rows.append([begin, at, at + size, -1])
            want_runs.append([run_first + 2 * r0, run_first + 2 * r1])
            at += size
    plain(begin + 1, True)
    plain(begin + 4, False)  # flat: an index split
    n_run_binned = len(want_rows)
    want_rows.append([begin + 5, int(first[begin + 5]), int(first[begin + 5]) + 200, -1])
    want_runs.append([DIRECT_RUNS, DIRECT_RUNS])  # binned from its primitives
    got_level = dev.read(level, np.zeros(8, I32))
    assert got_level[:4].tolist() == [begin, begin + n_level, len(want_rows), 6]
    assert got_level[6] == fresh - 2 * prev_chunks
    assert got_level[7] == n_run_binned
    got_mode = dev.read(mode, np.zeros(n_nodes, I32))[begin:begin + n_level]
    assert got_mode.tolist() == [MODE_BIN, MODE_BIN, MODE_LEAF, MODE_SMALL, MODE_MEDIAN,
                                 MODE_BIN]
    got_rows = dev.read(chunks, np.zeros((64, 4), I32))[:len(want_rows)]
    assert got_rows.tolist() == want_rows
    assert dev.read(chunk_runs, np.zeros((64, 2), I32))[:len(want_rows)].tolist() == want_runs
    assert max(r[2] - r[1] for r in want_rows) <= CHUNK
    got_begin, got_end = dev.read(c_begin, first), dev.read(c_end, first)
    rows = [sum(1 for r in want_rows if r[0] == begin + k) for k in range(n_level)]
    assert (got_end - got_begin)[begin:begin + n_level].tolist() == rows


# -- subtree.cl ---------------------------------------------------------------------------

@dataclass
class SubtreeRun:
    tree: BuildResult  # compacted by pack_nodes/pack_subtrees
    subtree_size: np.ndarray
    pos_lo: np.ndarray  # position-order boxes after the kernel's partitions
    pos_hi: np.ndarray


def run_subtrees(dev: Dev, groups: list[np.ndarray], options: BuildOptions,
                 depth: int = 1) -> SubtreeRun:
    """Run allot_subtrees, build_subtrees, place_subtrees, pack_nodes and pack_subtrees on
    prepared level nodes.

    One group: node 0 (the root, depth 0) is the only level node and the small node.
    Two groups: node 0 is a level-built interior root (left = 1) and its children 1 and 2
    (at ``depth``) are the small nodes."""
    bins = options.bins
    lev = Level.of(groups)
    n_tri = lev.lo.shape[0]
    if len(groups) == 1:
        small, depths = [0], [0]
        node_first, node_count = lev.first, lev.count
        node_lo, node_hi = lev.node_lo, lev.node_hi
        node_clo, node_chi = lev.node_clo, lev.node_chi
        node_left = ints([-1])
    else:
        assert len(groups) == 2
        small, depths = [1, 2], [depth, depth]
        node_first = ints([0, *lev.first.tolist()])
        node_count = ints([0, *lev.count.tolist()])
        node_lo = np.concatenate([lev.node_lo.min(0)[None], lev.node_lo])
        node_hi = np.concatenate([lev.node_hi.max(0)[None], lev.node_hi])
        node_clo = np.concatenate([lev.node_clo.min(0)[None], lev.node_clo])
        node_chi = np.concatenate([lev.node_chi.max(0)[None], lev.node_chi])
        node_left = ints([1, -1, -1])
    n_level_nodes = len(node_first)
    capacity = 2 * n_tri - 1
    pad = capacity - n_level_nodes

    def grown(values: np.ndarray) -> cl.Buffer:
        return dev.buf(np.concatenate([values, np.zeros((pad, *values.shape[1:]),
                                                        values.dtype)]))

    nodes = {"node_first": grown(node_first), "node_count": grown(node_count),
             "node_lo": grown(float4(node_lo)), "node_hi": grown(float4(node_hi))}
    centroid_boxes = {"node_clo": grown(float4(node_clo)), "node_chi": grown(float4(node_chi))}
    node_left_buf = grown(node_left)
    idx = dev.buf(np.arange(n_tri, dtype=I32))
    pos_lo, pos_hi = dev.buf(float4(lev.lo)), dev.buf(float4(lev.hi))
    n_small = I32(len(small))
    slot = dev.buf(np.zeros(len(small), I32))
    size = dev.buf(np.zeros(len(small), I32))
    offset = dev.buf(np.zeros(len(small), I32))
    scale = area_scale(lev.lo.min(0).astype(np.float64), lev.hi.max(0).astype(np.float64))
    small_buf = dev.buf(ints(small))
    depth_buf = dev.buf(ints(depths))
    dev.call(bins, "allot_subtrees", 1, small_nodes=small_buf, n_small=n_small,
             n_level_nodes=I32(n_level_nodes), node_count=nodes["node_count"],
             subtree_slot=slot)
    slots = dev.read(slot, np.zeros(len(small), I32))
    room = 2 * node_count[small] - 2
    assert slots.tolist() == (n_level_nodes + np.cumsum(room) - room).tolist()
    assert slots[-1] + room[-1] <= capacity  # the bound build_subtrees relies on
    # The subtree kernel writes into the node arrays themselves.
    into_nodes = {"t_lo": nodes["node_lo"], "t_hi": nodes["node_hi"],
                  "t_first": nodes["node_first"], "t_count": nodes["node_count"],
                  "t_left": node_left_buf}
    dev.call(bins, "build_subtrees", len(small), small_nodes=small_buf,
             small_depth=depth_buf, n_small=n_small, area_scale=F32(scale),
             c_trav=F32(options.c_trav), c_isect=F32(options.c_isect),
             max_leaf=I32(options.max_leaf_size), adaptive=I32(options.adaptive_bins),
             **nodes, **centroid_boxes, **even_odd_buffers(dev, idx, pos_lo, pos_hi, n_tri),
             **into_nodes, subtree_slot=slot, subtree_size=size)
    level = dev.buf(np.zeros(8, I32))
    dev.call(bins, "place_subtrees", 1, level=level, n_small=n_small,
             n_level_nodes=I32(n_level_nodes), subtree_size=size, subtree_offset=offset)
    sizes = dev.read(size, np.zeros(len(small), I32))
    assert (sizes <= room).all()
    n_nodes = int(dev.read(level, np.zeros(8, I32))[5])
    assert n_nodes == n_level_nodes + sizes.sum()
    offsets = dev.read(offset, sizes)
    assert offsets.tolist() == (n_level_nodes + np.concatenate([[0], np.cumsum(sizes)[:-1]])
                                ).tolist()
    # download.cl compacts them into the returned arrays (sentinels: every slot written).
    out = {name: dev.buf(np.full(shape, SENTINEL_INT, I32)) for name, shape in
           (("out_left", n_nodes), ("out_right", n_nodes), ("out_first", n_nodes),
            ("out_count", n_nodes), ("out_depth", n_nodes))}
    out |= {name: dev.buf(np.full((n_nodes, 3), SENTINEL_FLOAT, F32))
            for name in ("out_min", "out_max")}
    node_args = {**{k: nodes[k] for k in ("node_lo", "node_hi", "node_first", "node_count")},
                 "node_left": node_left_buf}
    dev.call(bins, "pack_nodes", 1, n_nodes=I32(n_level_nodes), **node_args,
             **{k: v for k, v in out.items() if k != "out_depth"})
    dev.call(bins, "pack_subtrees", len(small), small_nodes=small_buf, small_depth=depth_buf,
             n_small=n_small, with_depth=I32(1), subtree_slot=slot, subtree_size=size,
             subtree_offset=offset, **node_args, **out)

    def got(name: str, like: np.ndarray) -> np.ndarray:
        return dev.read(out[name], like)

    left = got("out_left", np.zeros(n_nodes, I32))
    tree = BuildResult(node_min=got("out_min", np.zeros((n_nodes, 3), F32)),
                       node_max=got("out_max", np.zeros((n_nodes, 3), F32)), left=left,
                       right=got("out_right", np.zeros(n_nodes, I32)),
                       first=got("out_first", np.zeros(n_nodes, I32)),
                       count=got("out_count", np.zeros(n_nodes, I32)),
                       prim_index=dev.read(idx, np.zeros(n_tri, I32)))
    assert np.array_equal(tree.right, np.where(left >= 0, left + 1, -1))
    assert not (tree.node_min == SENTINEL_FLOAT).any()
    assert (tree.first >= 0).all() and (tree.count >= 0).all()
    # The descendants' depths (the host gives the level nodes theirs) against the tree
    # walk, shifted by the depth the small nodes were said to have.
    walked = node_depths(left)
    shift = depths[0] - int(walked[small[0]])
    depth = got("out_depth", np.zeros(n_nodes, I32))
    np.testing.assert_array_equal(depth[n_level_nodes:], walked[n_level_nodes:] + shift)
    return SubtreeRun(tree, sizes, dev.read(pos_lo, np.zeros((n_tri, 4), F32))[:, :3],
                      dev.read(pos_hi, np.zeros((n_tri, 4), F32))[:, :3])


def canonical(tree: BuildResult) -> list[tuple[object, ...]]:
    """Nodes as sorted (first, size, is_leaf, box bytes): the tree without its numbering."""
    size = np.where(tree.left < 0, tree.count, 0).astype(np.int64)
    depth = node_depths(tree.left)
    interior = np.flatnonzero(tree.left >= 0)
    for level in range(int(depth.max()) - 1, -1, -1):
        nodes = interior[depth[interior] == level]
        size[nodes] = size[tree.left[nodes]] + size[tree.left[nodes] + 1]
    return sorted((int(tree.first[i]), int(size[i]), bool(tree.left[i] < 0),
                   tree.node_min[i].tobytes(), tree.node_max[i].tobytes())
                  for i in range(tree.left.shape[0]))


def exact_lattice(n: int = 5) -> np.ndarray:
    """Small triangles on an integer lattice: exact in float32 (see test_engine.lattice)."""
    g = np.arange(n, dtype=F32)
    x, y, z = (a.ravel() for a in np.meshgrid(g, g, g, indexing="ij"))
    base = np.stack([x, y, z], axis=-1) * 4.0
    return (base[:, None, :] + np.array([[0, 0, 0], [2, 0, 0], [0, 1, 1]], F32)).astype(F32)


def assert_boxes_follow(run: SubtreeRun, tri: np.ndarray) -> None:
    """The indices came home to buffer 0 as a permutation, leaf by leaf. (The boxes travel
    between the two buffers with the indices while the subtree is built; afterwards they
    are scratch, so buffer 0's boxes are no longer checked.)"""
    index = run.tree.prim_index
    assert np.array_equal(np.sort(index), np.arange(tri.shape[0]))
    leaves = np.flatnonzero(run.tree.left < 0)
    for leaf in leaves:
        ids = index[run.tree.first[leaf]:run.tree.first[leaf] + run.tree.count[leaf]]
        verts = tri[ids].reshape(-1, 3)
        assert np.all(verts >= run.tree.node_min[leaf]) and np.all(verts <= run.tree.node_max[leaf])


@pytest.mark.parametrize("bins", [4, 16])
def test_build_subtrees_matches_twin_on_exact_input(dev: Dev, bins: int) -> None:
    """The whole mesh as one small node (depth 0), fixed bins: on exact input the subtree
    kernel's tree is the twin's node for node (numbered depth first, not breadth first)."""
    tri = exact_lattice()
    options = BuildOptions(bins=bins, adaptive_bins=False)
    run = run_subtrees(dev, [tri], options)
    check_tree(run.tree, tri, options)
    assert_boxes_follow(run, tri)
    twin = build_twin(tri, options)
    assert np.array_equal(run.tree.prim_index, twin.prim_index)
    assert canonical(run.tree) == canonical(twin)
    assert run.subtree_size.tolist() == [twin.left.shape[0] - 1]


@pytest.mark.parametrize("adaptive", [False, True])
def test_build_subtrees_cost_matches_twin(dev: Dev, adaptive: bool) -> None:
    tri = random_soup(200, seed=12)
    options = BuildOptions(bins=16, max_leaf_size=4, adaptive_bins=adaptive)
    run = run_subtrees(dev, [tri], options)
    check_tree(run.tree, tri, options)
    assert_boxes_follow(run, tri)
    cost = tree_statistics(run.tree, options)["sah_cost"]
    twin = build_twin(tri, options).stats["sah_cost"]
    assert relative(cost, twin) < 1e-4, (cost, twin)


def test_place_and_pack_two_subtrees(dev: Dev) -> None:
    """Two small children of a level-built root: both subtrees are appended after the 3
    level nodes in small-list order; the assembled tree passes check_tree and each subtree
    equals the twin's tree of its own triangles."""
    a, b = exact_lattice(4), exact_lattice(3) + F32(64.0)
    options = BuildOptions(bins=16, adaptive_bins=False)
    run = run_subtrees(dev, [a, b], options)
    tri = np.concatenate([a, b])
    check_tree(run.tree, tri, options)
    assert_boxes_follow(run, tri)
    twins = [build_twin(a, options), build_twin(b, options)]
    assert run.subtree_size.tolist() == [t.left.shape[0] - 1 for t in twins]
    assert run.tree.left[1] == 3
    assert run.tree.left[2] == 3 + run.subtree_size[0]
    assert np.array_equal(run.tree.prim_index[:len(a)], twins[0].prim_index)
    assert np.array_equal(run.tree.prim_index[len(a):], twins[1].prim_index + len(a))


def test_build_subtrees_splits_by_index_past_the_depth_limit(dev: Dev) -> None:
    """Small nodes at depth >= SAH_DEPTH_LIMIT: only index splits (first n//2 left), so the
    leaves are the recursive halves of the input order, whatever the geometry."""
    a, b = random_soup(37, seed=1), random_soup(20, seed=2)
    options = BuildOptions(max_leaf_size=3)
    run = run_subtrees(dev, [a, b], options, depth=SAH_DEPTH_LIMIT)
    tri = np.concatenate([a, b])
    check_tree(run.tree, tri, options)
    assert np.array_equal(run.tree.prim_index, np.arange(len(tri)))

    def halves(first: int, n: int) -> Iterator[tuple[int, int]]:
        if n <= options.max_leaf_size:
            yield first, n
        else:
            yield from halves(first, n // 2)
            yield from halves(first + n // 2, n - n // 2)

    leaves = run.tree.left < 0
    got = sorted(zip(run.tree.first[leaves].tolist(), run.tree.count[leaves].tolist(),
                     strict=True))
    assert got == sorted([*halves(0, len(a)), *halves(len(a), len(b))])


# -- stats.cl -----------------------------------------------------------------------------

@pytest.mark.parametrize(("unit_areas", "lopsided"), [(False, False), (False, True),
                                                      (True, False)])
def test_node_sums_and_fold_sums(dev: Dev, unit_areas: bool, lopsided: bool) -> None:
    """Per-chunk Kahan sums and their fold vs float64 sums (1e-6 relative). Lopsided: each
    chunk starts with a box 10^4 times the others' size (area 10^8), so a plain float32
    sum would drop the rest (about 1e-5 of the total). With unit_areas (a zero-area root)
    every area counts 1, so the sums are exact counts."""
    n_nodes = 3 * CHUNK + 17
    rng = np.random.default_rng(8)
    lo = rng.random((n_nodes, 3)).astype(F32) * F32(100.0)
    hi = lo + (rng.random((n_nodes, 3)) ** 3).astype(F32) * F32(50.0)
    hi[5] = lo[5]  # a point box
    if lopsided:
        hi = lo + F32(1e-2) * (F32(1) + rng.random((n_nodes, 3)).astype(F32))
        hi[::CHUNK] = lo[::CHUNK] + F32(100.0)
    left = np.where(rng.random(n_nodes) < 0.5, 7, -1).astype(I32)
    count = np.where(left < 0, rng.integers(1, 9, n_nodes), 0).astype(I32)
    scale = area_scale(lo.min(0).astype(np.float64), hi.max(0).astype(np.float64))
    n_partials = (n_nodes + CHUNK - 1) // CHUNK
    partial_host = np.zeros((n_partials, 2), F32)
    partial = dev.buf(partial_host)
    dev.call(16, "node_sums", n_partials, n_nodes=I32(n_nodes), area_scale=F32(scale),
             unit_areas=I32(unit_areas), node_min=dev.buf(lo), node_max=dev.buf(hi),
             node_left=dev.buf(left), node_count=dev.buf(count),
             partial=partial)
    area = (np.ones(n_nodes) if unit_areas
            else half_area(lo.astype(np.float64), hi.astype(np.float64), scale))
    got = dev.read(partial, partial_host)
    for c in range(n_partials):
        s = slice(c * CHUNK, (c + 1) * CHUNK)
        interior = float(area[s][left[s] >= 0].sum())
        leaf = float((area[s] * count[s])[left[s] < 0].sum())
        assert relative(float(got[c, 0]), interior) < 1e-6, c
        assert relative(float(got[c, 1]), leaf) < 1e-6, c
        if unit_areas:
            assert (got[c, 0], got[c, 1]) == (interior, leaf)
    dev.call(16, "fold_sums", 1, n_partials=I32(n_partials), partial=partial)
    folded = dev.read(partial, partial_host)[0]
    assert relative(float(folded[0]), float(area[left >= 0].sum())) < 1e-6
    assert relative(float(folded[1]), float((area * count)[left < 0].sum())) < 1e-6
