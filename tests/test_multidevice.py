"""Builds through a device pool (``engine.build(devices=...)``, ``service/multidevice.py``)
and the scheduler, CLI and service around them.

* The policy (``CLBVH_SHARE=auto``): a pool of CPU devices of this host builds a large mesh
  unshared on its device with the most compute (the parent of sub-devices), so 1 device,
  2 sub-devices and 2 or 4 PoCL pthread devices give the bytes of a one-device service's
  ``engine.build(tri, device=...)``; a pool with devices of their own cores shares
  (``pool_plan`` on stand-in devices).
* Forced sharing (``CLBVH_SHARE=always``): the same mesh and options give byte-identical
  node arrays with 1 device, 2 sub-devices (in-process), and 2 or 4 PoCL pthread devices
  (``POCL_DEVICES``, in a subprocess that writes an npz), for both methods; the shared tree
  passes ``check_tree`` and costs what the unshared build costs (the same decisions).
* Generated meshes use a lowered ``SHARED_MIN_TRIANGLES``/``TASK_DIVISOR`` (fast); one corpus
  mesh (igea.ply, 268,686 triangles) uses the real threshold.
* Device failures (injected by making one device's ``DeviceBuild``, ``build_on_device`` or
  program build raise ``DeviceError``): the build still succeeds with identical output, the
  device is out of rotation, and the scheduler / service count it and stay healthy.
"""

from __future__ import annotations

import asyncio
import collections
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import httpx
import numpy as np
import pytest
from clbvh.service import engine
from clbvh.service.engine import multidevice
from clbvh.service.engine.device import PARENT_INDEX, Device, select_devices
from clbvh.service.engine.errors import DeviceError, OptionError
from clbvh.service.engine.options import BuildOptions
from clbvh.service.engine.result import ARRAY_NAMES, BuildResult
from conftest import load_corpus_triangles, random_soup, sphere_triangles
from invariants import assert_same_arrays, check_tree
from prometheus_client.parser import text_string_to_metric_families

#: The generated mesh: a random soup and a sphere (clustered and uniform parts).
MESH = np.concatenate([random_soup(11_000, seed=7), sphere_triangles(4)])  # 16,120 triangles
#: "Just above" the threshold: the mesh is SHARED_MIN + 1 triangles.
SHARED_MIN = MESH.shape[0] - 1
#: T / 32 primitives per task: ~50 tasks on this mesh.
DIVISOR = 32
METHODS = ("binned", "sweep")
RAW = "application/x-clbvh-triangles"


@pytest.fixture
def shrunk(monkeypatch: pytest.MonkeyPatch) -> None:
    """Meshes of SHARED_MIN triangles and more are large (instead of 262,144); the policy is
    the default (``auto``) whatever the environment says."""
    monkeypatch.setattr(multidevice, "SHARED_MIN_TRIANGLES", SHARED_MIN)
    monkeypatch.setattr(multidevice, "TASK_DIVISOR", DIVISOR)
    monkeypatch.setattr(multidevice, "SHARE", None)
    monkeypatch.delenv("CLBVH_SHARE", raising=False)


@pytest.fixture
def forced(shrunk: None, monkeypatch: pytest.MonkeyPatch) -> None:
    """``shrunk``, and every pool shares a large mesh (``CLBVH_SHARE=always``)."""
    monkeypatch.setattr(multidevice, "SHARE", "always")


@pytest.fixture(scope="module")
def one() -> list[Device]:
    """The whole CPU device (2 compute units here)."""
    return select_devices("1")


@pytest.fixture(scope="module")
def two() -> list[Device]:
    """The CPU device split into 2 sub-devices."""
    return select_devices("2")


