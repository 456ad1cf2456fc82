"""The HTTP clients against ``httpx.MockTransport``: requests, error mapping, retries.

Every behaviour is checked for ``Client`` and ``AsyncClient`` alike (``run`` drives either),
since both are thin loops over ``client/_base.py``.
"""

from __future__ import annotations

import asyncio
import email.utils
import json
import subprocess
import sys
import textwrap
from collections.abc import Callable
from types import SimpleNamespace

import httpx
import numpy as np
import pytest
from clbvh.client import (
    BVH,
    AsyncClient,
    ClbvhClientError,
    Client,
    FormatError,
    MeshInputError,
    MeshRejected,
    OptionRejected,
    PayloadTooLarge,
    ProxyError,
    RequestTimeout,
    RetryPolicy,
    ServiceBusy,
    ServiceError,
    TransportError,
    Unauthorized,
    wire,
)
from clbvh.client._base import parse_retry_after

BASE_URL = "http://clbvh.test"
NO_JITTER = RetryPolicy(retries=3, backoff=0.5, max_backoff=30.0, total=120.0, jitter=0.0)

# Three triangles: two in the left leaf, one in the right one.
TRIANGLES = np.array([
    [[0, 0, 0], [1, 0, 0], [0, 1, 0]],
    [[1, 0, 0], [1, 1, 0], [0, 1, 0]],
    [[5, 0, 0], [6, 0, 0], [5, 1, 0]],
], dtype=np.float32)
TREE = {
    "node_min": np.array([[0, 0, 0], [0, 0, 0], [5, 0, 0]], dtype=np.float32),
    "node_max": np.array([[6, 1, 0], [1, 1, 0], [6, 1, 0]], dtype=np.float32),
    "left": np.array([1, -1, -1], dtype=np.int32),
    "right": np.array([2, -1, -1], dtype=np.int32),
    "first": np.array([0, 0, 2], dtype=np.int32),
    "count": np.array([0, 2, 1], dtype=np.int32),
    "prim_index": np.array([0, 1, 2], dtype=np.int32),
}
STATS = {"sah_cost": 4.5, "depth": 1}
BLOB = wire.encode(TREE, STATS)


def bvh_response(request: httpx.Request) -> httpx.Response:
    return httpx.Response(200, content=BLOB, headers={"Content-Type": wire.BVH_MEDIA_TYPE})


def error_response(status: int, kind: str, message: str = "nope", headers: dict | None = None,
                   **details: object) -> httpx.Response:
    return httpx.Response(status, json={"error": kind, "message": message, **details},
                          headers=headers)


class Service:
    """A scripted service: answers requests in order, records what it was sent."""

    def __init__(self, *answers: httpx.Response | Callable[[httpx.Request], httpx.Response]):
        self.answers = list(answers)
        self.requests: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        answer = self.answers.pop(0) if len(self.answers) > 1 else self.answers[0]
        if callable(answer):
            return answer(request)
        # A fresh copy each time: a response object belongs to one client once sent.
        return httpx.Response(answer.status_code, headers=answer.headers, content=answer.content)


def run(flavour: str, service: Service, endpoint: str, /, *args: object,
        sleeps: list[float] | None = None, **kwargs: object) -> object:
    """Call ``endpoint`` on a ``Client`` or an ``AsyncClient`` talking to ``service``."""
    client_options = kwargs.pop("client_options", {})
    client_options.setdefault("retries", NO_JITTER)
    recorded = [] if sleeps is None else sleeps
    transport = httpx.MockTransport(service)
    if flavour == "sync":
        with Client(BASE_URL, transport=transport, **client_options) as client:
            client._sleep = recorded.append
            return getattr(client, endpoint)(*args, **kwargs)

    async def main() -> object:
        async def record_sleep(seconds: float) -> None:
            recorded.append(seconds)

        async with AsyncClient(BASE_URL, transport=transport, **client_options) as client:
            client._sleep = record_sleep
            return await getattr(client, endpoint)(*args, **kwargs)

    return asyncio.run(main())


FLAVOURS = pytest.mark.parametrize("flavour", ["sync", "async"])


def assert_same_tree(bvh: BVH) -> None:
    for name, expected in TREE.items():
        assert getattr(bvh, name).dtype == expected.dtype
        assert getattr(bvh, name).tobytes() == expected.tobytes(), name
    assert bvh.stats == STATS


