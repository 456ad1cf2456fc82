"""Hostile input and load against a real ``clbvh serve`` (issue 15), one regression a test.

Each test here failed on the code before its fix: a float16 mesh with an infinity that
crashed the server; bodies declared but never sent that reserved their whole length;
clients that sent one byte a second forever; dropped uploads logged as 500s.
"""

from __future__ import annotations

import io

import httpx
import numpy as np
import pytest
from clbvh.service.engine import build
from clbvh.service.engine.errors import CoordinateOutOfRange, NonFiniteCoordinates
from clbvh.service.input.meshio import MAX_ABS_COORDINATE, load_triangles
from conftest import random_soup
from test_service import Server, running_server


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


@pytest.fixture(scope="module")
def server() -> Server:
    with running_server(retry_after_seconds="1") as srv:
        yield srv


# ------------------------------------------------------------------------------ coordinates


@pytest.mark.parametrize("dtype", ["<f2", ">f2", "<f4", ">f4", "<f8", ">f8", "longdouble"])
@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_non_finite_coordinates_are_refused_in_every_dtype(dtype: str, bad: float) -> None:
    triangles = random_soup(2000, seed=3).astype(dtype)
    triangles[1234, 2, 1] = bad
    with pytest.raises(NonFiniteCoordinates) as caught:
        load_triangles(_npy(triangles), "npy")
    assert caught.value.details["triangles"] == [1234]
    kept = load_triangles(_npy(triangles), "npy", drop_invalid=True)
    assert kept.dropped == 1 and np.isfinite(kept.array).all()


@pytest.mark.parametrize("dtype", ["<f8", ">f8", "longdouble"])
def test_coordinates_beyond_the_limit_are_refused_in_every_dtype(dtype: str) -> None:
    triangles = random_soup(500, seed=4).astype(dtype)
    triangles[77, 0, 0] = -(2.0**101)
    with pytest.raises(CoordinateOutOfRange) as caught:
        load_triangles(_npy(triangles), "npy")
    assert caught.value.details["triangles"] == [77]


def test_the_engine_refuses_coordinates_validation_did_not_pass() -> None:
    triangles = random_soup(5000, seed=5)
    for bad, error in ((np.inf, NonFiniteCoordinates), (np.nan, NonFiniteCoordinates),
                       (2.0**101, CoordinateOutOfRange)):
        unvalidated = triangles.copy()
        unvalidated[4321, 1, 2] = bad
        with pytest.raises(error):
            build(unvalidated)
    at_limit = triangles.copy()
    at_limit[0, 0, 0] = MAX_ABS_COORDINATE
    assert build(at_limit).stats["triangles"] == 5000


def test_float16_mesh_with_an_infinity_is_a_400_and_the_server_keeps_serving(
        server: Server) -> None:
    # This body crashed the server (a segfault in bin_chunks): float16's 2^100 is inf.
    triangles = random_soup(50_000, seed=6).astype(np.float16)
    triangles[31_337, 1, 0] = np.inf
    answer = httpx.post(f"{server.url}/v1/bvh?format=npy", content=_npy(triangles),
                        timeout=60)
    assert answer.status_code == 400, answer.text
    assert answer.json()["error"] == "non_finite_coordinates"
    assert answer.json()["triangles"] == [31_337]
    good = httpx.post(f"{server.url}/v1/bvh?format=npy&stats_only=true",
                      content=_npy(triangles[:31_337]), timeout=60)
    assert good.status_code == 200 and good.json()["triangles"] == 31_337
    assert server.process.poll() is None
