"""Every answer of the live service is in its own OpenAPI spec, and none is a 5xx.

schemathesis reads ``/openapi.json`` from a real ``clbvh serve`` on loopback and sends
generated requests (bounded examples per operation); a hook swaps in real small mesh bodies
(every format the spec lists, plus raw triangles for refits of a tree built here) for a
share of them, so that builds and refits succeed and their answers are checked too. The
checks: no 5xx, every status and content type documented, headers and bodies as documented.
"""

from __future__ import annotations

import io
from collections.abc import Iterator

import httpx
import numpy as np
import pytest
import schemathesis
import trimesh
from conftest import random_soup
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
)
from test_service import Server, running_server

#: Examples per API operation: enough to reach every parameter, bounded in time.
EXAMPLES = 30
TRIANGLES = random_soup(40, seed=21)


def _meshes() -> dict[str, bytes]:
    mesh = trimesh.Trimesh(TRIANGLES.reshape(-1, 3), np.arange(3 * len(TRIANGLES))
                           .reshape(-1, 3), process=False)
    npy = io.BytesIO()
    np.save(npy, TRIANGLES)
    return {"application/x-clbvh-triangles": TRIANGLES.tobytes(),
            "application/octet-stream": npy.getvalue(),
            "model/ply": mesh.export(file_type="ply"),
            "model/obj": mesh.export(file_type="obj").encode(),
            "model/stl": mesh.export(file_type="stl"),
            "model/gltf-binary": trimesh.Scene(mesh).export(file_type="glb")}


MESHES = _meshes()
#: A tree the live server built from ``TRIANGLES`` (the ``live`` fixture), for refits.
BUILT: dict[str, str | None] = {"tree_id": None}


@schemathesis.serializer(*MESHES)
def _as_bytes(context: object, value: object) -> bytes:
    """Bodies of the mesh media types go as they are (generated ones as bytes)."""
    if isinstance(value, bytes | bytearray):
        return bytes(value)
    return str(value).encode()


@schemathesis.hook("flatmap_case")
def _real_meshes(context: schemathesis.HookContext, case: schemathesis.Case):
    """Half the build and refit requests carry a real mesh of their media type (a refit:
    the triangles of the tree ``BUILT``, by its id)."""
    if case.method != "POST" or case.media_type not in MESHES:
        return st.just(case)
    real = MESHES[case.media_type]

    def with_mesh(_: object) -> schemathesis.Case:
        case.body = real
        if "tree_id" in case.path_parameters and BUILT["tree_id"]:
            case.path_parameters = {**case.path_parameters, "tree_id": BUILT["tree_id"]}
        return case

    return st.one_of(st.just(case), st.just(None).map(with_mesh))


@pytest.fixture(scope="module")
def live() -> Iterator[Server]:
    with running_server(retry_after_seconds="1", max_triangles="100000") as srv:
        built = httpx.post(f"{srv.url}/v1/bvh?format=raw&stats_only=true",
                           content=TRIANGLES.tobytes(), timeout=60)
        BUILT["tree_id"] = built.json()["tree_id"]
        yield srv


@pytest.fixture(scope="module")
def live_schema(live: Server) -> schemathesis.BaseSchema:
    return schemathesis.openapi.from_url(f"{live.url}/openapi.json")


def _operations() -> list[str]:
    """The operations of the app's spec (read from the app object: no server needed)."""
    from clbvh.service.http.app import create_app

    spec = create_app().openapi()
    return [f"{method.upper()} {path}" for path, methods in spec["paths"].items()
            for method in methods]


#: Every check but the status code's, which the test makes itself (below), naming the
#: documented ones.
CHECKS = [not_a_server_error, content_type_conformance, response_headers_conformance,
          response_schema_conformance]
@pytest.mark.slow
@pytest.mark.parametrize("label", _operations())
def test_every_answer_is_in_the_spec(live_schema: schemathesis.BaseSchema, label: str) -> None:
    operation = live_schema.find_operation_by_label(label)
    assert operation is not None, label
    method, path = label.split(" ", 1)
    documented = {str(code) for code in
                  live_schema.raw_schema["paths"][path][method.lower()]["responses"]}
    seen: set[int] = set()

    @given(case=operation.as_strategy())
    @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck),
              derandomize=True, database=None)
    def call(case: schemathesis.Case) -> None:
        response = case.call_and_validate(timeout=60, checks=CHECKS)
        status = response.status_code
        seen.add(status)
        assert str(status) in documented or "default" in documented, (
            f"{label} answered {status}, which its spec does not document "
            f"({sorted(documented)}): {response.text[:300]}")

    call()
    if method == "POST":  # the hook's real meshes were built (or refit)
        assert 200 in seen, f"{label}: no request succeeded; statuses {sorted(seen)}"
