"""Batched builds (``service/batch.py``, ``engine.build_batch``, the scheduler's batches):
every tree of a batch is byte for byte its own build, statistics included."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from clbvh.service import engine
from clbvh.service.engine.batch import area_scale_of, root_box
from clbvh.service.engine.builder import forest_trees
from clbvh.service.engine.device import Device, default_device
from clbvh.service.engine.errors import DeviceError
from clbvh.service.engine.options import BuildOptions
from clbvh.service.engine.result import ARRAY_NAMES, BuildResult
from clbvh.service.input.meshio import load_triangles
from conftest import random_soup, sphere_triangles


def soup(count: int, seed: int, extent: float = 0.75) -> np.ndarray:
    """A random soup moved and scaled so that its largest extent is ``extent``."""
    points = random_soup(count, seed=seed, size=0.02).astype(np.float64)
    points -= points.reshape(-1, 3).min(axis=0)
    points *= extent / points.max()
    return points.astype(np.float32)


#: Meshes of one area scale (extent 0.75) but every size class: host-sized (5), one level,
#: several levels with small subtrees, the largest a batch takes, and one past it.
SAME_SCALE = [
    soup(5, seed=1),
    soup(40, seed=2),
    soup(968, seed=3),
    soup(6000, seed=4),
    soup(engine.BATCH_MAX_TRIANGLES, seed=5),
    soup(engine.BATCH_MAX_TRIANGLES + 1, seed=6),
]
OPTIONS = [
    BuildOptions(),
    BuildOptions(method="sweep"),
    BuildOptions(subtree_threshold=0, bins=8),
    BuildOptions(max_leaf_size=1, c_trav=2.0),
    BuildOptions(adaptive_bins=False, subtree_threshold=4096),
]


def timeless(stats: dict) -> dict:
    """Statistics without the timings, which are the batch's (``batch.py``)."""
    return {k: v for k, v in stats.items() if "seconds" not in k}


def assert_same_build(got: BuildResult, want: BuildResult) -> None:
    for name in ARRAY_NAMES:
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert a.tobytes() == b.tobytes(), f"{name} differs"
    assert timeless(got.stats) == timeless(want.stats)


def batched_trees(result: BuildResult) -> int:
    return int(result.stats.get("phase_seconds", {}).get("batched_trees", 1))  # host: none


@pytest.fixture(scope="module")
def device() -> Device:
    return default_device()


def test_the_meshes_share_one_scale() -> None:
    scales = {area_scale_of(root_box(mesh)) for mesh in SAME_SCALE}
    assert len(scales) == 1, scales


@pytest.mark.parametrize("options", OPTIONS, ids=lambda o: str(o.to_dict()))
def test_a_batch_gives_each_mesh_its_own_build(options: BuildOptions, device: Device) -> None:
    meshes = [*SAME_SCALE, SAME_SCALE[2]]  # the same mesh twice in one batch
    batch = engine.build_batch(meshes, options, device)
    for mesh, got in zip(meshes, batch, strict=True):
        assert_same_build(got, engine.build(mesh, options, device))
    # The oversized mesh builds alone, and so does the host-sized one where the host path
    # takes it (binned, threshold >= 5); the others share a forest.
    alone = [not engine.batchable(len(mesh), options) for mesh in meshes]
    assert alone[5] and alone[0] == (options.method == "binned"
                                     and options.subtree_threshold >= 5)
    together = alone.count(False)
    assert [batched_trees(r) for r in batch] == [1 if a else together for a in alone]


def test_batched_trees_carry_their_depths(device: Device) -> None:
    """Each tree split from a forest brings its nodes' depths below its own root (from the
    split's walk), so its statistics do not walk it again; they equal the tree walk's."""
    from clbvh.service.engine.stats import node_depths

    batch = engine.build_batch(SAME_SCALE[1:5], BuildOptions(), device)
    assert all(batched_trees(result) > 1 for result in batch)
    for result in batch:
        assert result.depth is not None and result.depth.dtype == np.int32
        np.testing.assert_array_equal(result.depth, node_depths(result.left))


def test_meshes_of_other_scales_go_to_other_batches(device: Device) -> None:
    small, large = soup(500, seed=8, extent=0.01), soup(500, seed=9, extent=30.0)
    sphere = sphere_triangles(3).astype(np.float32)  # extent 2
    meshes = [small, large, soup(700, seed=10, extent=0.012), sphere,
              soup(300, seed=11, extent=29.0), sphere]
    scales = [area_scale_of(root_box(m)) for m in meshes]
    assert len(set(scales)) == 3
    batch = engine.build_batch(meshes, BuildOptions(), device)
    assert [batched_trees(r) for r in batch] == [2, 2, 2, 2, 2, 2]
    for mesh, got in zip(meshes, batch, strict=True):
        assert_same_build(got, engine.build(mesh, BuildOptions(), device))


def test_corpus_meshes_in_one_batch(corpus: Path, device: Device) -> None:
    names = ["teapot.ply", "fandisk.ply", "suzanne.ply", "spot.ply", "teapot.ply"]
    meshes = [load_triangles((corpus / name).read_bytes(), "ply") for name in names]
    batch = engine.build_batch(meshes, BuildOptions(), device)
    for mesh, got in zip(meshes, batch, strict=True):
        assert_same_build(got, engine.build(mesh, BuildOptions(), device))
    # teapot and fandisk share their scale (extents 6.4 and 5.2); suzanne and spot don't.
    assert [batched_trees(r) for r in batch] == [3, 3, 1, 1, 3]