# ---------------------------------------------------------------------------------------
# request encoding


@FLAVOURS
def test_build_sends_raw_triangles_and_decodes_the_blob(flavour):
    service = Service(bvh_response)
    bvh = run(flavour, service, "build", TRIANGLES.astype(np.float64))
    (request,) = service.requests
    assert request.method == "POST"
    assert request.url.path == "/v1/bvh"
    assert request.headers["Content-Type"] == wire.TRIANGLES_MEDIA_TYPE
    assert request.headers["Accept"] == wire.BVH_MEDIA_TYPE
    assert request.content == TRIANGLES.astype("<f4").tobytes()
    assert len(request.content) == 36 * len(TRIANGLES)
    # sent as slices of the array, framed by its length (not chunked transfer coding)
    assert request.headers["Content-Length"] == str(36 * len(TRIANGLES))
    assert "Transfer-Encoding" not in request.headers
    assert "Authorization" not in request.headers
    assert isinstance(bvh, BVH)
    assert_same_tree(bvh)


def test_an_array_body_is_its_slices_any_number_of_times(monkeypatch):
    from clbvh.client._base import ArrayBody

    monkeypatch.setattr(ArrayBody, "CHUNK", 100)
    triangles = np.arange(9 * 7, dtype=np.float64).reshape(7, 3, 3)  # 252 bytes: 3 slices
    body = ArrayBody(triangles)
    expected = triangles.astype("<f4").tobytes()
    assert len(body) == len(expected) and bytes(body) == expected
    for _ in range(2):  # a retry sends it again
        parts = list(body.chunks())
        assert [len(p) for p in parts] == [100, 100, 52]
        assert b"".join(parts) == expected

    async def collect() -> bytes:
        return b"".join([bytes(p) async for p in body.achunks()])

    assert asyncio.run(collect()) == expected


def indexed_mesh() -> tuple[np.ndarray, np.ndarray]:
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [5, 0, 0], [6, 0, 0],
                         [5, 1, 0]], dtype=np.float64)
    faces = np.array([[0, 1, 2], [1, 3, 2], [4, 5, 6]], dtype=np.int64)
    return vertices, faces


@FLAVOURS
@pytest.mark.parametrize("kind", ["tuple", "trimesh-like", "npy", "list"])
def test_in_memory_meshes_are_sent_as_raw_triangles(flavour, kind, tmp_path):
    vertices, faces = indexed_mesh()
    if kind == "tuple":
        mesh: object = (vertices, faces)
    elif kind == "trimesh-like":
        mesh = SimpleNamespace(vertices=vertices, faces=faces)
    elif kind == "npy":
        mesh = tmp_path / "soup.npy"
        np.save(mesh, TRIANGLES.astype(np.float64))
    else:
        mesh = TRIANGLES.tolist()
    service = Service(bvh_response)
    run(flavour, service, "build", mesh)
    (request,) = service.requests
    assert request.headers["Content-Type"] == wire.TRIANGLES_MEDIA_TYPE
    assert request.content == TRIANGLES.tobytes()
    assert "format" not in request.url.params


@FLAVOURS
def test_mesh_files_are_sent_verbatim_with_their_format(flavour, tmp_path):
    path = tmp_path / "Bunny.PLY"
    path.write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    service = Service(bvh_response)
    run(flavour, service, "build", str(path))
    (request,) = service.requests
    assert request.content == path.read_bytes()
    assert request.headers["Content-Type"] == "application/octet-stream"
    assert dict(request.url.params) == {"format": "ply"}