@pytest.fixture(scope="module")
def reference(one: list[Device]) -> dict[str, BuildResult]:
    """The shared build of MESH through a pool of one, per method (thresholds lowered)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(multidevice, "SHARED_MIN_TRIANGLES", SHARED_MIN)
        patch.setattr(multidevice, "TASK_DIVISOR", DIVISOR)
        patch.setattr(multidevice, "SHARE", "always")
        return {m: engine.build(MESH, BuildOptions(method=m), devices=one) for m in METHODS}


@pytest.fixture(scope="module")
def whole(one: list[Device]) -> dict[str, BuildResult]:
    """What a one-device service builds: ``engine.build(MESH, device=...)``, per method."""
    return {m: engine.build(MESH, BuildOptions(method=m), device=one[0]) for m in METHODS}


def relative(a: float, b: float) -> float:
    return abs(a - b) / abs(b)


# ------------------------------------------------------------------------------ policy


@pytest.mark.parametrize("method", METHODS)
def test_the_policy_builds_a_large_mesh_on_one_device_with_all_the_cores(
        shrunk: None, method: str, one: list[Device], two: list[Device],
        whole: dict[str, BuildResult]) -> None:
    """CPU devices of one host share its cores: a pool of them builds unshared, with the bytes
    of the one-device build, on the device with the most compute units."""
    options = BuildOptions(method=method)
    parent = two[0].parent
    assert parent is not None and parent is two[1].parent
    assert parent.index == PARENT_INDEX and parent.compute_units == 2 == one[0].compute_units
    assert parent.cl_device == one[0].cl_device and not parent.is_sub_device
    for pool, expected in ((one, one[0]), (two, parent), (two[::-1], parent)):
        plan = multidevice.pool_plan(pool)
        assert not plan.shared and plan.devices[0] is expected
        result = engine.build(MESH, options, devices=pool)
        assert "shared_tasks" not in result.stats
        assert result.stats["devices_used"] == 1 and result.stats["device_failures"] == []
        assert result.stats["pool_device"] == expected.index
        assert "host's cores" in result.stats["pool_policy"]
        assert_same_arrays(result, whole[method])
    check_tree(result, MESH, options)
    # CLBVH_SHARE=never is the same path for any pool; a bad value is an option error.
    assert_same_arrays(multidevice.pool_build(MESH, options, two, share="never"),
                       whole[method])
    with pytest.raises(OptionError, match="CLBVH_SHARE"):
        multidevice.pool_build(MESH, options, two, share="sometimes")


def _stand_in(index: int, units: int, kind: str = "cpu", parent: Any = None) -> Any:
    """A device for ``pool_plan`` only: index, compute units, kind, parent."""
    return SimpleNamespace(index=index, compute_units=units, host_cores=kind == "cpu",
                           parent=parent)


def test_pool_plan_shares_only_across_devices_with_their_own_cores(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(multidevice, "SHARE", None)
    monkeypatch.delenv("CLBVH_SHARE", raising=False)
    big = _stand_in(PARENT_INDEX, 8)
    subs = [_stand_in(0, 4, parent=big), _stand_in(1, 4, parent=big)]
    # Sub-devices: their parent first, then the sub-devices (fallbacks) in pool order.
    plan = multidevice.pool_plan(subs)
    assert not plan.shared and [d.index for d in plan.devices] == [PARENT_INDEX, 0, 1]
    # A parent out of rotation (the caller's exclude) is never chosen.
    assert [d.index for d in multidevice.pool_plan(subs, exclude=[big]).devices] == [0, 1]
    # CPU devices: the most compute units first, ties in pool order.
    cpus = [_stand_in(0, 2), _stand_in(1, 6), _stand_in(2, 6)]
    assert [d.index for d in multidevice.pool_plan(cpus).devices] == [1, 2, 0]
    assert [d.index for d in multidevice.pool_plan(cpus, exclude=[cpus[1]]).devices] == [2, 0]
    # Devices with their own cores (GPUs): shared over the healthy ones, even a pool of one.
    gpus = [_stand_in(0, 20, "gpu"), _stand_in(1, 20, "gpu"), _stand_in(2, 4)]
    plan = multidevice.pool_plan(gpus)
    assert plan.shared and [d.index for d in plan.devices] == [0, 1, 2]
    assert multidevice.pool_plan(gpus[:1]).shared
    # Overrides: argument, module setting, environment.
    assert not multidevice.pool_plan(gpus, share="never").shared
    assert multidevice.pool_plan(cpus, share="always").shared
    monkeypatch.setenv("CLBVH_SHARE", "Always")
    assert multidevice.pool_plan(cpus).shared
    assert not multidevice.pool_plan(cpus, share="auto").shared
    monkeypatch.setattr(multidevice, "SHARE", "never")
    assert not multidevice.pool_plan(gpus).shared
    with pytest.raises(DeviceError, match="no healthy device"):
        multidevice.pool_plan(cpus, exclude=cpus)


# ------------------------------------------------------------------------------ identity


@pytest.mark.parametrize("method", METHODS)
def test_one_device_and_two_sub_devices_give_the_same_bytes(
        forced: None, method: str, one: list[Device], two: list[Device],
        reference: dict[str, BuildResult]) -> None:
    options = BuildOptions(method=method)
    ref = reference[method]
    assert ref.stats["devices_used"] == 1 and ref.stats["shared_tasks"] >= 20
    shared = engine.build(MESH, options, devices=two)
    assert shared.stats["devices_used"] == 2, "the pool of two did not split the work"
    assert shared.stats["shared_tasks"] == ref.stats["shared_tasks"]
    assert shared.stats["device_failures"] == []
    assert_same_arrays(shared, ref)
    check_tree(shared, MESH, options)

    # The same decisions as one device building the whole tree (only the node order differs).
    single = engine.build(MESH, options, device=one[0])
    assert "shared_tasks" not in single.stats
    assert relative(shared.stats["sah_cost"], single.stats["sah_cost"]) <= 1e-9
    for key in ("node_count", "leaf_count", "max_depth", "leaf_size_histogram"):
        assert shared.stats[key] == single.stats[key], key
    assert np.array_equal(np.sort(shared.count[shared.left < 0]),
                          np.sort(single.count[single.left < 0]))
    assert shared.stats["sah_cost_relative_error"] < 1e-4  # device sums of the stitched tree
    assert "forced" in shared.stats["pool_policy"]


def test_other_options_and_a_mesh_just_below_the_threshold(
        forced: None, one: list[Device], two: list[Device]) -> None:
    options = BuildOptions(bins=8, max_leaf_size=4, c_trav=1.5, subtree_threshold=64)
    a = engine.build(MESH, options, devices=one)
    b = engine.build(MESH, options, devices=two)
    assert_same_arrays(a, b)
    check_tree(b, MESH, options)
    # One triangle below the threshold is not shared: the pool's first device builds it.
    below = MESH[:SHARED_MIN - 1]
    pooled = engine.build(below, BuildOptions(), devices=two)
    assert "shared_tasks" not in pooled.stats
    assert_same_arrays(pooled, engine.build(below, BuildOptions(), device=two[0]))


_POCL_SCRIPT = r"""
import json, sys
import numpy as np
from clbvh.service import engine
from clbvh.service.engine import multidevice
from clbvh.service.engine.device import select_devices
from clbvh.service.engine.options import BuildOptions

