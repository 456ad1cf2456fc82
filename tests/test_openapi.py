"""The OpenAPI spec describes the answers: every status a route answers is documented for
it, with the JSON error body and the headers that go with it (read from a live server's
``/openapi.json``), and a 405 names the allowed methods (RFC 9110)."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from clbvh.client.wire import BVH_MEDIA_TYPE, TRIANGLES_MEDIA_TYPE
from clbvh.service.http.app import create_app
from clbvh.service.http.errors import STATUSES, UNSENT_STATUSES
from clbvh.service.http.settings import Settings
from conftest import random_soup

STARTUP_TIMEOUT = 120.0  # PoCL compiles the kernels at warm-up; the machine is shared
KEY = "openapi-key"
AUTH = {"Authorization": f"Bearer {KEY}"}
MAX_BODY = 20_000
MAX_TRIANGLES = 400


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextlib.contextmanager
def live_server(settings: Settings, ready: bool = True) -> Iterator[str]:
    """A real uvicorn server of ``create_app(settings)`` on loopback; its URL once it
    answers (``/ready`` 200 if ``ready``)."""
    import uvicorn

    port = _free_port()
    app = create_app(settings)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port,
                                           log_level="critical", lifespan="on"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT
        while not server.started or (
                ready and httpx.get(f"{url}/ready", timeout=5).status_code != 200):
            assert time.monotonic() < deadline and thread.is_alive(), "server not ready"
            time.sleep(0.1)
        yield url
    finally:
        server.should_exit = True
        thread.join(timeout=15)


@pytest.fixture(scope="module")
def guarded() -> Iterator[str]:
    """API keys and small limits, so that every refusal can be provoked."""
    with live_server(Settings(api_keys=KEY, max_body_bytes=MAX_BODY,
                              max_triangles=MAX_TRIANGLES, log_level="warning",
                              body_idle_timeout_seconds=1)) as url:
        yield url


@pytest.fixture(scope="module")
def deviceless() -> Iterator[str]:
    """Devices that do not exist: the service answers, but cannot build (503)."""
    with live_server(Settings(devices="5,6", log_level="critical"), ready=False) as url:
        yield url


@pytest.fixture(scope="module")
def spec(guarded: str) -> dict[str, Any]:
    return httpx.get(f"{guarded}/openapi.json", timeout=10).json()


def _raw(triangles: np.ndarray) -> bytes:
    return np.ascontiguousarray(triangles, dtype="<f4").tobytes()


def _answerable() -> set[int]:
    """Every status the status mapping gives that a client can read; 405 is the router's
    answer to a method no operation has, so no operation documents it."""
    return set(STATUSES.values()) - UNSENT_STATUSES - {405}


def _resolve(spec: dict[str, Any], schema: dict[str, Any]) -> dict[str, Any]:
    ref = schema.get("$ref")
    if ref is None:
        return schema
    name = ref.rsplit("/", 1)[-1]
    return spec["components"]["schemas"][name]


def _check_documented(spec: dict[str, Any], template: str, method: str,
                      response: httpx.Response) -> None:
    """The answer's status, media type, error body and headers are what the spec says."""
    operation = spec["paths"][template][method.lower()]
    documented = operation["responses"]
    status = str(response.status_code)
    assert status in documented, (f"{method} {template} answered {status}, documented: "
                                  f"{sorted(documented)}: {response.text[:200]}")
    answer = documented[status]
    media_type = response.headers.get("content-type", "").split(";")[0]
    assert media_type in {m.split(";")[0] for m in answer.get("content", {})}, (
        f"{method} {template} {status} answered {media_type}, documented: "
        f"{sorted(answer.get('content', {}))}")
    for header in answer.get("headers", {}):
        assert header in response.headers, f"{method} {template} {status} lacks {header}"
    if response.status_code >= 400:
        schema = _resolve(spec, answer["content"]["application/json"]["schema"])
        body = response.json()
        for name in schema.get("required", []):
            assert name in body, f"{method} {template} {status}: no {name!r} in {body}"
            kind = schema["properties"][name].get("type")
            if kind == "string":
                assert isinstance(body[name], str)


def test_every_status_of_the_mapping_is_documented_with_its_body_and_headers(spec) -> None:
    operations = {(path, method): op for path, item in spec["paths"].items()
                  for method, op in item.items()}
    documented = {int(status) for op in operations.values() for status in op["responses"]}
    assert _answerable() <= documented, sorted(_answerable() - documented)
    error_body = spec["components"]["schemas"]["ErrorBody"]
    assert {"error", "message"} <= set(error_body["required"])
    assert error_body.get("additionalProperties") is True  # the details of each kind
    for (path, method), op in operations.items():
        if path in ("/openapi.json", "/docs", "/redoc"):
            continue
        responses = op["responses"]
        assert "500" in responses, (method, path)
        if path.startswith("/v1/"):
            assert "WWW-Authenticate" in responses["401"]["headers"], (method, path)
        for status, answer in responses.items():
            if status == "503":
                assert "Retry-After" in answer["headers"], (method, path)
            if int(status) >= 400 and path != "/ready":
                schema = answer["content"]["application/json"]["schema"]
                assert schema["$ref"].endswith("/ErrorBody"), (method, path, status)
    # Both POST routes answer every input refusal and the queue's 503.
    for path in ("/v1/bvh", "/v1/bvh/{tree_id}/refit"):
        assert {"400", "401", "413", "422", "503"} <= set(spec["paths"][path]["post"]
                                                           ["responses"]), path
        assert BVH_MEDIA_TYPE in spec["paths"][path]["post"]["responses"]["200"]["content"]