@FLAVOURS
def test_large_mesh_files_go_in_slices_and_again_on_a_retry(flavour, tmp_path):
    """A file over the 1 MiB slice size (read into a pooled buffer, sent in slices) arrives
    whole with its Content-Length, and again whole when a 503 is retried."""
    path = tmp_path / "big.ply"
    data = np.random.default_rng(3).integers(0, 256, (5 << 20) // 2 + 7, np.uint8).tobytes()
    path.write_bytes(data)
    service = Service(error_response(503, "busy", headers={"Retry-After": "0"}), bvh_response)
    run(flavour, service, "build", path)
    assert len(service.requests) == 2
    for request in service.requests:
        assert request.content == data
        assert request.headers["Content-Length"] == str(len(data))


@FLAVOURS
def test_options_become_query_parameters(flavour):
    service = Service(bvh_response)
    run(flavour, service, "build", TRIANGLES, bins=8, method="sweep", c_trav=0.25,
        c_isect=1.0, max_leaf_size=np.int64(4), drop_invalid=True, subtree_threshold=None,
        future_knob="x")
    assert dict(service.requests[0].url.params) == {
        "bins": "8", "method": "sweep", "c_trav": "0.25", "c_isect": "1.0",
        "max_leaf_size": "4", "drop_invalid": "true", "future_knob": "x",
    }


@FLAVOURS
def test_api_key_is_sent_as_a_bearer_token(flavour):
    service = Service(bvh_response)
    run(flavour, service, "build", TRIANGLES, client_options={"api_key": "s3cret"})
    assert service.requests[0].headers["Authorization"] == "Bearer s3cret"
    assert service.requests[0].headers["User-Agent"].startswith("clbvh-client")


@FLAVOURS
def test_stats_ask_for_json(flavour):
    service = Service(httpx.Response(200, json=STATS))
    stats = run(flavour, service, "stats", TRIANGLES, bins=4)
    assert stats == STATS
    assert service.requests[0].headers["Accept"] == "application/json"
    assert service.requests[0].url.params["bins"] == "4"


@FLAVOURS
def test_devices_and_health(flavour):
    devices = [{"index": 0, "name": "pthread", "compute_units": 2}]
    service = Service(httpx.Response(200, json=devices))
    assert run(flavour, service, "devices") == devices
    assert service.requests[0].url.path == "/v1/devices"
    service = Service(httpx.Response(200, json={"status": "ok"}))
    assert run(flavour, service, "health") == {"status": "ok"}
    assert service.requests[0].url.path == "/health"


@FLAVOURS
def test_a_build_answered_with_json_is_a_format_error(flavour):
    service = Service(httpx.Response(200, json=STATS))
    with pytest.raises(FormatError, match="expected application/x-clbvh-bvh"):
        run(flavour, service, "build", TRIANGLES)


@FLAVOURS
def test_a_corrupted_blob_is_a_format_error(flavour):
    damaged = BLOB[:100] + bytes([BLOB[100] ^ 1]) + BLOB[101:]
    service = Service(httpx.Response(200, content=damaged,
                                     headers={"Content-Type": wire.BVH_MEDIA_TYPE}))
    with pytest.raises(FormatError, match="checksum"):
        run(flavour, service, "build", TRIANGLES)


@pytest.mark.parametrize(("mesh", "message"), [
    ((np.zeros((3, 3)), np.array([[0, 1, 3]])), r"face indices must lie in \[0, 3\)"),
    ((np.zeros((3, 3)), np.array([[0, 1, -1]])), "face indices"),
    ((np.zeros((3, 3)), np.zeros((1, 3))), "faces must be integer"),
    ((np.zeros((3, 2)), np.zeros((1, 3), int)), "vertices must be numeric"),
    (np.zeros((4, 3)), r"\(T, 3, 3\)"),
    (b"ply\n", "raw bytes are ambiguous"),
    ({"vertices": 1}, r"\(T, 3, 3\)"),
])
def test_meshes_the_client_cannot_send_fail_before_any_request(mesh, message):
    service = Service(bvh_response)
    with pytest.raises(MeshInputError, match=message):
        run("sync", service, "build", mesh)
    assert service.requests == []


def test_a_missing_file_raises_before_any_request(tmp_path):
    service = Service(bvh_response)
    with pytest.raises(FileNotFoundError):
        run("sync", service, "build", tmp_path / "missing.ply")
    assert service.requests == []


# ---------------------------------------------------------------------------------------
# error mapping


MESH_KINDS = ["unreadable_mesh", "unsupported_format", "empty_mesh", "non_finite_coordinates",
              "coordinate_out_of_range", "index_out_of_range", "invalid_mesh"]


@FLAVOURS
@pytest.mark.parametrize(("response", "exception", "kind"), [
    *[(error_response(400, kind), MeshRejected, kind) for kind in MESH_KINDS],
    (error_response(422, "invalid_option", option="bins", value=1), OptionRejected,
     "invalid_option"),
    (error_response(401, "unauthorized", headers={"WWW-Authenticate": "Bearer"}), Unauthorized,
     "unauthorized"),
    (error_response(413, "mesh_too_large"), PayloadTooLarge, "mesh_too_large"),
    (error_response(413, "body_too_large"), PayloadTooLarge, "body_too_large"),
    (error_response(503, "busy", headers={"Retry-After": "3"}), ServiceBusy, "busy"),
    (error_response(503, "device_error"), ServiceBusy, "device_error"),
    (error_response(500, "internal_error"), ServiceError, "internal_error"),
    (error_response(404, "not_found"), ServiceError, "not_found"),
    (httpx.Response(422, json={"detail": [{"loc": ["query", "bins"], "msg": "not an int"}]}),
     OptionRejected, "request_validation"),
])
def test_errors_map_to_typed_exceptions(flavour, response, exception, kind):
    service = Service(response)
    with pytest.raises(exception) as caught:
        run(flavour, service, "build", TRIANGLES, client_options={"retries": 0})
    error = caught.value
    assert type(error) is exception  # the most specific class, not just a base
    assert isinstance(error, ServiceError) and isinstance(error, ClbvhClientError)
    assert error.status == response.status_code
    assert error.kind == kind
    expected_message = {"request_validation": "bins: not an int"}.get(kind, "nope")
    assert error.message == expected_message
    assert expected_message in str(error)


def test_error_details_and_retry_after_are_kept():
    service = Service(error_response(422, "invalid_option", "bins must be 2..256",
                                     option="bins", value=1))
    with pytest.raises(OptionRejected) as caught:
        run("sync", service, "build", TRIANGLES)
    assert caught.value.details == {"option": "bins", "value": 1}
    assert caught.value.body["error"] == "invalid_option"
    service = Service(error_response(503, "busy", headers={"Retry-After": "7"}))
    with pytest.raises(ServiceBusy) as caught:
        run("sync", service, "build", TRIANGLES, client_options={"retries": 0})
    assert caught.value.retry_after == 7.0


# ---------------------------------------------------------------------------------------
# retries


@FLAVOURS
def test_busy_is_retried_honouring_retry_after_then_succeeds(flavour):
    service = Service(error_response(503, "busy", headers={"Retry-After": "2"}),
                      error_response(503, "busy"),  # no Retry-After: backoff 0.5 · 2¹
                      bvh_response)
    sleeps: list[float] = []
    bvh = run(flavour, service, "build", TRIANGLES, sleeps=sleeps)
    assert_same_tree(bvh)
    assert sleeps == [2.0, 1.0]
    assert len(service.requests) == 3
    assert len({request.content for request in service.requests}) == 1  # same body re-sent


@FLAVOURS
def test_retries_exhausted_raise_service_busy(flavour):
    service = Service(error_response(503, "busy", "queue full", headers={"Retry-After": "1"}))
    sleeps: list[float] = []
    with pytest.raises(ServiceBusy, match="queue full") as caught:
        run(flavour, service, "build", TRIANGLES, sleeps=sleeps,
            client_options={"retries": RetryPolicy(retries=2, jitter=0.0)})
    assert len(service.requests) == 3
    assert sleeps == [1.0, 1.0]
    assert caught.value.retry_after == 1.0


@FLAVOURS
def test_a_wait_beyond_the_total_budget_gives_up_at_once(flavour):
    service = Service(error_response(503, "busy", headers={"Retry-After": "60"}))
    sleeps: list[float] = []
    with pytest.raises(ServiceBusy):
        run(flavour, service, "build", TRIANGLES, sleeps=sleeps,
            client_options={"retries": RetryPolicy(retries=5, total=30.0, jitter=0.0)})
    assert sleeps == []
    assert len(service.requests) == 1


@FLAVOURS
def test_other_errors_and_health_probes_are_not_retried(flavour):
    service = Service(error_response(400, "empty_mesh"))
    with pytest.raises(MeshRejected):
        run(flavour, service, "build", TRIANGLES)
    assert len(service.requests) == 1
    service = Service(error_response(503, "busy", headers={"Retry-After": "1"}))
    with pytest.raises(ServiceBusy):
        run(flavour, service, "health")
    assert len(service.requests) == 1


NGINX_502 = httpx.Response(502, headers={"Server": "nginx/1.22.1", "Content-Type": "text/html"},
                          text="<html><head><title>502 Bad Gateway</title></head><body>"
                          "<center><h1>502 Bad Gateway</h1></center><hr><center>nginx"
                          "</center></body></html>")


@FLAVOURS
def test_a_proxy_error_page_is_a_proxy_error_naming_status_and_proxy(flavour):
    with pytest.raises(ProxyError) as caught:
        run(flavour, Service(NGINX_502), "build", TRIANGLES, client_options={"retries": 0})
    error = caught.value
    assert error.status == 502 and error.kind == "proxy_error"
    assert error.proxy == "nginx/1.22.1"
    assert str(error) == ("502 proxy_error: a proxy (nginx/1.22.1) answered instead of the "
                          "service: 502 Bad Gateway")
    plain = httpx.Response(504, text="upstream timed out")
    with pytest.raises(ProxyError, match=r"a proxy answered .*504 upstream timed out"):
        run(flavour, Service(plain), "build", TRIANGLES, client_options={"retries": 0})
    too_large = httpx.Response(413, text="<title>413 Request Entity Too Large</title>")
    with pytest.raises(PayloadTooLarge):  # still what the caller must fix
        run(flavour, Service(too_large), "build", TRIANGLES)


@FLAVOURS
@pytest.mark.parametrize("endpoint", ["build", "refit"])
def test_bad_gateways_are_retried_with_the_whole_body_again(flavour, endpoint):
    gateway_timeout = httpx.Response(504, json={"error": "gateway", "message": "slow"},
                                     headers={"Retry-After": "3"})
    service = Service(NGINX_502, gateway_timeout, bvh_response)
    sleeps: list[float] = []
    args = ("tree-1", TRIANGLES) if endpoint == "refit" else (TRIANGLES,)
    assert_same_tree(run(flavour, service, endpoint, *args, sleeps=sleeps))
    assert sleeps == [0.5, 3.0]  # backoff, then the proxy's Retry-After
    assert len(service.requests) == 3
    assert {request.content for request in service.requests} == {TRIANGLES.tobytes()}


def broken_connections(*errors: type[httpx.RequestError]):
    """Answers that fail with ``errors`` in turn, then a tree."""
    pending = list(errors)

    def answer(request: httpx.Request) -> httpx.Response:
        if pending:
            raise pending.pop(0)("connection lost", request=request)
        return bvh_response(request)

    return answer


@FLAVOURS
def test_broken_connections_are_retried_within_the_budget(flavour):
    service = Service(broken_connections(httpx.ConnectError, httpx.RemoteProtocolError,
                                         httpx.ReadError))
    sleeps: list[float] = []
    assert_same_tree(run(flavour, service, "build", TRIANGLES, sleeps=sleeps))
    assert sleeps == [0.5, 1.0, 2.0] and len(service.requests) == 4
    assert {request.content for request in service.requests} == {TRIANGLES.tobytes()}
    service = Service(broken_connections(*[httpx.ConnectError] * 5))
    with pytest.raises(TransportError, match="ConnectError"):
        run(flavour, service, "build", TRIANGLES,
            client_options={"retries": RetryPolicy(retries=2, jitter=0.0)})
    assert len(service.requests) == 3


@FLAVOURS
def test_read_timeouts_and_health_probes_are_not_resent(flavour):
    service = Service(broken_connections(httpx.ReadTimeout))
    with pytest.raises(RequestTimeout):
        run(flavour, service, "build", TRIANGLES)
    assert len(service.requests) == 1
    service = Service(broken_connections(httpx.ConnectError))
    with pytest.raises(TransportError):
        run(flavour, service, "health")
    assert len(service.requests) == 1


def test_backoff_doubles_is_capped_and_jitter_only_adds():
    policy = RetryPolicy(retries=10, backoff=0.5, max_backoff=4.0, total=1e9, jitter=0.0)
    assert [policy.delay(k, None, 0.0) for k in range(5)] == [0.5, 1.0, 2.0, 4.0, 4.0]
    assert policy.delay(10, None, 0.0) is None
    jittery = RetryPolicy(jitter=0.5)
    assert jittery.delay(0, 2.0, 0.0, rand=0.0) == 2.0
    assert jittery.delay(0, 2.0, 0.0, rand=1.0) == 3.0


def test_retry_after_accepts_seconds_and_http_dates():
    assert parse_retry_after("5") == 5.0
    assert parse_retry_after(" 1.5 ") == 1.5
    assert parse_retry_after("-3") == 0.0
    assert parse_retry_after(None) is None
    assert parse_retry_after("soon") is None
    now = 1_700_000_000.0
    date = email.utils.formatdate(now + 30, usegmt=True)
    assert parse_retry_after(date, now=now) == pytest.approx(30.0)


# ---------------------------------------------------------------------------------------
# transport errors


@FLAVOURS
@pytest.mark.parametrize(("error", "expected"), [
    (httpx.ConnectError, TransportError),
    (httpx.ReadTimeout, RequestTimeout),
    (httpx.RemoteProtocolError, TransportError),
])
def test_transport_failures_become_transport_errors(flavour, error, expected):
    def fail(request: httpx.Request) -> httpx.Response:
        raise error("the wire went quiet", request=request)

    with pytest.raises(expected, match="the wire went quiet") as caught:
        run(flavour, Service(fail), "build", TRIANGLES)
    assert isinstance(caught.value, TransportError)
    assert isinstance(caught.value.__cause__, error)
    assert f"POST {BASE_URL}/v1/bvh" in str(caught.value)


# ---------------------------------------------------------------------------------------
# lifecycle, BVH.intersect, import isolation


def test_context_managers_close_the_connection_pools():
    with Client(BASE_URL, transport=httpx.MockTransport(Service(bvh_response))) as client:
        assert not client._http.is_closed
    assert client._http.is_closed

    async def main() -> AsyncClient:
        async with AsyncClient(BASE_URL,
                               transport=httpx.MockTransport(Service(bvh_response))) as client:
            assert not client._http.is_closed
        return client

    assert asyncio.run(main())._http.is_closed


def test_bvh_intersect_finds_the_closest_triangle():
    bvh = BVH.from_bytes(BLOB)
    origins = np.array([[0.25, 0.25, 1.0], [5.25, 0.25, -2.0], [3.0, 3.0, 1.0]])
    directions = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    hits = bvh.intersect(origins, directions, TRIANGLES)
    assert hits["prim"].tolist() == [0, 2, -1]
    np.testing.assert_allclose(hits["t"][:2], [1.0, 2.0])
    assert np.isinf(hits["t"][2])
    vertices, faces = indexed_mesh()  # any in-memory mesh kind works
    assert bvh.intersect(origins, directions, (vertices, faces))["prim"].tolist() == [0, 2, -1]
    with pytest.raises(ValueError, match="built over 3 triangles"):
        bvh.intersect(origins, directions, TRIANGLES[:2])


def test_importing_the_client_pulls_in_neither_the_service_nor_heavy_dependencies():
    code = textwrap.dedent("""
        import json, sys
        from clbvh.client import BVH, AsyncClient, Client, InstancedBVH  # what a user takes
        print(json.dumps(sorted(sys.modules)))
    """)
    output = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True).stdout
    modules = set(json.loads(output))
    assert "clbvh.client" in modules and "httpx" in modules  # the probe itself works
    for forbidden in ("clbvh.service", "pyopencl", "trimesh", "fastapi",
                      "clbvh.client.intersect"):
        assert not any(m == forbidden or m.startswith(forbidden + ".") for m in modules), (
            forbidden
        )