mesh, out, shared_min, divisor = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
multidevice.SHARED_MIN_TRIANGLES, multidevice.TASK_DIVISOR = shared_min, divisor
triangles = np.load(mesh)
devices = select_devices("all")
arrays, stats = {}, {}
for share in ("always", "auto"):
    multidevice.SHARE = share
    for method in ("binned", "sweep"):
        result = engine.build(triangles, BuildOptions(method=method), devices=devices)
        arrays.update({f"{share}.{method}.{k}": v for k, v in result.arrays().items()})
        stats[f"{share}.{method}"] = {k: result.stats.get(k) for k in (
            "devices_used", "shared_tasks", "sah_cost", "pool_device")}
np.savez(out, **arrays)
print(json.dumps({"devices": [d.describe() for d in devices], "stats": stats}))
"""


@pytest.mark.parametrize("count", [2, 4])
def test_pocl_pthread_devices_in_a_subprocess_give_the_same_bytes(
        count: int, tmp_path: Path, reference: dict[str, BuildResult],
        whole: dict[str, BuildResult]) -> None:
    """Forced sharing over 2 or 4 pthread devices gives the 1-device shared bytes; the policy
    builds on the first device alone (all have every core), with the one-device bytes."""
    mesh = tmp_path / "mesh.npy"
    np.save(mesh, MESH)
    out = tmp_path / f"pthread{count}.npz"
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLBVH_")}
    env["POCL_DEVICES"] = " ".join(["pthread"] * count)
    done = subprocess.run([sys.executable, "-c", _POCL_SCRIPT, str(mesh), str(out),
                           str(SHARED_MIN), str(DIVISOR)], env=env, capture_output=True,
                          text=True, timeout=240, stdin=subprocess.DEVNULL)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert len(report["devices"]) == count
    assert not any(d["sub_device"] for d in report["devices"])
    with np.load(out) as data:
        for method in METHODS:
            forced = report["stats"][f"always.{method}"]
            assert forced["devices_used"] == count
            arrays = {name: data[f"always.{method}.{name}"] for name in ARRAY_NAMES}
            assert_same_arrays(arrays, reference[method])
            assert forced["sah_cost"] == reference[method].stats["sah_cost"]
            policy = report["stats"][f"auto.{method}"]
            assert policy["devices_used"] == 1 and policy["shared_tasks"] is None
            assert policy["pool_device"] == 0
            arrays = {name: data[f"auto.{method}.{name}"] for name in ARRAY_NAMES}
            assert_same_arrays(arrays, whole[method])


@pytest.mark.corpus
@pytest.mark.slow
def test_corpus_mesh_over_the_real_threshold(corpus: Path, one: list[Device],
                                             two: list[Device],
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    path = corpus / "igea.ply"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    tri = load_corpus_triangles(path)
    assert tri.shape[0] >= multidevice.SHARED_MIN_TRIANGLES == 262_144
    options = BuildOptions()
    monkeypatch.setattr(multidevice, "SHARE", "always")
    a = engine.build(tri, options, devices=one)
    b = engine.build(tri, options, devices=two)
    assert a.stats["shared_tasks"] >= 30 and b.stats["devices_used"] == 2
    assert_same_arrays(a, b)
    check_tree(b, tri, options)
    single = engine.build(tri, options, device=one[0])
    assert relative(b.stats["sah_cost"], single.stats["sah_cost"]) <= 1e-9
    assert b.stats["node_count"] == single.stats["node_count"]
    monkeypatch.setattr(multidevice, "SHARE", "auto")
    policy = engine.build(tri, options, devices=two)
    assert policy.stats["pool_device"] == PARENT_INDEX
    assert_same_arrays(policy, single)


# ------------------------------------------------------------------------------ tasks


def test_assign_tasks_hand_example_and_edge_cases() -> None:
    # Longest first, each to the least-loaded device, ties to the lowest index.
    assert multidevice.assign_tasks(np.array([5, 5, 5, 5]), 2) == [[0, 2], [1, 3]]
    assert multidevice.assign_tasks(np.array([1, 9, 4, 4]), 2) == [[1], [0, 2, 3]]
    assert multidevice.assign_tasks(np.array([3, 1]), 4) == [[0], [1], [], []]
    assert multidevice.assign_tasks(np.array([2, 7, 1]), 1) == [[0, 1, 2]]
    assert multidevice.assign_tasks(np.array([], dtype=np.int64), 2) == [[], []]


@pytest.mark.parametrize("n_devices", [2, 3, 4, 8])
def test_assign_tasks_balances_and_is_deterministic(n_devices: int) -> None:
    rng = np.random.default_rng(n_devices)
    counts = rng.integers(1, 5000, size=64)
    groups = multidevice.assign_tasks(counts, n_devices)
    assert groups == multidevice.assign_tasks(counts.copy(), n_devices)
    assert sorted(k for g in groups for k in g) == list(range(64)), "each task exactly once"
    assert all(g == sorted(g) for g in groups), "a device's tasks in task order"
    loads = np.array([counts[g].sum() for g in groups])
    # Greedy longest-first: the spread is at most one task, the largest at most 4/3 of
    # the best possible (bounded below by the mean and the largest task).
    assert loads.max() - loads.min() <= counts.max()
    assert loads.max() <= 4 / 3 * max(counts.sum() / n_devices, counts.max())


def test_share_threshold_gives_tens_of_tasks(forced: None,
                                            reference: dict[str, BuildResult]) -> None:
    n_tasks = reference["binned"].stats["shared_tasks"]
    threshold = multidevice.share_threshold(MESH.shape[0], BuildOptions())
    assert threshold == MESH.shape[0] // DIVISOR
    assert 20 <= n_tasks <= 4 * DIVISOR


# ------------------------------------------------------------------------------ failures


class _Failing:
    """Patches ``multidevice.DeviceBuild`` and ``multidevice.build_on_device`` so that builds
    on ``victims`` raise DeviceError in the given phase ("top": the top levels, "forest": a
    forest share, "whole": the policy's unshared build, "any")."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, victims: list[Device],
                 phase: str) -> None:
        self.calls: list[tuple[int, str]] = []
        real = multidevice.DeviceBuild
        real_whole = multidevice.build_on_device
        failing = self

        def whole_build(triangles: Any, options: Any, device: Device, *args: Any) -> Any:
            failing.calls.append((device.index, "whole"))
            if any(device is v for v in victims) and phase in ("whole", "any"):
                raise DeviceError("simulated: CL_OUT_OF_RESOURCES", device=device.name)
            return real_whole(triangles, options, device, *args)

        class FailingBuild(real):  # type: ignore[misc, valid-type]
            def run_levels(self, *args: Any, **kwargs: Any) -> None:
                kind = "top" if self.forest is None else "forest"
                failing.calls.append((self.device.index, kind))
                if any(self.device is v for v in victims) and phase in (kind, "any"):
                    raise DeviceError("simulated: CL_OUT_OF_RESOURCES", device=self.device.name)
                super().run_levels(*args, **kwargs)

        monkeypatch.setattr(multidevice, "DeviceBuild", FailingBuild)
        monkeypatch.setattr(multidevice, "build_on_device", whole_build)


