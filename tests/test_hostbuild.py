"""The host port of the subtree kernel gives the device's bytes, and tiny meshes use it."""

from __future__ import annotations

import numpy as np
import pytest
from clbvh.service.engine import build
from clbvh.service.engine.builder import build_on_device
from clbvh.service.engine.device import default_device
from clbvh.service.engine.hostbuild import HOST_MAX_TRIANGLES, build_on_host
from clbvh.service.engine.options import BuildOptions
from conftest import flat_grid, random_soup, sphere_triangles
from invariants import assert_same_arrays, check_tree

OPTIONS = [BuildOptions(), BuildOptions(bins=4, adaptive_bins=False, max_leaf_size=3),
           BuildOptions(c_trav=2.0, bins=32), BuildOptions(max_leaf_size=1)]


def _meshes() -> list[tuple[str, np.ndarray]]:
    rng = np.random.default_rng(11)
    cases = [("one", random_soup(1)), ("two", random_soup(2, seed=1)),
             ("sphere", sphere_triangles(1)), ("grid", flat_grid(6)),
             ("coincident", np.repeat(random_soup(1, seed=3), 40, axis=0)),
             ("needles", random_soup(90, seed=4) * np.array([1, 1e-4, 1e-4], np.float32))]
    cases += [(f"soup{n}", random_soup(n, seed=n, size=float(rng.choice([1e-3, 0.05, 0.3]))))
              for n in rng.integers(3, 257, size=8)]
    return cases


@pytest.mark.parametrize("options", OPTIONS, ids=lambda o: f"bins{o.bins}-leaf{o.max_leaf_size}")
@pytest.mark.parametrize(("name", "tri"), _meshes(), ids=[m[0] for m in _meshes()])
def test_host_port_matches_device_bytes(name: str, tri: np.ndarray,
                                        options: BuildOptions) -> None:
    device = build_on_device(tri, options, default_device())
    host = build_on_host(tri, options)
    assert_same_arrays(device, host)
    assert host.stats["device_sums"] == device.stats["device_sums"]
    check_tree(host, tri, options)


def test_engine_builds_tiny_meshes_on_the_host() -> None:
    small = build(random_soup(HOST_MAX_TRIANGLES))
    assert small.stats["device"].startswith("host")
    assert small.stats["sah_cost_relative_error"] < 1e-5
    big = build(random_soup(HOST_MAX_TRIANGLES + 1))
    assert not big.stats["device"].startswith("host")
    sweep = build(random_soup(4), BuildOptions(method="sweep"))
    assert not sweep.stats["device"].startswith("host")