# ---------------------------------------------------------------------------------------
# answers read into one buffer, checksum computed on the way


@pytest.mark.parametrize("chunk", [1, 3, 4, 5, 7, 64, 10**6])
def test_the_blob_sink_assembles_chunks_and_their_checksum(chunk, monkeypatch):
    import zlib

    monkeypatch.setattr(wire.LinkDecoder, "MIN_NODES", 1)  # BLOB is a small tree

    from clbvh.client._base import BlobSink

    sink = BlobSink(len(BLOB))
    for start in range(0, len(BLOB), chunk):
        sink.write(BLOB[start:start + chunk])
    assert bytes(sink.result()) == BLOB and sink.result().readonly
    assert sink.crc == zlib.crc32(BLOB[:-4])
    assert_same_tree(BVH.from_bytes(sink.result(), checksum=sink.crc))
    # The links were derived on the way, and the decoder takes them.
    assert sink.links is not None and sink.links.complete
    with_links = BVH.from_bytes(sink.result(), checksum=sink.crc, check_tree=False,
                                links=sink.links)
    assert with_links.left is sink.links.left
    assert_same_tree(with_links)


@pytest.mark.parametrize("chunk", [1, 5, 63, 64, 65, 1000, 10**6])
@pytest.mark.parametrize("stats", [STATS, {"big": list(range(20000))}])
def test_a_streamed_answer_of_unknown_length_is_assembled_too(chunk, stats, monkeypatch):
    """No Content-Length (the service's chunked version 2 answers): the sink sizes its
    buffer from the header, grows it when the statistics outgrow the room, and keeps the
    checksum of all but the last 4 bytes received."""
    import zlib

    monkeypatch.setattr(wire.LinkDecoder, "MIN_NODES", 1)  # TREE is a small tree

    from clbvh.client._base import BlobSink

    blob = wire.encode(TREE, stats)
    sink = BlobSink(None)
    for start in range(0, len(blob), chunk):
        sink.write(blob[start:start + chunk])
    assert bytes(sink.result()) == blob and sink.result().readonly
    assert sink.crc == zlib.crc32(blob[:-4])
    assert sink.links is not None and sink.links.complete
    for links in (None, sink.links):
        bvh = BVH.from_bytes(sink.result(), checksum=sink.crc, check_tree=False, links=links)
        for name, expected in TREE.items():
            assert getattr(bvh, name).tobytes() == expected.tobytes(), name
        assert bvh.stats == stats
    cut = BlobSink(None)
    cut.write(blob[:-3])
    with pytest.raises(FormatError, match="truncated"):  # the length no longer adds up
        BVH.from_bytes(cut.result(), checksum=cut.crc)
    tiny = BlobSink(None)
    tiny.write(blob[:10])
    with pytest.raises(FormatError, match="truncated"):
        BVH.from_bytes(tiny.result())


