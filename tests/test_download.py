"""The download (``service/engine/download.py``, ``kernels/download.cl``): on the host's
memory the kernels write the returned arrays in place; off it, the copies give the same
bytes."""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import pytest
from clbvh.client.memory import host_array
from clbvh.service.engine import batch, builder
from clbvh.service.engine.builder import CHUNK, DeviceBuild, kernels_for
from clbvh.service.engine.device import Device, default_device
from clbvh.service.engine.options import BuildOptions
from conftest import random_soup
from invariants import assert_same_arrays, check_tree

#: Large enough for pooled buffers, several levels and a few hundred small subtrees.
MESH = random_soup(40_000, seed=11)
OPTIONS = [BuildOptions(), BuildOptions(method="sweep"), BuildOptions(subtree_threshold=0),
           BuildOptions(max_leaf_size=1, subtree_threshold=4096)]


@pytest.fixture(scope="module")
def device() -> Device:
    return default_device()


@pytest.mark.parametrize("n", [1000, 3 * (1 << 18) + 5])
def test_a_kernel_writes_a_host_array_in_place(device: Device, n: int) -> None:
    """A USE_HOST_PTR buffer over a ``host_array`` (pooled mapping, or numpy's own memory
    when small) is that memory: what a kernel writes is there when the queue is done, with
    no map or copy (PoCL makes no hidden copy)."""
    array = host_array((n,), np.int32)
    array[:] = -1
    wrapped = cl.Buffer(device.context, cl.mem_flags.READ_WRITE | cl.mem_flags.USE_HOST_PTR,
                        hostbuf=array)
    kernels_for(device, 16).identity_order(device.queue, (n + CHUNK - 1) // CHUNK,
                                           n_tri=n, order=wrapped)
    device.queue.finish()
    assert np.array_equal(array, np.arange(n, dtype=np.int32))


def test_the_build_returns_the_arrays_its_kernels_wrote(device: Device) -> None:
    """On a CPU device the returned arrays are the ones under the download kernels' buffers
    and under idx: nothing was copied into them afterwards."""
    with DeviceBuild(MESH, BuildOptions(), device) as build:
        build.run_levels(builder.level_method(build, MESH), None)
        result = build.finish()
        buffers = build.outputs.buffers
        under = {name: host_pointer(buffers[name])
                 for name in ("out_min", "out_max", "out_left", "out_count", "out_depth")}
        idx_ptr = host_pointer(build.idx)
    assert result.stats["small_subtrees"] > 100
    assert under == {"out_min": result.node_min.ctypes.data,
                     "out_max": result.node_max.ctypes.data,
                     "out_left": result.left.ctypes.data, "out_count": result.count.ctypes.data,
                     "out_depth": result.depth.ctypes.data}
    assert idx_ptr == result.prim_index.ctypes.data
    assert build.outputs is None  # the wrappers go with the build, not with a collection


def host_pointer(buffer: cl.Buffer) -> int:
    return int(buffer.get_host_array((1,), np.uint8).ctypes.data)


@pytest.mark.parametrize("options", OPTIONS, ids=lambda o: f"{o.method}-{o.subtree_threshold}"
                         f"-{o.max_leaf_size}")
def test_a_device_off_the_host_memory_gives_the_same_bytes(
        device: Device, options: BuildOptions, monkeypatch: pytest.MonkeyPatch) -> None:
    """With ``host_cores`` false the build uploads, writes device buffers and copies them
    home: the same arrays, depths and device sums as the in-place download."""
    in_place = builder.build_on_device(MESH, options, device)
    monkeypatch.setattr(Device, "host_cores", property(lambda self: False))
    copied = builder.build_on_device(MESH, options, device)
    assert_same_arrays(copied, in_place)
    assert np.array_equal(copied.depth, in_place.depth)
    assert copied.stats["device_sums"] == in_place.stats["device_sums"]
    check_tree(copied, MESH, options)
    meshes = [MESH[:3000], MESH[3000:9000], MESH[9000:10000]]
    forest = batch.build_batch_on_device(meshes, options, device)
    monkeypatch.undo()
    for off, on in zip(forest, batch.build_batch_on_device(meshes, options, device),
                       strict=True):
        assert_same_arrays(off, on)
        assert off.stats["device_sums"] == on.stats["device_sums"]