def test_the_exclusive_options_are_in_the_schema(spec) -> None:
    build = spec["paths"]["/v1/bvh"]["post"]
    assert build["x-mutually-exclusive-parameters"] == [["quality", "max_cost_overhead"]]
    described = {p["name"]: p.get("description", "") for p in build["parameters"]}
    assert "max_cost_overhead" in described["quality"]
    assert "quality" in described["max_cost_overhead"]


def _stalled(body: bytes) -> Iterator[bytes]:
    """A chunked body that stops after its first bytes for longer than the idle timeout."""
    yield body[:36]
    time.sleep(2.5)
    yield body[36:]


def test_every_answer_of_a_live_server_is_in_its_spec(guarded, deviceless, spec) -> None:
    """Provoke each status the mapping has on real servers; every answer (status, media
    type, body, headers) must be one the spec documents for its route."""
    soup = _raw(random_soup(3, seed=5))
    http = httpx.Client(base_url=guarded, timeout=60)
    down = httpx.Client(base_url=deviceless, timeout=30)
    seen: dict[int, list[str]] = {}

    def expect(client: httpx.Client, status: int, method: str, template: str, path: str,
               **kwargs: Any) -> httpx.Response:
        response = client.request(method, path, **kwargs)
        assert response.status_code == status, (method, path, response.text[:300])
        _check_documented(spec, template, method, response)
        seen.setdefault(status, []).append(f"{method} {path}")
        return response

    build, refit = "/v1/bvh", "/v1/bvh/{tree_id}/refit"
    raw = {**AUTH, "Content-Type": TRIANGLES_MEDIA_TYPE}
    with http, down:
        built = expect(http, 200, "POST", build, build, content=soup, headers=raw)
        tree_id = built.headers["X-Clbvh-Tree-Id"]
        expect(http, 200, "POST", build, f"{build}?stats_only=true", content=soup,
               headers=raw)
        expect(http, 401, "POST", build, build, content=soup,
               headers={"Content-Type": TRIANGLES_MEDIA_TYPE})
        expect(http, 400, "POST", build, build, content=b"not a mesh at all",
               headers={**AUTH, "Content-Type": "application/octet-stream"})
        expect(http, 400, "POST", build, build, content=soup,
               headers={**AUTH, "Content-Type": "image/png"})
        expect(http, 413, "POST", build, build, content=bytes(MAX_BODY + 36), headers=raw)
        expect(http, 413, "POST", build, build,
               content=_raw(random_soup(MAX_TRIANGLES + 10)), headers=raw)
        expect(http, 408, "POST", build, build, content=_stalled(soup), headers=raw)
        expect(http, 422, "POST", build, f"{build}?bins=1", content=soup, headers=raw)
        expect(http, 422, "POST", build, f"{build}?quality=fast&max_cost_overhead=0.1",
               content=soup, headers=raw)
        expect(http, 422, "POST", build, f"{build}?no_such_option=1", content=soup,
               headers=raw)
        expect(http, 406, "POST", build, f"{build}?format=glb&instancing=keep",
               content=b"glTF", headers={**AUTH, "Accept": BVH_MEDIA_TYPE})
        expect(http, 200, "POST", refit, f"/v1/bvh/{tree_id}/refit", content=soup,
               headers=raw)
        expect(http, 404, "POST", refit, "/v1/bvh/0123456789abcdef/refit", content=soup,
               headers=raw)
        expect(http, 400, "POST", refit, f"/v1/bvh/{tree_id}/refit", content=soup[:36],
               headers=raw)
        expect(http, 422, "POST", refit, f"/v1/bvh/{tree_id}/refit?bins=8", content=soup,
               headers=raw)
        expect(http, 401, "POST", refit, f"/v1/bvh/{tree_id}/refit", content=soup)
        expect(http, 200, "GET", "/v1/devices", "/v1/devices", headers=AUTH)
        expect(http, 401, "GET", "/v1/devices", "/v1/devices")
        for probe in ("/health", "/ready", "/metrics"):
            expect(http, 200, "GET", probe, probe)
        expect(down, 503, "POST", build, build, content=soup,
               headers={"Content-Type": TRIANGLES_MEDIA_TYPE})
        expect(down, 503, "GET", "/ready", "/ready")
    # A status the mapping has that no request reached would be a gap in this test; 500
    # is a bug's answer (tested with an injected bug in test_service.py).
    assert _answerable() - {500} <= set(seen), sorted(_answerable() - {500} - set(seen))


def test_a_405_carries_allow(guarded) -> None:
    """RFC 9110 15.5.6: a 405 lists the methods the target has, in ``Allow``."""
    for method, path, allowed in (("PUT", "/v1/bvh", {"POST"}), ("GET", "/v1/bvh", {"POST"}),
                                  ("DELETE", "/v1/bvh/abc/refit", {"POST"}),
                                  ("POST", "/health", {"GET"}), ("PUT", "/metrics", {"GET"})):
        response = httpx.request(method, f"{guarded}{path}", headers=AUTH, timeout=10)
        assert response.status_code == 405, (method, path)
        assert {m.strip() for m in response.headers["Allow"].split(",")} == allowed
        assert response.json()["error"] == "method_not_allowed"
        assert response.json()["allowed"] == sorted(allowed)