def test_the_blob_sink_refuses_short_and_long_answers():
    from clbvh.client._base import BlobSink

    short = BlobSink(len(BLOB))
    short.write(BLOB[:-1])
    with pytest.raises(FormatError, match="truncated"):
        short.result()
    with pytest.raises(FormatError, match="longer than its Content-Length"):
        BlobSink(len(BLOB) - 1).write(BLOB)


def _damaged_structure() -> bytes:
    """BLOB with the root's second child pointing at itself, checksum fixed: a blob whose
    bytes arrived intact but whose writer was wrong."""
    import struct
    import zlib

    header = wire.read_header(BLOB)
    layout = wire.section_layout(header.node_count, header.interior_count,
                                 header.prim_count, header.stats_length)
    data = bytearray(BLOB)
    struct.pack_into("<i", data, layout.nodes_offset + 24, 1)
    struct.pack_into("<I", data, len(data) - 4, zlib.crc32(data[:-4]))
    return bytes(data)


@FLAVOURS
def test_answers_are_decoded_without_the_tree_walk_unless_asked(flavour):
    answer = httpx.Response(200, content=_damaged_structure(),
                            headers={"Content-Type": wire.BVH_MEDIA_TYPE})
    bvh = run(flavour, Service(answer), "build", TRIANGLES)
    assert not bvh.tree_checked
    with pytest.raises(FormatError, match="children outside"):  # checked before traversal
        bvh.intersect(np.zeros((1, 3)), np.ones((1, 3)), TRIANGLES)
    with pytest.raises(FormatError, match="children outside"):
        run(flavour, Service(answer), "build", TRIANGLES, client_options={"check_tree": True})
    good = run(flavour, Service(bvh_response), "build", TRIANGLES)
    assert_same_tree(good)
    assert good.intersect(np.array([[0.2, 0.2, -1.0]]), np.array([[0, 0, 1.0]]),
                          TRIANGLES)["prim"].tolist() == [0]
    assert good.tree_checked


@FLAVOURS
def test_a_truncated_answer_is_an_error_not_a_tree(flavour):
    class Short(httpx.SyncByteStream, httpx.AsyncByteStream):
        def __iter__(self):
            yield BLOB[:-8]

        async def __aiter__(self):
            yield BLOB[:-8]

    def short(request: httpx.Request) -> httpx.Response:
        return httpx.Response(200, stream=Short(), headers={
            "Content-Type": wire.BVH_MEDIA_TYPE, "Content-Length": str(len(BLOB))})

    with pytest.raises(FormatError, match="truncated"):
        run(flavour, Service(short), "build", TRIANGLES)