@pytest.mark.parametrize(("victim", "phase"), [(1, "forest"), (0, "forest"), (0, "top")])
def test_a_failed_device_is_retried_inside_the_shared_build(
        forced: None, monkeypatch: pytest.MonkeyPatch, two: list[Device],
        reference: dict[str, BuildResult], victim: int, phase: str,
        caplog: pytest.LogCaptureFixture) -> None:
    failing = _Failing(monkeypatch, [two[victim]], phase)
    result = engine.build(MESH, BuildOptions(), devices=two)
    assert_same_arrays(result, reference["binned"])
    check_tree(result, MESH, BuildOptions())
    survivor = two[1 - victim]
    assert [(f["index"], f["phase"]) for f in result.stats["device_failures"]] == [
        (victim, phase)]
    assert "CL_OUT_OF_RESOURCES" in result.stats["device_failures"][0]["error"]
    assert (victim, phase) in failing.calls
    # The failed share ran again on the survivor.
    assert failing.calls.count((survivor.index, phase)) >= 1 + (phase == "forest")
    assert any(f"failed in the {phase} phase" in r.getMessage() for r in caplog.records)
    # The engine reports, the caller takes the device out: a pool of the survivor gives
    # the same bytes.
    again = engine.build(MESH, BuildOptions(), devices=[survivor])
    assert again.stats["device_failures"] == [] and again.stats["devices_used"] == 1
    assert_same_arrays(again, reference["binned"])


