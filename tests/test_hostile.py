"""Hostile input and load against a real ``clbvh serve`` (issue 15), one regression a test.

Each test here failed on the code before its fix: a float16 mesh with an infinity that
crashed the server; bodies declared but never sent that reserved their whole length;
clients that sent one byte a second forever; dropped uploads logged as 500s.
"""

from __future__ import annotations

import contextlib
import io
import json
import socket
import time
from pathlib import Path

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


# ------------------------------------------------------------------------------ slow clients


@pytest.fixture(scope="module")
def strict() -> Server:
    """Small timeouts, connection limit and body budget, so that each is hit in seconds."""
    with running_server(retry_after_seconds="1", header_timeout_seconds="2",
                        body_idle_timeout_seconds="2", body_min_bytes_per_second="200",
                        max_connections="4", body_budget_bytes=str(100 << 20)) as srv:
        yield srv


def _address(server: Server) -> tuple[str, int]:
    host, port = server.url.removeprefix("http://").split(":")
    return host, int(port)


def _answer(sock: socket.socket, seconds: float) -> bytes:
    """What the server sends until it closes the connection, within ``seconds``."""
    sock.settimeout(0.2)
    deadline = time.monotonic() + seconds
    data = b""
    while time.monotonic() < deadline:
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            continue
        except ConnectionResetError:
            break
        if not chunk:
            break
        data += chunk
    return data


def _trickle(sock: socket.socket, data: bytes, seconds: float) -> bytes:
    """Send ``data`` one byte a second until the server answers or ``seconds`` pass; the
    answer (empty if none)."""
    deadline = time.monotonic() + seconds
    for byte in data:
        if time.monotonic() > deadline:
            return b""
        try:
            sock.sendall(bytes([byte]))
        except (BrokenPipeError, ConnectionResetError):
            break
        answer = _answer(sock, 1.0)
        if answer:
            return answer
    return _answer(sock, max(deadline - time.monotonic(), 0.0))


def _status_and_body(answer: bytes) -> tuple[int, dict, str]:
    head, _, body = answer.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    return int(lines[0].split()[1]), json.loads(body or b"{}"), "\n".join(lines[1:]).lower()


def test_headers_sent_one_byte_a_second_get_408(strict: Server) -> None:
    request = (b"POST /v1/bvh?format=raw HTTP/1.1\r\nHost: 127.0.0.1\r\n"
               b"Content-Type: application/x-clbvh-triangles\r\nContent-Length: 36\r\n\r\n")
    started = time.monotonic()
    with socket.create_connection(_address(strict), timeout=5) as sock:
        answer = _trickle(sock, request, seconds=8)
    elapsed = time.monotonic() - started
    assert answer, "the server held a connection whose headers came one byte a second"
    status, body, _ = _status_and_body(answer)
    assert status == 408 and body["error"] == "header_timeout", answer
    assert elapsed < 6


def test_a_connection_that_sends_nothing_gets_408(strict: Server) -> None:
    with socket.create_connection(_address(strict), timeout=5) as sock:
        answer = _answer(sock, 6.0)
    assert answer.startswith(b"HTTP/1.1 408"), answer


def test_connections_beyond_the_limit_get_503_at_once(strict: Server) -> None:
    held = [socket.create_connection(_address(strict), timeout=5) for _ in range(4)]
    try:
        time.sleep(0.2)
        started = time.monotonic()
        with socket.create_connection(_address(strict), timeout=5) as extra:
            answer = _answer(extra, 1.5)
        assert time.monotonic() - started < 1.5
        status, body, headers = _status_and_body(answer)
        assert status == 503 and body["error"] == "too_many_connections", answer
        assert "retry-after: 1" in headers
    finally:
        for sock in held:
            sock.close()
    deadline = time.monotonic() + 10
    while httpx.get(f"{strict.url}/health", timeout=5).status_code != 200:
        assert time.monotonic() < deadline  # the held connections are gone: served again
        time.sleep(0.1)