def test_forest_trees_hand_example() -> None:
    # Two roots: 0 -> (2, 3), 1 leaf, 2 -> (4, 5); 3, 4, 5 leaves.
    left = np.array([2, -1, 4, -1, -1, -1])
    tree, depth = forest_trees(left, 2)
    assert tree.tolist() == [0, 1, 0, 0, 0, 0]
    assert depth.tolist() == [0, 0, 1, 1, 2, 2]


# ------------------------------------------------------------------------------ scheduler


class _Gate:
    """A build function whose call for the mesh ``hold`` waits for ``release``: jobs pile
    up behind it. Records the size of every batch; the first batch raises ``fail_batches``
    if given."""

    def __init__(self, hold: np.ndarray, fail_batches: type[BaseException] | None = None):
        self.hold, self.release = hold, threading.Event()
        self.started = threading.Event()
        self.batches: list[int] = []
        self.fail_batches = fail_batches

    def build(self, triangles: Any, options: BuildOptions, device: Device,
              cancel: Any = None) -> BuildResult:
        if triangles is self.hold:
            self.started.set()
            assert self.release.wait(30)
        return engine.build(triangles, options, device, cancel=cancel)

    def build_batch(self, meshes: list, options: BuildOptions, device: Device,
                    cancel: Any = None) -> list[BuildResult]:
        self.batches.append(len(meshes))
        if self.fail_batches is not None:
            failure, self.fail_batches = self.fail_batches, None
            raise failure("simulated failure of a batch")
        return engine.build_batch(meshes, options, device, cancel=cancel)


def _pile_up(gate: _Gate, jobs: list[np.ndarray], options: list[BuildOptions],
             devices: list[Device], cancel_index: int | None = None,
             busy: dict[int, int] | None = None) -> list[Any]:
    """Hold the device, queue ``jobs``, release: what each job's submit returned/raised.
    ``busy``: jobs counted as running on devices by index (so that jobs queue elsewhere)."""
    from clbvh.service.http.scheduler import Scheduler

    async def scenario() -> list[Any]:
        scheduler = Scheduler(devices, queue_size=16, build=gate.build,
                              batch_build=gate.build_batch)
        for index, count in (busy or {}).items():
            scheduler._in_flight[index] += count  # the scheduler's own count, set by hand
        scheduler.start()
        try:
            held = asyncio.ensure_future(scheduler.submit(gate.hold, BuildOptions()))
            while not gate.started.is_set():
                await asyncio.sleep(0.01)
            waiting = [asyncio.ensure_future(scheduler.submit(mesh, o))
                       for mesh, o in zip(jobs, options, strict=True)]
            await asyncio.sleep(0.05)
            if cancel_index is not None:
                waiting[cancel_index].cancel()
                await asyncio.sleep(0.05)
            gate.release.set()
            await held
            return await asyncio.gather(*waiting, return_exceptions=True)
        finally:
            scheduler.close()

    return asyncio.run(asyncio.wait_for(scenario(), 60))


def test_the_scheduler_batches_the_jobs_that_wait(device: Device) -> None:
    gate = _Gate(random_soup(300, seed=20))
    jobs = [soup(n, seed=21 + n) for n in (500, 900, 1200, 700)]
    jobs.insert(2, soup(800, seed=30))  # other options: not in the batch
    options = [BuildOptions()] * 2 + [BuildOptions(bins=8)] + [BuildOptions()] * 2
    results = _pile_up(gate, jobs, options, [device])
    assert gate.batches == [4]  # the four default-option jobs; the bins=8 one alone
    for mesh, o, got in zip(jobs, options, results, strict=True):
        assert_same_build(got, engine.build(mesh, o, device))
    assert [batched_trees(r) for r in results] == [4, 4, 1, 4, 4]


def test_a_cancelled_job_leaves_the_batch(device: Device) -> None:
    from clbvh.service.http.scheduler import Cancelled

    gate = _Gate(random_soup(300, seed=40))
    jobs = [soup(600, seed=41 + k) for k in range(4)]
    results = _pile_up(gate, jobs, [BuildOptions()] * 4, [device], cancel_index=1)
    assert isinstance(results[1], asyncio.CancelledError | Cancelled), results[1]
    assert gate.batches == [3]
    for k in (0, 2, 3):
        assert_same_build(results[k], engine.build(jobs[k], BuildOptions(), device))


def test_a_batch_that_fails_otherwise_reruns_its_jobs_alone(device: Device) -> None:
    gate = _Gate(random_soup(300, seed=50), fail_batches=RuntimeError)
    jobs = [soup(600, seed=51 + k) for k in range(3)]
    results = _pile_up(gate, jobs, [BuildOptions()] * 3, [device])
    assert gate.batches == [3]
    for mesh, got in zip(jobs, results, strict=True):
        assert_same_build(got, engine.build(mesh, BuildOptions(), device))
        assert batched_trees(got) == 1


def test_a_device_error_in_a_batch_moves_its_jobs_to_another_device() -> None:
    from clbvh.service.engine.device import select_devices

    two = select_devices("2")
    gate = _Gate(random_soup(300, seed=60), fail_batches=DeviceError)
    jobs = [soup(600, seed=61 + k) for k in range(3)]
    # Device 1 is kept busy by hand so that the piled-up jobs queue on device 0.
    results = _pile_up(gate, jobs, [BuildOptions()] * 3, two, busy={1: 100})
    # The batch failed on device 0, which left the rotation; device 1 built all three
    # (as one batch again).
    assert gate.batches == [3, 3]
    for mesh, got in zip(jobs, results, strict=True):
        assert isinstance(got, BuildResult), got
        assert_same_build(got, engine.build(mesh, BuildOptions(), two[1]))
