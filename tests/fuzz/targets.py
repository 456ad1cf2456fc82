"""Fuzz targets: every parser a client's bytes reach, and the contract they all keep.

The contract: any input gives a result or one of the project's typed errors
(:data:`TYPED_ERRORS`), within the harness's time and memory bounds. Anything else
(an ``IndexError`` from numpy, a ``struct.error``, a ``RecursionError`` …) is a bug, and
the fuzzer reports it as a crash with its input.

Each target takes the fuzzer's bytes as they are; a target's seeds are in
``tests/fuzz/seeds/<target>/`` (written by ``tests/fuzz/make_seeds.py``).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from functools import cache
from typing import Any

import numpy as np
from clbvh.client import FormatError
from clbvh.client.wire import decode, decode_instanced
from clbvh.service.engine.errors import ClbvhError

#: What a parser may raise on bad input: the service's error tree and the client's.
TYPED_ERRORS: tuple[type[Exception], ...] = (ClbvhError, FormatError)

# trimesh logs every file it cannot read; the fuzzer hands it thousands a second.
logging.getLogger("trimesh").setLevel(logging.CRITICAL)

#: Bodies are parsed with this limit, as the service does (``CLBVH_MAX_TRIANGLES``): a
#: header that declares more is refused before anything is allocated.
MAX_TRIANGLES = 100_000

#: Formats with their own target (``mesh-<format>``); ``mesh-sniff`` gives no format.
MESH_FORMATS = ("ply", "obj", "stl", "off", "glb", "gltf", "npy", "raw")


def _mesh(fmt: str | None) -> Callable[[bytes], None]:
    def target(data: bytes) -> None:
        from clbvh.service.input.meshio import load_triangles

        triangles = load_triangles(data, fmt, max_triangles=MAX_TRIANGLES)
        array = triangles.array
        # What validation promises the engine (engine/coordinates.py).
        assert array.dtype == np.float32 and array.shape[1:] == (3, 3) and array.shape[0] > 0
        assert np.isfinite(array).all() and np.abs(array).max() <= 2.0**100
    return target


def scene(data: bytes) -> None:
    """glb/gltf bytes read as an instanced scene (``instancing=keep``'s path)."""
    from clbvh.service.input.scenes import scene_instances

    scene_instances(data, None, max_triangles=MAX_TRIANGLES)


def wire(data: bytes) -> None:
    """A bvh2 blob of either version (the version is in its header), with and without the
    checksum (without it, mutations reach the structure checks behind the CRC)."""
    for verify in (True, False):
        try:
            arrays, _stats = decode(data, verify_checksum=verify)
        except FormatError:
            continue
        assert arrays["node_min"].shape[0] == arrays["left"].shape[0]


def instanced(data: bytes) -> None:
    """A two-level "inst" container, with and without its checksums."""
    for verify in (True, False):
        try:
            decode_instanced(data, verify_checksum=verify)
        except FormatError:
            continue


@cache
def _refit_topology() -> Any:
    """A fixed stored tree to refit: 24 triangles built on the host."""
    from clbvh.service.engine import build
    from clbvh.service.engine.refit import Topology

    rng = np.random.default_rng(0)
    triangles = (rng.random((24, 1, 3)) + 0.1 * rng.standard_normal((24, 3, 3)))
    return Topology.of(build(triangles.astype(np.float32)), 24)


def refit(data: bytes) -> None:
    """A refit body as the service reads it: its length against the tree's, the raw
    triangles, then the refit (the numpy twin of the device's)."""
    from clbvh.client.protocol import RAW_TRIANGLE_BYTES
    from clbvh.service.engine.refit import TopologyMismatch, refit_numpy
    from clbvh.service.input.meshio import load_triangles

    topology = _refit_topology()
    if len(data) != RAW_TRIANGLE_BYTES * topology.triangle_count:
        raise TopologyMismatch("another triangle count", bytes=len(data))
    triangles = load_triangles(data, "raw", max_triangles=MAX_TRIANGLES)
    node_min, node_max = refit_numpy(topology, triangles.array)
    assert (node_min[0] <= node_max[0]).all()


def _selftest(data: bytes) -> None:
    """Breaks the contract on every input: the suite checks the harness reports it."""
    raise IndexError("not a typed error")


TARGETS: dict[str, Callable[[bytes], None]] = {
    **{f"mesh-{fmt}": _mesh(fmt) for fmt in MESH_FORMATS},
    "mesh-sniff": _mesh(None),
    "scene": scene,
    "wire": wire,
    "instanced": instanced,
    "refit": refit,
}
#: Targets run by ``--all`` and the suite (``_selftest`` is run on purpose only).
HIDDEN = {"_selftest": _selftest}


def check(target: Callable[[bytes], None], data: bytes) -> None:
    """Run ``target`` on ``data``: a typed error is a pass, anything else propagates."""
    with contextlib.suppress(TYPED_ERRORS):
        target(data)