def test_a_program_build_error_on_a_fresh_device(forced: None, monkeypatch: pytest.MonkeyPatch,
                                                reference: dict[str, BuildResult]) -> None:
    fresh = select_devices("2")  # never compiled: the first build compiles its programs

    def broken(source_name: str, options: str = "") -> object:
        raise DeviceError(f"OpenCL program {source_name} failed to build: simulated",
                          device=fresh[1].name)

    monkeypatch.setattr(fresh[1], "program", broken)
    result = engine.build(MESH, BuildOptions(method="sweep"), devices=fresh)
    assert_same_arrays(result, reference["sweep"])
    assert [(f["index"], f["phase"]) for f in result.stats["device_failures"]] == [
        (1, "forest")]


def test_no_device_left_is_a_device_error(forced: None, monkeypatch: pytest.MonkeyPatch,
                                          two: list[Device]) -> None:
    _Failing(monkeypatch, list(two), "forest")
    with pytest.raises(DeviceError, match="no healthy device left") as caught:
        engine.build(MESH, BuildOptions(), devices=two)
    assert sorted(f["index"] for f in caught.value.details["failures"]) == [0, 1]
    with pytest.raises(DeviceError, match="no healthy device"):
        engine.build(MESH, BuildOptions(), devices=two, exclude=two)


def test_the_policy_fails_over_from_the_parent_to_the_sub_devices(
        shrunk: None, monkeypatch: pytest.MonkeyPatch, two: list[Device],
        whole: dict[str, BuildResult], caplog: pytest.LogCaptureFixture) -> None:
    parent = two[0].parent
    failing = _Failing(monkeypatch, [parent, two[0]], "whole")
    result = engine.build(MESH, BuildOptions(), devices=two)
    assert_same_arrays(result, whole["binned"])
    assert failing.calls == [(PARENT_INDEX, "whole"), (0, "whole"), (1, "whole")]
    assert [(f["index"], f["phase"]) for f in result.stats["device_failures"]] == [
        (PARENT_INDEX, "whole"), (0, "whole")]
    assert result.stats["pool_device"] == 1
    assert any("failed in the whole phase" in r.getMessage() for r in caplog.records)
    # Without the reported devices (the caller's rotation) the next build goes straight to
    # the survivor; with none left it is a DeviceError that names them.
    failing.calls.clear()
    again = engine.build(MESH, BuildOptions(), devices=[two[1]], exclude=[parent])
    assert failing.calls == [(1, "whole")] and again.stats["device_failures"] == []
    assert_same_arrays(again, whole["binned"])
    _Failing(monkeypatch, [two[1]], "whole")
    with pytest.raises(DeviceError, match="no healthy device left for the whole phase") as caught:
        engine.build(MESH, BuildOptions(), devices=[two[1]], exclude=[parent])
    assert [f["index"] for f in caught.value.details["failures"]] == [1]


