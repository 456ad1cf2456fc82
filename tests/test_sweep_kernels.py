"""Each exact-sweep kernel (kernels/sweep.cl) run alone on inputs prepared in numpy.

One level of four nodes over contiguous position ranges, after a parent (node 0) that lies
outside the level:

    node 1  2500 primitives, 3 chunks (CHUNK = 1024)          MODE_BIN
    node 2  CHUNK + 1 primitives, flat in z: its last chunk holds one position, the node's
            last, which has no plane after it (k = -1)         MODE_BIN
    node 3  200 primitives                                     MODE_SMALL (left alone)
    node 4  5 copies of one triangle: a leaf by the SAH        MODE_BIN

Coordinates lie on a 1/64 grid, so centroids are exact in float32 and float64 and many tie
(the lists' tie rule, by triangle index, matters). The lists hold positions (the boxes are
indexed by position), each node's segment sorted by (centroid, position), as
``service.sweep.sorted_lists`` makes them. Every kernel gets its inputs from numpy
references, not from the previous kernel, so a failure names one kernel. The references
are float32 ports of the kernels' formulas (FP_CONTRACT off: numpy float32 gives the same
bits) and, for the metric's value, ``twin.best_sweep_split`` in float64.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pytest
from clbvh.service.engine.builder import CHUNK
from clbvh.service.engine.device import default_device
from clbvh.service.engine.options import BuildOptions
from clbvh.service.engine.sweep import sorted_lists
from clbvh.service.engine.twin import area_scale, best_sweep_split, median_split
from test_kernels import (
    MODE_BIN,
    MODE_LEAF,
    MODE_MEDIAN,
    MODE_SMALL,
    MODE_SPLIT_BIN,
    SENTINEL_FLOAT,
    SENTINEL_INT,
    Dev,
    float4,
    ints,
    relative,
)

F32, I32 = np.float32, np.int32
BINS = 16  # the sweep kernels do not use BINS; one compiled program for the whole file
SENTINEL_SIDE = 7
LEVEL = (1, 5)
N_NODES = 11  # node 0, the level's 4 nodes, and 3 pairs of children
OPTIONS = BuildOptions()


def grid_soup(n: int, seed: int, flat_z: bool = False, spread: int = 4) -> np.ndarray:
    """Small triangles with vertices on a 1/64 grid (exact in float32)."""
    rng = np.random.default_rng(seed)
    centers = rng.integers(0, 256, size=(n, 1, 3))
    tri = (centers + rng.integers(-spread, spread + 1, size=(n, 3, 3))).astype(np.float64) / 64
    if flat_z:
        tri[:, :, 2] = 1.5
    return tri.astype(F32)


@dataclass
class Case:
    groups: list[np.ndarray]

    @cached_property
    def tri(self) -> np.ndarray:
        return np.concatenate(self.groups)

    @property
    def n_tri(self) -> int:
        return self.tri.shape[0]

    @cached_property
    def lo(self) -> np.ndarray:  # (T, 4) float32 primitive boxes by position, w = 0
        return float4(self.tri.min(axis=1))

    @cached_property
    def hi(self) -> np.ndarray:
        return float4(self.tri.max(axis=1))

    @cached_property
    def cen(self) -> np.ndarray:  # box_centroid in float32
        return F32(0.5) * self.lo + F32(0.5) * self.hi

    @cached_property
    def first(self) -> np.ndarray:
        first = np.zeros(N_NODES, I32)
        first[1:5] = np.concatenate([[0], np.cumsum([g.shape[0] for g in self.groups])[:-1]])
        return first

    @cached_property
    def count(self) -> np.ndarray:
        count = np.zeros(N_NODES, I32)
        count[1:5] = [g.shape[0] for g in self.groups]
        return count

    def seg(self, node: int) -> slice:
        return slice(int(self.first[node]), int(self.first[node] + self.count[node]))

    @cached_property
    def modes(self) -> np.ndarray:
        modes = np.full(N_NODES, MODE_LEAF, I32)
        modes[0] = MODE_SPLIT_BIN  # the parent, outside the level
        modes[1:5] = [MODE_BIN, MODE_BIN, MODE_SMALL, MODE_BIN]
        return modes

    @cached_property
    def lists(self) -> np.ndarray:
        """(3, T) positions, each node's segment sorted by (centroid, position)."""
        out = np.zeros((3, self.n_tri), I32)
        for node, g in zip(range(1, 5), self.groups, strict=True):
            s = self.seg(node)
            out[:, s] = sorted_lists(g) + s.start
        return out

    @cached_property
    def chunks(self) -> np.ndarray:
        rows = []
        for node in range(1, 5):
            s = self.seg(node)
            rows += [[node, b, min(b + CHUNK, s.stop), -1] for b in range(s.start, s.stop, CHUNK)]
        return ints(rows)

    @cached_property
    def chunk_range(self) -> tuple[np.ndarray, np.ndarray]:
        begin, end = np.zeros(N_NODES, I32), np.zeros(N_NODES, I32)
        for node in range(1, 5):
            rows = np.flatnonzero(self.chunks[:, 0] == node)
            begin[node], end[node] = rows[0], rows[-1] + 1
        return begin, end

    @property
    def n_chunks(self) -> int:
        return len(self.chunks)

    @cached_property
    def scale(self) -> F32:
        return F32(area_scale(self.lo[:, :3].min(0), self.hi[:, :3].max(0)))

    @cached_property
    def node_box(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = np.zeros((N_NODES, 4), F32), np.zeros((N_NODES, 4), F32)
        for node in range(1, 5):
            lo[node], hi[node] = self.lo[self.seg(node)].min(0), self.hi[self.seg(node)].max(0)
        return lo, hi

    def chunk_prims(self, c: int, axis: int) -> np.ndarray:
        _, y, z, _ = self.chunks[c]
        return self.lists[axis, y:z]

    def bin_chunks(self) -> list[int]:
        return [c for c in range(self.n_chunks) if self.modes[self.chunks[c, 0]] == MODE_BIN]


@pytest.fixture(scope="module")
def case() -> Case:
    one = grid_soup(1, seed=4, spread=8)
    return Case([grid_soup(2500, seed=1), grid_soup(CHUNK + 1, seed=2, flat_z=True),
                 grid_soup(200, seed=3), np.repeat(one, 5, axis=0)])


@pytest.fixture(scope="module")
def dev() -> Dev:
    return Dev(default_device())


def test_case_layout(case: Case) -> None:
    """The level is what the module docstring says (a guard on the inputs themselves)."""
    rows = np.bincount(case.chunks[:, 0], minlength=5)
    assert rows.tolist() == [0, 3, 2, 1, 1]
    assert case.chunks[4, 2] - case.chunks[4, 1] == 1  # node 2's one-position chunk
    for node in range(1, 5):
        s = case.seg(node)
        for axis in range(3):
            seg = case.lists[axis, s]
            assert sorted(seg.tolist()) == list(range(s.start, s.stop))
            key = list(zip(case.cen[seg, axis].tolist(), seg.tolist(), strict=True))
            assert key == sorted(key)
    ties = [len(np.unique(case.cen[case.seg(1), a])) for a in range(3)]
    assert max(ties) < 2500  # centroid ties exist: the index tie rule is exercised


# -- float32 references -------------------------------------------------------------------

EMPTY_LO, EMPTY_HI = np.full(4, np.inf, F32), np.full(4, -np.inf, F32)


def half_area32(lo: np.ndarray, hi: np.ndarray, scale: F32) -> np.ndarray:
    """common.h half_area: d = max((hi - lo) * scale, 0); d.x*d.y + d.y*d.z + d.z*d.x."""
    d = np.maximum((hi.astype(F32) - lo.astype(F32)) * F32(scale), F32(0))
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return x * y + y * z + z * x


def ref_chunk_boxes(case: Case) -> np.ndarray:
    """(C, 6, 4): per chunk and axis list, (lo, hi) of the primitives at its positions."""
    out = np.full((case.n_chunks, 6, 4), SENTINEL_FLOAT, F32)
    for c in case.bin_chunks():
        for axis in range(3):
            p = case.chunk_prims(c, axis)
            out[c, 2 * axis], out[c, 2 * axis + 1] = case.lo[p].min(0), case.hi[p].max(0)
    return out


def ref_node_scan(case: Case, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exclusive forward (before) and backward (after) unions of the chunk boxes."""
    before = np.full_like(box, SENTINEL_FLOAT)
    after = np.full_like(box, SENTINEL_FLOAT)
    begin, end = case.chunk_range
    for node in range(*LEVEL):
        if case.modes[node] != MODE_BIN:
            continue
        for c in range(begin[node], end[node]):
            for axis in range(3):
                lo, hi = box[begin[node]:c, 2 * axis], box[begin[node]:c, 2 * axis + 1]
                before[c, 2 * axis] = np.vstack([EMPTY_LO, lo]).min(0)
                before[c, 2 * axis + 1] = np.vstack([EMPTY_HI, hi]).max(0)
                lo, hi = box[c + 1:end[node], 2 * axis], box[c + 1:end[node], 2 * axis + 1]
                after[c, 2 * axis] = np.vstack([EMPTY_LO, lo]).min(0)
                after[c, 2 * axis + 1] = np.vstack([EMPTY_HI, hi]).max(0)
    return before, after


def ref_chunk_eval(case: Case, before: np.ndarray, after: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Per chunk and axis (metric, k bits) with ties to the lowest k; the left areas of the
    last axis (what the kernel's left_area scratch holds at the end); every metric."""
    best = np.full((case.n_chunks, 3, 2), SENTINEL_FLOAT, F32)
    left_area = np.full(case.n_tri, SENTINEL_FLOAT, F32)
    metrics: list[np.ndarray] = []
    for c in case.bin_chunks():
        node, y, z, _ = case.chunks[c].tolist()
        first, n = int(case.first[node]), int(case.count[node])
        for axis in range(3):
            p = case.chunk_prims(c, axis)
            slo, shi = case.lo[p], case.hi[p]
            llo = np.minimum.accumulate(np.vstack([before[c, 2 * axis], slo]))[1:]
            lhi = np.maximum.accumulate(np.vstack([before[c, 2 * axis + 1], shi]))[1:]
            la = half_area32(llo, lhi, case.scale)
            # right of position j: the chunk's positions after j, then the chunks after
            rlo = np.minimum.accumulate(np.vstack([after[c, 2 * axis], slo[::-1]]))[::-1][1:]
            rhi = np.maximum.accumulate(np.vstack([after[c, 2 * axis + 1], shi[::-1]]))[::-1][1:]
            ra = half_area32(rlo, rhi, case.scale)
            k = np.arange(y, z) - first + 1
            metric = la * k.astype(F32) + ra * (n - k).astype(F32)
            metric = np.where(k < n, metric, F32(np.inf)).astype(F32)
            metrics.append(metric)
            if np.any(k < n):
                i = int(np.argmin(metric))  # first minimum: the lowest k
                best[c, axis] = [metric[i], np.array(k[i], I32).view(F32)]
            else:
                best[c, axis] = [np.inf, np.array(-1, I32).view(F32)]
            if axis == 2:
                left_area[y:z] = la
    return best, left_area, metrics


def best_k(best: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(best[..., 1]).view(I32)


def ref_decide(case: Case, best: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                      np.ndarray]:
    """Per node: best over chunks (earliest on ties) then axes (lowest on ties), and
    split_decision. Returns modes, axes, planes (sentinels where untouched), metrics."""
    modes, axes = case.modes.copy(), np.full(N_NODES, SENTINEL_INT, I32)
    planes, metrics = np.full(N_NODES, SENTINEL_INT, I32), np.full(N_NODES, np.nan)
    begin, end = case.chunk_range
    ks = best_k(best)
    node_lo, node_hi = case.node_box
    for node in range(*LEVEL):
        if case.modes[node] != MODE_BIN:
            continue
        b, b_axis, b_k = F32(np.inf), -1, -1
        for axis in range(3):
            a_best, a_k = F32(np.inf), -1
            for c in range(begin[node], end[node]):
                if ks[c, axis] >= 0 and best[c, axis, 0] < a_best:
                    a_best, a_k = best[c, axis, 0], int(ks[c, axis])
            if a_k >= 0 and a_best < b:
                b, b_axis, b_k = a_best, axis, a_k
        n = int(case.count[node])
        area = half_area32(node_lo[node], node_hi[node], case.scale)
        c_trav, c_isect = F32(OPTIONS.c_trav), F32(OPTIONS.c_isect)
        if b_axis < 0:
            mode = MODE_LEAF if n <= OPTIONS.max_leaf_size else MODE_MEDIAN
        elif n <= OPTIONS.max_leaf_size and c_isect * F32(n) * area <= c_trav * area + c_isect * b:
            mode = MODE_LEAF
        else:
            mode = MODE_SPLIT_BIN
        modes[node], axes[node], planes[node], metrics[node] = mode, b_axis, b_k, b
    return modes, axes, planes, metrics


# -- the partition's prepared decisions ---------------------------------------------------
# node 1: a sweep split on y across chunk boundaries; node 2: by index (its node_axis and
# node_plane hold values that must be ignored); node 3: MODE_SMALL; node 4: split on z.

def split_inputs(case: Case) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    modes = case.modes.copy()
    modes[1:5] = [MODE_SPLIT_BIN, MODE_MEDIAN, MODE_SMALL, MODE_SPLIT_BIN]
    axes, planes = np.full(N_NODES, SENTINEL_INT, I32), np.full(N_NODES, SENTINEL_INT, I32)
    axes[[1, 2, 4]], planes[[1, 2, 4]] = [1, 2, 2], [1300, 7, 2]
    node_left = np.full(N_NODES, -1, I32)
    node_left[[1, 2, 4]] = [5, 7, 9]
    return modes, axes, planes, node_left


SPLIT_NODES = (1, 2, 4)


def ref_side(case: Case) -> np.ndarray:
    modes, axes, planes, _ = split_inputs(case)
    side = np.full(case.n_tri, SENTINEL_SIDE, np.uint8)
    for node in SPLIT_NODES:
        s = case.seg(node)
        median = modes[node] == MODE_MEDIAN
        axis = 0 if median else axes[node]
        k = case.count[node] // 2 if median else planes[node]
        side[case.lists[axis, s]] = np.arange(case.count[node]) < k
    return side


def ref_count(case: Case, side: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per chunk: left counts of each list, and (from list 0) the children's boxes and
    centroid boxes (8 float4: left lo, hi, clo, chi, right lo, hi, clo, chi)."""
    left = np.full((case.n_chunks, 3), SENTINEL_INT, I32)
    boxes = np.full((case.n_chunks, 8, 4), SENTINEL_FLOAT, F32)
    for c in range(case.n_chunks):
        if case.chunks[c, 0] not in SPLIT_NODES:
            continue
        for axis in range(3):
            left[c, axis] = int(side[case.chunk_prims(c, axis)].sum())
        p = case.chunk_prims(c, 0)
        for o, mask in ((0, side[p] == 1), (4, side[p] == 0)):
            q = p[mask]
            if q.size:
                boxes[c, o:o + 4] = [case.lo[q].min(0), case.hi[q].max(0),
                                     case.cen[q].min(0), case.cen[q].max(0)]
            else:
                boxes[c, o:o + 4] = [EMPTY_LO, EMPTY_HI, EMPTY_LO, EMPTY_HI]
    return left, boxes


def ref_partition(case: Case, side: np.ndarray) -> np.ndarray:
    """The three lists after the stable partition of every split node's segment."""
    out = case.lists.copy()
    for node in SPLIT_NODES:
        s = case.seg(node)
        for axis in range(3):
            seg = case.lists[axis, s]
            out[axis, s] = np.concatenate([seg[side[seg] == 1], seg[side[seg] == 0]])
    return out


# -- the kernels --------------------------------------------------------------------------

def common_args(dev: Dev, case: Case) -> dict[str, object]:
    begin, end = case.chunk_range
    return {"chunks": dev.buf(case.chunks), "n_chunks": I32(case.n_chunks),
            "n_tri": I32(case.n_tri), "level": dev.buf(ints([*LEVEL, 0, 0, 0, 0, 0, 0])),
            "node_chunk_begin": dev.buf(begin), "node_chunk_end": dev.buf(end),
            "node_first": dev.buf(case.first), "node_count": dev.buf(case.count),
            "lists": dev.buf(case.lists), "prim_lo": dev.buf(case.lo),
            "prim_hi": dev.buf(case.hi), "area_scale": case.scale}


N_LEVEL = LEVEL[1] - LEVEL[0]


def test_sweep_chunk_boxes(dev: Dev, case: Case) -> None:
    want = ref_chunk_boxes(case)
    out = dev.buf(np.full_like(want, SENTINEL_FLOAT))
    dev.call(BINS, "sweep_chunk_boxes", case.n_chunks, **common_args(dev, case),
             node_mode=dev.buf(case.modes), chunk_box=out)
    got = dev.read(out, want)
    assert np.array_equal(got, want)  # exact; MODE_SMALL's chunk keeps its sentinels
    # the lists differ: a chunk's box depends on the axis list it was taken from
    assert not np.array_equal(want[0, 1], want[0, 3])  # hi of the x and y lists


def test_sweep_node_scan(dev: Dev, case: Case) -> None:
    box = ref_chunk_boxes(case)
    want_before, want_after = ref_node_scan(case, box)
    before = dev.buf(np.full_like(box, SENTINEL_FLOAT))
    after = dev.buf(np.full_like(box, SENTINEL_FLOAT))
    dev.call(BINS, "sweep_node_scan", N_LEVEL, **common_args(dev, case),
             node_mode=dev.buf(case.modes), chunk_box=dev.buf(box), chunk_before=before,
             chunk_after=after)
    got_before, got_after = dev.read(before, box), dev.read(after, box)
    for c in range(case.n_chunks):
        assert np.array_equal(got_before[c], want_before[c]), f"before, chunk {c}"
        assert np.array_equal(got_after[c], want_after[c]), f"after, chunk {c}"
    # node 1's middle chunk sees real boxes on both sides; its first sees nothing before
    assert np.all(np.isfinite(want_before[1])) and np.all(np.isfinite(want_after[1]))
    assert np.all(want_before[0, 0] == np.inf)


def test_sweep_chunk_eval(dev: Dev, case: Case) -> None:
    before, after = ref_node_scan(case, ref_chunk_boxes(case))
    want, want_area, _ = ref_chunk_eval(case, before, after)
    out = dev.buf(np.full_like(want, SENTINEL_FLOAT))
    left_area = dev.buf(np.full(case.n_tri, SENTINEL_FLOAT, F32))
    dev.call(BINS, "sweep_chunk_eval", case.n_chunks, **common_args(dev, case),
             node_mode=dev.buf(case.modes), chunk_before=dev.buf(before),
             chunk_after=dev.buf(after), left_area=left_area, chunk_best=out)
    got = dev.read(out, want)
    for c in range(case.n_chunks):
        for axis in range(3):
            assert got[c, axis, 0].tobytes() == want[c, axis, 0].tobytes(), (c, axis)
            assert best_k(got)[c, axis] == best_k(want)[c, axis], (c, axis)
    # node 2's one-position chunk has no plane; MODE_SMALL's chunk is untouched
    assert best_k(got)[4].tolist() == [-1, -1, -1] and np.all(got[4, :, 0] == np.inf)
    assert np.all(got[5] == SENTINEL_FLOAT)
    # the scratch holds the last axis's left areas, only inside MODE_BIN nodes
    assert np.array_equal(dev.read(left_area, want_area), want_area)

    # in value: the best over chunks and axes is twin.best_sweep_split's metric (float64)
    begin, end = case.chunk_range
    for node in (1, 2, 4):
        s = case.seg(node)
        lo, hi = case.lo[s, :3].astype(np.float64), case.hi[s, :3].astype(np.float64)
        twin = best_sweep_split(lo, hi, 0.5 * lo + 0.5 * hi, np.arange(s.start, s.stop),
                                float(case.scale))
        assert twin is not None
        device_best = float(got[begin[node]:end[node], :, 0].min())
        assert relative(device_best, twin[0]) <= 1e-6, (node, device_best, twin[0])


def test_chunk_eval_port_breaks_ties_to_the_lowest_k(case: Case) -> None:
    """The port's tie rule is the kernel's (<= in a backward scan: lowest k); the inputs
    have tied metrics within a chunk, so the rule is exercised (node 4: all planes tie)."""
    before, after = ref_node_scan(case, ref_chunk_boxes(case))
    best, _, metrics = ref_chunk_eval(case, before, after)
    chunk_axes = [(c, a) for c in case.bin_chunks() for a in range(3)]
    ties = 0
    for (c, axis), metric in zip(chunk_axes, metrics, strict=True):
        hits = np.flatnonzero(metric == metric.min())
        if np.isfinite(metric.min()):
            first = int(case.first[case.chunks[c, 0]])
            assert best_k(best)[c, axis] == case.chunks[c, 1] + hits[0] - first + 1
            ties += hits.size > 1
    assert ties > 0


def test_sweep_decide(dev: Dev, case: Case) -> None:
    before, after = ref_node_scan(case, ref_chunk_boxes(case))
    best, _, _ = ref_chunk_eval(case, before, after)
    want_mode, want_axis, want_plane, _ = ref_decide(case, best)
    node_lo, node_hi = case.node_box
    mode = dev.buf(case.modes)
    axis = dev.buf(np.full(N_NODES, SENTINEL_INT, I32))
    plane = dev.buf(np.full(N_NODES, SENTINEL_INT, I32))
    dev.call(BINS, "sweep_decide", N_LEVEL, **common_args(dev, case),
             c_trav=F32(OPTIONS.c_trav), c_isect=F32(OPTIONS.c_isect),
             max_leaf=I32(OPTIONS.max_leaf_size), node_mode=mode, node_axis=axis,
             node_plane=plane, node_lo=dev.buf(node_lo), node_hi=dev.buf(node_hi),
             chunk_best=dev.buf(best))
    assert dev.read(mode, want_mode).tolist() == want_mode.tolist()
    assert dev.read(axis, want_axis).tolist() == want_axis.tolist()
    assert dev.read(plane, want_plane).tolist() == want_plane.tolist()
    # both outcomes of split_decision are exercised, and node 3 (MODE_SMALL) is left alone
    assert want_mode[1:5].tolist() == [MODE_SPLIT_BIN, MODE_SPLIT_BIN, MODE_SMALL, MODE_LEAF]


def test_sweep_decide_tie_rules(dev: Dev, case: Case) -> None:
    """Equal metrics in every chunk and axis: the earliest chunk and the lowest axis win."""
    best = np.zeros((case.n_chunks, 3, 2), F32)
    best[..., 0] = F32(3.0)
    k = np.arange(case.n_chunks * 3, dtype=I32).reshape(case.n_chunks, 3) + 100
    best[..., 1] = k.view(F32)
    best[0, 0, 1] = np.array(-1, I32).view(F32)  # no plane in node 1's first chunk on x
    best[1, 0, 0] = F32(2.5)  # ...and a cheaper x plane in its second: x still wins below
    node_lo, node_hi = case.node_box
    mode, axis = dev.buf(case.modes), dev.buf(np.full(N_NODES, SENTINEL_INT, I32))
    plane = dev.buf(np.full(N_NODES, SENTINEL_INT, I32))
    dev.call(BINS, "sweep_decide", N_LEVEL, **common_args(dev, case),
             c_trav=F32(OPTIONS.c_trav), c_isect=F32(OPTIONS.c_isect),
             max_leaf=I32(OPTIONS.max_leaf_size), node_mode=mode, node_axis=axis,
             node_plane=plane, node_lo=dev.buf(node_lo), node_hi=dev.buf(node_hi),
             chunk_best=dev.buf(best))
    _, want_axis, want_plane, _ = ref_decide(case, best)
    got_axis = dev.read(axis, want_axis)
    got_plane = dev.read(plane, want_plane)
    assert got_axis.tolist() == want_axis.tolist()
    assert got_plane.tolist() == want_plane.tolist()
    begin = case.chunk_range[0]
    assert got_axis[1] == 0 and got_plane[1] == k[1, 0]
    assert got_axis[2] == 0 and got_plane[2] == k[begin[2], 0]  # earliest chunk, axis 0


def test_sweep_mark(dev: Dev, case: Case) -> None:
    modes, axes, planes, _ = split_inputs(case)
    want = ref_side(case)
    side = dev.buf(np.full(case.n_tri, SENTINEL_SIDE, np.uint8))
    dev.call(BINS, "sweep_mark", case.n_chunks, **common_args(dev, case),
             node_mode=dev.buf(modes), node_axis=dev.buf(axes), node_plane=dev.buf(planes),
             side=side)
    got = dev.read(side, want)
    assert np.array_equal(got, want)
    # the by-index split is twin.median_split (first n/2 of the x list, ties by index)
    s = case.seg(2)
    cen = case.cen[s, :3].astype(np.float64)
    assert np.array_equal(got[s] == 1, median_split(cen, np.arange(s.start, s.stop), "sweep"))
    assert np.all(got[case.seg(3)] == SENTINEL_SIDE)
    assert int(got[case.seg(1)].sum()) == 1300 and int(got[case.seg(4)].sum()) == 2


def test_sweep_count(dev: Dev, case: Case) -> None:
    modes = split_inputs(case)[0]
    side = ref_side(case)
    want_left, want_boxes = ref_count(case, side)
    left = dev.buf(np.full_like(want_left, SENTINEL_INT))
    boxes = dev.buf(np.full_like(want_boxes, SENTINEL_FLOAT))
    dev.call(BINS, "sweep_count", case.n_chunks, **common_args(dev, case),
             node_mode=dev.buf(modes), side=dev.buf(side), chunk_left=left,
             chunk_boxes=boxes)
    got_left, got_boxes = dev.read(left, want_left), dev.read(boxes, want_boxes)
    assert got_left.tolist() == want_left.tolist()
    for c in range(case.n_chunks):
        assert np.array_equal(got_boxes[c], want_boxes[c]), f"chunk {c}"
    # the lists' counts differ per chunk (different primitives) but agree per node
    assert not np.array_equal(want_left[0], want_left[0, ::-1]) or want_left[0, 0] == 0
    for node in SPLIT_NODES:
        rows = case.chunks[:, 0] == node
        assert len(set(want_left[rows].sum(0).tolist())) == 1


def test_sweep_emit(dev: Dev, case: Case) -> None:
    modes, _, _, node_left = split_inputs(case)
    side = ref_side(case)
    chunk_left, chunk_boxes = ref_count(case, side)
    f4 = np.full((N_NODES, 4), SENTINEL_FLOAT, F32)
    node_lo, node_hi = case.node_box
    node_lo, node_hi = np.where(case.count[:, None] > 0, node_lo, f4), f4.copy()
    bufs = {"node_first": dev.buf(case.first), "node_count": dev.buf(case.count),
            "node_lo": dev.buf(node_lo), "node_hi": dev.buf(node_hi), "node_clo": dev.buf(f4),
            "node_chi": dev.buf(f4), "node_n_left": dev.buf(np.full(N_NODES, SENTINEL_INT, I32)),
            "chunk_left": dev.buf(chunk_left)}
    args = {**common_args(dev, case), **bufs}
    dev.call(BINS, "sweep_emit", N_LEVEL, **args, node_mode=dev.buf(modes),
             node_left=dev.buf(node_left), chunk_boxes=dev.buf(chunk_boxes))
    got = {name: dev.read(bufs[name], like) for name, like in
           (("node_first", case.first), ("node_count", case.count), ("node_lo", f4),
            ("node_hi", f4), ("node_clo", f4), ("node_chi", f4),
            ("node_n_left", case.first), ("chunk_left", chunk_left))}

    begin, end = case.chunk_range
    want_scan = chunk_left.copy()
    for node in SPLIT_NODES:
        rows = chunk_left[begin[node]:end[node]]
        want_scan[begin[node]:end[node]] = np.cumsum(rows, axis=0) - rows
    assert got["chunk_left"].tolist() == want_scan.tolist()  # node 3's rows untouched

    for node in SPLIT_NODES:
        s, left = case.seg(node), int(node_left[node])
        goes_left = side[s] == 1
        n_left = int(goes_left.sum())
        assert got["node_n_left"][node] == n_left
        assert got["node_count"][node] == 0
        for child, mask, start in ((left, goes_left, s.start),
                                   (left + 1, ~goes_left, s.start + n_left)):
            q = np.arange(s.start, s.stop)[mask]
            assert got["node_first"][child] == start
            assert got["node_count"][child] == q.size
            assert np.array_equal(got["node_lo"][child], case.lo[q].min(0))
            assert np.array_equal(got["node_hi"][child], case.hi[q].max(0))
            assert np.array_equal(got["node_clo"][child], case.cen[q].min(0))
            assert np.array_equal(got["node_chi"][child], case.cen[q].max(0))
    # nodes 0 and 3 untouched
    for name in ("node_first", "node_count"):
        assert got[name][[0, 3]].tolist() == getattr(case, name[5:])[[0, 3]].tolist()
    assert got["node_n_left"][[0, 3]].tolist() == [SENTINEL_INT, SENTINEL_INT]
    assert np.array_equal(got["node_lo"][[0, 3]], node_lo[[0, 3]])
    assert np.all(got["node_clo"][[0, 3]] == SENTINEL_FLOAT)


def scatter_inputs(case: Case, side: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    left, _ = ref_count(case, side)
    begin, end = case.chunk_range
    n_left = np.full(N_NODES, SENTINEL_INT, I32)
    for node in SPLIT_NODES:
        rows = left[begin[node]:end[node]]
        left[begin[node]:end[node]] = np.cumsum(rows, axis=0) - rows
        n_left[node] = int((side[case.seg(node)] == 1).sum())
    return left, n_left


def assert_children_sorted(case: Case, lists: np.ndarray, side: np.ndarray) -> None:
    """Each child's segment of every list: its own primitives, sorted by (centroid, index)."""
    for node in SPLIT_NODES:
        s = case.seg(node)
        n_left = int((side[s] == 1).sum())
        for axis in range(3):
            for seg, want_side in ((lists[axis, s.start:s.start + n_left], 1),
                                   (lists[axis, s.start + n_left:s.stop], 0)):
                assert np.all(side[seg] == want_side), (node, axis)
                key = list(zip(case.cen[seg, axis].tolist(), seg.tolist(), strict=True))
                assert key == sorted(key), (node, axis)


def test_sweep_scatter(dev: Dev, case: Case) -> None:
    modes = split_inputs(case)[0]
    side = ref_side(case)
    chunk_left, n_left = scatter_inputs(case, side)
    want = np.full_like(case.lists, SENTINEL_INT)
    part = ref_partition(case, side)
    for node in SPLIT_NODES:
        want[:, case.seg(node)] = part[:, case.seg(node)]
    tmp = dev.buf(np.full_like(case.lists, SENTINEL_INT))
    dev.call(BINS, "sweep_scatter", case.n_chunks, **common_args(dev, case),
             node_mode=dev.buf(modes), node_n_left=dev.buf(n_left), side=dev.buf(side),
             chunk_left=dev.buf(chunk_left), lists_tmp=tmp)
    got = dev.read(tmp, want)
    for axis in range(3):
        for node in range(1, 5):
            s = case.seg(node)
            assert got[axis, s].tolist() == want[axis, s].tolist(), (axis, node)
    assert_children_sorted(case, got, side)


def test_sweep_copy_back(dev: Dev, case: Case) -> None:
    modes = split_inputs(case)[0]
    side = ref_side(case)
    want = ref_partition(case, side)
    tmp = np.full_like(case.lists, SENTINEL_INT)
    for node in SPLIT_NODES:
        tmp[:, case.seg(node)] = want[:, case.seg(node)]
    args = common_args(dev, case)
    dev.call(BINS, "sweep_copy_back", case.n_chunks, **args, node_mode=dev.buf(modes),
             lists_tmp=dev.buf(tmp))
    got = dev.read(args["lists"], case.lists)  # type: ignore[arg-type]
    assert got.tolist() == want.tolist()  # node 3's segment keeps the original lists
    assert not np.array_equal(want, case.lists)
    assert_children_sorted(case, got, side)
