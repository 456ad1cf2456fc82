"""The programs module: kernels called with arguments by name, programs cached on disk."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from clbvh.service.engine.builder import kernels_for
from clbvh.service.engine.device import default_device
from clbvh.service.engine.programs import BUILD_SOURCES, kernels_of


def test_arguments_by_name_in_parameter_order_with_scalars_converted() -> None:
    kernel = kernels_for(default_device(), 16).gather_index
    assert kernel.parameters[:2] == ("n_level_nodes", "with_small")
    given = {name: object() for name in kernel.parameters[2:]}
    ordered = kernel.arguments({"with_small": True, "n_level_nodes": 7, **given})
    assert ordered[0] == 7 and ordered[0].dtype == np.int32
    assert ordered[1] == 1 and ordered[1].dtype == np.int32
    assert ordered[2:] == [given[name] for name in kernel.parameters[2:]]


def test_a_missing_or_unknown_argument_names_itself() -> None:
    kernel = kernels_for(default_device(), 16).allocate_children
    with pytest.raises(TypeError, match=r"missing \['node_left'\], unknown \['nodes_left'\]"):
        kernel.arguments({"level": 0, "node_mode": 0, "nodes_left": 0})


def test_a_named_launch_runs_the_kernel() -> None:
    """allocate_children numbers the children of the level's splitting nodes in order."""
    import pyopencl as cl

    device = default_device()
    mf = cl.mem_flags
    level = np.array([0, 4, 0, 0, 0, 0, 0, 0], np.int32)
    modes = np.array([4, 0, 2, 3], np.int32)  # split, leaf, median split, small
    bufs = [cl.Buffer(device.context, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=a)
            for a in (level, modes, np.zeros(4, np.int32))]
    kernels_for(device, 16).allocate_children(device.queue, 1, level=bufs[0],
                                              node_mode=bufs[1], node_left=bufs[2])
    left = np.empty(4, np.int32)
    cl.enqueue_copy(device.queue, left, bufs[2], is_blocking=True)
    assert left.tolist() == [4, -1, 6, -1]


def test_kernel_sets_are_made_once_per_device_and_options() -> None:
    device = default_device()
    assert kernels_for(device, 16) is kernels_for(device, 16)
    assert kernels_for(device, 16) is not kernels_for(device, 8)
    assert "build_subtrees" in kernels_of(device, BUILD_SOURCES, "-DBINS=16 -DCHUNK=1024 "
                                          "-DSAH_DEPTH_LIMIT=96 -DMAX_DEPTH=128 "
                                          "-cl-fp32-correctly-rounded-divide-sqrt")


_CHILD = """
import json, numpy as np
from clbvh.service.engine import build
from clbvh.service.engine.programs import compiled_programs
rng = np.random.default_rng(1)
result = build(rng.random((300, 3, 3), dtype=np.float32))
print(json.dumps({**compiled_programs, "nodes": int(result.node_count)}))
"""


def _child(cache: str) -> dict[str, int]:
    env = {**os.environ, "CLBVH_CACHE_DIR": cache}
    env.pop("POCL_CACHE_DIR", None)
    done = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True,
                          text=True, timeout=300, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_a_new_process_loads_the_programs_from_the_cache_dir(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    first = _child(str(cache))
    assert first["compiled"] >= 1
    assert any((cache / "pyopencl").iterdir()), "binaries written"
    assert (cache / "pocl").is_dir(), "PoCL's kernel cache beside them"
    second = _child(str(cache))
    assert second["compiled"] == 0 and second["loaded"] == first["compiled"]
    assert second["nodes"] == first["nodes"]


@pytest.mark.slow
def test_an_empty_cache_dir_turns_the_disk_caches_off(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    off = _child("")
    assert off["loaded"] == 0 and off["compiled"] >= 1
    assert not any(tmp_path.iterdir())