def test_a_parent_that_cannot_build_a_program_leaves_its_sub_devices_serving(
        shrunk: None, monkeypatch: pytest.MonkeyPatch, one: list[Device],
        whole: dict[str, BuildResult], caplog: pytest.LogCaptureFixture) -> None:
    fresh = select_devices("2")  # never compiled: the first build compiles the programs
    parent = fresh[0].parent

    def broken(source_name: str, options: str = "") -> object:
        raise DeviceError(f"OpenCL program {source_name} failed to build: simulated",
                          device=parent.name)

    monkeypatch.setattr(parent, "program", broken)
    small = random_soup(2000, seed=3)
    assert_same_arrays(engine.build(small, BuildOptions(), fresh[0]),
                       engine.build(small, BuildOptions(), one[0]))
    assert any("parent of sub-device 0" in r.getMessage() for r in caplog.records)
    # A pool build that picks the parent fails over to a sub-device and reports it ...
    result = engine.build(MESH, BuildOptions(), devices=fresh)
    assert result.stats["pool_device"] == 0
    assert [f["index"] for f in result.stats["device_failures"]] == [PARENT_INDEX]
    assert_same_arrays(result, whole["binned"])
    # ... and once the caller excludes it, the pool goes to the sub-device at once.
    result = engine.build(MESH, BuildOptions(), devices=fresh, exclude=[parent])
    assert result.stats["pool_device"] == 0 and result.stats["device_failures"] == []
    assert_same_arrays(result, whole["binned"])


def test_sub_devices_compile_their_programs_for_the_parent_too() -> None:
    fresh = select_devices("2")
    parent = fresh[0].parent
    assert parent._programs == {}
    engine.build(random_soup(2000, seed=4), BuildOptions(bins=8), fresh[1])
    assert set(parent._programs) == set(fresh[1]._programs) != set()
    assert fresh[0]._programs == {}


# ------------------------------------------------------------------------------ scheduler


class Recorder:
    """``engine.build`` that records where each build ran and how busy the devices were."""

    def __init__(self) -> None:
        #: The scheduler whose ``in_flight`` is recorded (set once it exists).
        self.scheduler: Any = None
        self.calls: list[dict[str, Any]] = []
        self.active: collections.Counter[int] = collections.Counter()
        self.peak: collections.Counter[int] = collections.Counter()
        self._lock = threading.Lock()

    def __call__(self, triangles: Any, options: BuildOptions, device: Device,
                 cancel: threading.Event | None = None,
                 devices: list[Device] | None = None) -> BuildResult:
        used = list(devices) if devices else [device]
        with self._lock:
            self.calls.append({"device": device.index, "pool": [d.index for d in used],
                               "in_flight": [self.scheduler.in_flight(d) for d in used],
                               "triangles": len(getattr(triangles, "array", triangles))})
            for d in used:
                self.active[d.index] += 1
                self.peak[d.index] = max(self.peak[d.index], self.active[d.index])
        try:
            return engine.build(triangles, options, device, cancel=cancel, devices=devices)
        finally:
            with self._lock:
                for d in used:
                    self.active[d.index] -= 1


def _run(coroutine: Any, timeout: float = 90.0) -> Any:
    return asyncio.run(asyncio.wait_for(coroutine, timeout))


def test_scheduler_least_loaded_small_builds_and_shared_large_ones(
        forced: None, two: list[Device], reference: dict[str, BuildResult]) -> None:
    from clbvh.service.http.metrics import Metrics
    from clbvh.service.http.scheduler import Scheduler

    small = random_soup(3000, seed=11)
    small_ref = engine.build(small, BuildOptions(), device=two[0])
    recorder, metrics = Recorder(), Metrics()
    scheduler = recorder.scheduler = Scheduler(two, queue_size=8, metrics=metrics,
                                               build=recorder)
    scheduler.start()

    async def scenario() -> None:
        # Four small builds at once: two per device (least loaded, ties to the lowest).
        results = await asyncio.gather(*(scheduler.submit(small) for _ in range(4)))
        for result in results:
            assert_same_arrays(result, small_ref)
        assert sorted(c["device"] for c in recorder.calls) == [0, 0, 1, 1]
        assert all(len(c["pool"]) == 1 for c in recorder.calls)
        recorder.calls.clear()

        # A large one uses both devices, counted in both devices' in_flight.
        result = await scheduler.submit(MESH)
        assert_same_arrays(result, reference["binned"])
        assert recorder.calls == [{"device": 0, "pool": [0, 1], "in_flight": [1, 1],
                                   "triangles": MESH.shape[0]}]
        assert result.stats["devices_used"] == 2
        assert [scheduler.in_flight(d) for d in two] == [0, 0]
        assert metrics.shared_builds._value.get() == 1
        recorder.calls.clear()

        # Mixed: small, large, small at once. The large build never shares a device with a
        # small one (each device runs one build at a time).
        mixed = await asyncio.gather(scheduler.submit(small), scheduler.submit(MESH),
                                     scheduler.submit(small), scheduler.submit(small))
        assert_same_arrays(mixed[1], reference["binned"])
        for result in (mixed[0], mixed[2], mixed[3]):
            assert_same_arrays(result, small_ref)
        assert recorder.peak[0] == 1 and recorder.peak[1] == 1
        assert sorted(len(c["pool"]) for c in recorder.calls) == [1, 1, 1, 2]
        assert [scheduler.in_flight(d) for d in two] == [0, 0] and scheduler.pending == 0

    try:
        _run(scenario())
    finally:
        scheduler.close()