def test_headers_beyond_the_limit_get_431(strict: Server) -> None:
    with socket.create_connection(_address(strict), timeout=5) as sock:
        sock.sendall(b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            for _ in range(100):
                sock.sendall(b"X-Filler: " + b"a" * 1000 + b"\r\n")
        answer = _answer(sock, 5.0)
    assert answer.startswith(b"HTTP/1.1 431"), answer[:200]


def _upload_head(length: int) -> bytes:
    return (f"POST /v1/bvh?format=raw HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            f"Content-Type: application/x-clbvh-triangles\r\nContent-Length: {length}\r\n\r\n"
            ).encode()


def test_a_body_that_stops_arriving_gets_408(strict: Server) -> None:
    started = time.monotonic()
    with socket.create_connection(_address(strict), timeout=5) as sock:
        sock.sendall(_upload_head(36_000) + bytes(360))
        answer = _answer(sock, 8.0)
    assert answer, "the server waited for a body that stopped arriving"
    status, body, headers = _status_and_body(answer)
    assert status == 408 and body["error"] == "body_timeout", answer
    assert body["received_bytes"] == 360 and "connection: close" in headers
    assert time.monotonic() - started < 6


def test_a_body_sent_one_byte_a_second_gets_408(strict: Server) -> None:
    started = time.monotonic()
    with socket.create_connection(_address(strict), timeout=5) as sock:
        sock.sendall(_upload_head(36_000))
        answer = _trickle(sock, bytes(36_000), seconds=8)
    assert answer, "the server held a body that came one byte a second"
    status, body, _ = _status_and_body(answer)
    assert status == 408 and body["error"] == "body_timeout", answer
    assert "slower than 200 bytes/s" in body["message"]
    assert time.monotonic() - started < 6


# ------------------------------------------------------------------------------ memory


def _rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS")


def _gauge(url: str, name: str) -> float | None:
    for line in httpx.get(f"{url}/metrics", timeout=10).text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    return None


@pytest.fixture(scope="module")
def roomy() -> Server:
    """A budget far above what the test declares: only the body buffers bound memory."""
    with running_server(body_budget_bytes=str(8 << 30)) as srv:
        yield srv


def test_bodies_declared_but_not_sent_take_no_memory(roomy: Server) -> None:
    declared, connections = 400_000_000, 4
    # One build first, so the server's lazy allocations are behind it.
    warm = httpx.post(f"{roomy.url}/v1/bvh?format=raw&stats_only=true",
                      content=random_soup(2000).tobytes(), timeout=60)
    assert warm.status_code == 200
    before = _rss_bytes(roomy.process.pid)
    held = []
    try:
        for _ in range(connections):
            sock = socket.create_connection(_address(roomy), timeout=5)
            sock.sendall(_upload_head(declared) + bytes(36))
            held.append(sock)
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and (
                _gauge(roomy.url, "clbvh_body_bytes_in_flight") or 0) < connections * declared:
            time.sleep(0.1)  # every upload admitted and being read
        time.sleep(0.5)
        grown = _rss_bytes(roomy.process.pid) - before
    finally:
        for sock in held:
            sock.close()
    # Before the fix: 4 x 400 MB mapped up front (1.6 GB).
    assert grown < 64 << 20, f"RSS grew by {grown / 2**20:.0f} MiB"


def test_uploads_beyond_the_body_budget_get_503(strict: Server) -> None:
    with socket.create_connection(_address(strict), timeout=5) as holder:
        holder.sendall(_upload_head(60 << 20) + bytes(36))  # 60 of the 100 MiB budget
        time.sleep(0.5)
        status, body, headers = _refused_upload(strict, 60 << 20)
    assert status == 503 and body["error"] == "body_budget_exhausted", body
    assert "retry-after: 1" in headers and "connection: close" in headers
    status, body, _ = _refused_upload(strict, 200 << 20)  # never fits the 100 MiB budget
    assert status == 413 and body["error"] == "body_too_large", body
    deadline = time.monotonic() + 10
    while _gauge(strict.url, "clbvh_body_bytes_in_flight") != 0:
        assert time.monotonic() < deadline, "the reservations were not given back"
        time.sleep(0.1)


def _refused_upload(server: Server, length: int) -> tuple[int, dict, str]:
    with socket.create_connection(_address(server), timeout=5) as sock:
        sock.sendall(_upload_head(length) + bytes(36))
        return _status_and_body(_answer(sock, 3.0))


# ------------------------------------------------------------------------------ dropped uploads


def test_a_dropped_upload_is_a_499_without_a_traceback(server: Server) -> None:
    def dropped() -> float:
        return _metric(server.url, "clbvh_errors_total", 'kind="client_disconnected"')

    before = dropped()
    with socket.create_connection(_address(server), timeout=5) as sock:
        sock.sendall(_upload_head(360_000) + bytes(3600))
        time.sleep(0.3)
    deadline = time.monotonic() + 10
    while dropped() < before + 1:
        assert time.monotonic() < deadline, f"no client_disconnected counted:\n{server.log()}"
        time.sleep(0.1)
    log = server.log()
    lines = [json.loads(line) for line in log.splitlines() if line.startswith("{")]
    assert any(line["status"] == 499 and line["error"] == "client_disconnected"
               for line in lines), log[-2000:]
    assert "Traceback" not in log and "Exception in ASGI application" not in log
    assert _metric(server.url, "clbvh_http_requests_total", 'status="499"') >= 1


def _metric(url: str, name: str, label: str) -> float:
    total = 0.0
    for line in httpx.get(f"{url}/metrics", timeout=10).text.splitlines():
        if line.startswith(name + "{") and label in line:
            total += float(line.rsplit(" ", 1)[1])
    return total