def test_scheduler_takes_a_device_failed_in_a_shared_build_out_of_rotation(
        forced: None, monkeypatch: pytest.MonkeyPatch, two: list[Device],
        reference: dict[str, BuildResult]) -> None:
    from clbvh.service.http.metrics import Metrics
    from clbvh.service.http.scheduler import Scheduler

    _Failing(monkeypatch, [two[1]], "forest")
    recorder, metrics = Recorder(), Metrics()
    scheduler = recorder.scheduler = Scheduler(two, queue_size=8, metrics=metrics,
                                               build=recorder)
    scheduler.start()

    async def scenario() -> None:
        result = await scheduler.submit(MESH)
        assert_same_arrays(result, reference["binned"])
        assert not scheduler.is_healthy(two[1]) and scheduler.healthy_devices() == [two[0]]
        assert metrics.device_failures.labels("1")._value.get() == 1
        assert metrics.device_healthy.labels("1")._value.get() == 0
        assert metrics.retries.labels("shared")._value.get() == 1
        # Everything after goes to device 0; a large mesh is still shared (a pool of one).
        after = await asyncio.gather(scheduler.submit(random_soup(500)),
                                     scheduler.submit(MESH))
        assert_same_arrays(after[1], reference["binned"])
        assert [c["pool"] for c in recorder.calls[1:]] == [[0], [0]]
        assert scheduler.ready

    try:
        _run(scenario())
    finally:
        scheduler.close()


def test_a_scheduler_of_one_cpu_device_builds_large_meshes_unshared(
        shrunk: None, one: list[Device]) -> None:
    """A large mesh goes to the pool path with a pool of one (as with more devices), and
    the policy builds it unshared on a CPU device: the one-device bytes."""
    from clbvh.service.http.scheduler import Scheduler

    recorder = Recorder()
    scheduler = recorder.scheduler = Scheduler(one, build=recorder)
    scheduler.start()
    try:
        result = _run(scheduler.submit(MESH))
    finally:
        scheduler.close()
    assert recorder.calls[0]["pool"] == [0] and "shared_tasks" not in result.stats
    assert "cores" in result.stats["pool_policy"], result.stats["pool_policy"]
    assert_same_arrays(result, engine.build(MESH, BuildOptions(), device=one[0]))


def test_schedulers_of_one_device_and_two_sub_devices_give_the_same_bytes(
        shrunk: None, one: list[Device], two: list[Device],
        whole: dict[str, BuildResult]) -> None:
    """The policy inside the service: the sub-devices' scheduler holds both for a large mesh
    and their parent builds it, with the one-device scheduler's bytes."""
    from clbvh.service.http.scheduler import Scheduler

    results, calls = [], []
    for devices in (one, two):
        recorder = Recorder()
        scheduler = recorder.scheduler = Scheduler(devices, build=recorder)
        scheduler.start()
        try:
            results.append(_run(scheduler.submit(MESH)))
        finally:
            scheduler.close()
        calls.append(recorder.calls)
    assert [c["pool"] for c in calls[0]] == [[0]] and [c["pool"] for c in calls[1]] == [[0, 1]]
    assert calls[1][0]["in_flight"] == [1, 1]  # both sub-devices held while the parent builds
    assert results[1].stats["pool_device"] == PARENT_INDEX
    for result in results:
        assert_same_arrays(result, whole["binned"])


# ------------------------------------------------------------------------------ service


def _metric_values(text: str) -> dict[tuple[str, tuple], float]:
    values = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            values[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
    return values


def test_service_survives_a_device_failure_in_a_shared_build(
        forced: None, monkeypatch: pytest.MonkeyPatch,
        reference: dict[str, BuildResult]) -> None:
    """The app in-process with real sub-devices: a large build whose device 1 fails still
    answers 200 with the same bytes; /v1/devices, /metrics, /health and /ready say so."""
    from clbvh.client.wire import decode
    from clbvh.service.http.app import create_app
    from clbvh.service.http.settings import Settings

    devices = select_devices("2")
    app = create_app(Settings(log_level="warning"), devices=devices)
    state = app.state.service
    state.start()  # what the lifespan does; the workers warm up in the background

    async def scenario() -> None:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test",
                                     timeout=60) as http:
            deadline = time.monotonic() + 60
            while (await http.get("/ready")).status_code != 200:
                assert time.monotonic() < deadline, "not ready in 60 s"
                await asyncio.sleep(0.1)
            listed = (await http.get("/v1/devices")).json()
            assert [(d["index"], d["compute_units"], d["sub_device"], d["in_flight"],
                     d["healthy"]) for d in listed] == [(0, 1, True, 0, True),
                                                        (1, 1, True, 0, True)]
            assert all(d["name"] == devices[0].name for d in listed)

            _Failing(monkeypatch, [devices[1]], "forest")
            response = await http.post("/v1/bvh", content=MESH.tobytes(),
                                       headers={"Content-Type": RAW})
            assert response.status_code == 200, response.text
            arrays, stats = decode(response.content)
            assert_same_arrays(arrays, reference["binned"])
            assert stats["devices_used"] == 2 and stats["device_failures"][0]["index"] == 1

            listed = (await http.get("/v1/devices")).json()
            assert [(d["healthy"], d["in_flight"]) for d in listed] == [(True, 0), (False, 0)]
            values = _metric_values((await http.get("/metrics")).text)
            assert values[("clbvh_device_failures_total", (("device", "1"),))] == 1
            assert ("clbvh_device_failures_total", (("device", "0"),)) not in values
            assert values[("clbvh_device_healthy", (("device", "1"),))] == 0
            assert values[("clbvh_shared_builds_total", ())] == 1
            assert (await http.get("/health")).json() == {"status": "ok"}
            ready = await http.get("/ready")
            assert ready.status_code == 200 and ready.json()["devices"] == 1
            # Still serving, large and small.
            again = await http.post("/v1/bvh", content=MESH.tobytes(),
                                    headers={"Content-Type": RAW})
            assert again.status_code == 200
            assert_same_arrays(decode(again.content)[0], reference["binned"])
            small = await http.post("/v1/bvh?stats_only=true",
                                    content=random_soup(100).tobytes(),
                                    headers={"Content-Type": RAW})
            assert small.status_code == 200 and small.json()["triangles"] == 100

    try:
        _run(scenario(), timeout=120)
    finally:
        state.stop()


# ------------------------------------------------------------------------------ CLI


def test_cli_devices_lists_two_sub_devices() -> None:
    done = subprocess.run([sys.executable, "-m", "clbvh.service.cli", "devices", "--devices",
                           "2", "--json"], capture_output=True, text=True, timeout=60,
                          stdin=subprocess.DEVNULL)
    assert done.returncode == 0, done.stderr
    rows = json.loads(done.stdout)
    assert [(r["index"], r["sub_device"], r["compute_units"]) for r in rows] == [
        (0, True, 1), (1, True, 1)]
    assert set(rows[0]) == {"index", "name", "compute_units", "sub_device"}
    assert rows[0]["name"] and rows[0]["name"] == rows[1]["name"]


def test_cli_build_with_a_device_pool(shrunk: None, tmp_path: Path,
                                      monkeypatch: pytest.MonkeyPatch,
                                      capsys: pytest.CaptureFixture[str],
                                      reference: dict[str, BuildResult],
                                      whole: dict[str, BuildResult]) -> None:
    from clbvh.service import cli

    mesh = tmp_path / "mesh.npy"
    np.save(mesh, MESH)
    out = tmp_path / "tree.npz"
    assert cli.main(["build", str(mesh), "--devices", "2", "-o", str(out), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["devices_used"] == 1 and stats["pool_device"] == PARENT_INDEX
    with np.load(out) as data:
        assert_same_arrays(data, whole["binned"])
    monkeypatch.setenv("CLBVH_SHARE", "always")
    assert cli.main(["build", str(mesh), "--devices", "2", "-o", str(out), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["devices_used"] == 2 and stats["triangles"] == MESH.shape[0]
    with np.load(out) as data:
        assert_same_arrays(data, reference["binned"])
    # Text summary names the devices used.
    assert cli.main(["build", str(mesh), "--devices", "2", "--method", "sweep"]) == 0
    assert "devices used: 2" in capsys.readouterr().out
    # A bad spec is a user error (exit 2, one line).
    assert cli.main(["build", str(mesh), "--devices", "0,0"]) == 2
    assert "bad device list" in capsys.readouterr().err
