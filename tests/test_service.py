"""The HTTP service end to end: a real ``clbvh serve`` subprocess on 127.0.0.1.

Each server is started once per module (``python -m clbvh.service.cli serve`` on a free
loopback port, settings through ``CLBVH_*`` env), waited for on ``/ready`` with a bounded
timeout, and spoken to with the real ``clbvh.client.Client`` (raw ``httpx``/sockets only
where a test needs to see the protocol itself). The scheduler's failover and cancellation
are also tested in-process with an injected build function at the end.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import json
import logging
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import httpx
import numpy as np
import pytest
import trimesh
from clbvh.client import Client, MeshRejected, OptionRejected, RetryPolicy, Unauthorized
from clbvh.service.engine.errors import DeviceError
from clbvh.service.engine.result import ARRAY_NAMES
from conftest import random_soup, sphere_triangles
from prometheus_client.parser import text_string_to_metric_families

STARTUP_TIMEOUT = 90.0  # PoCL compiles the kernels at warm-up; the machine is shared
KEY = "s3cret-key-2"


# ------------------------------------------------------------------------------ servers


@dataclass
class Server:
    url: str
    process: subprocess.Popen
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextlib.contextmanager
def running_server(command: list[str] | None = None, **env: str) -> Iterator[Server]:
    """``clbvh serve`` as a subprocess with ``CLBVH_<NAME>`` = value, ready on return;
    ``command`` replaces ``python -m clbvh.service.cli`` (another install's ``clbvh``)."""
    port = _free_port()
    environment = {k: v for k, v in os.environ.items() if not k.startswith("CLBVH_")}
    environment.update({f"CLBVH_{k.upper()}": str(v) for k, v in env.items()})
    environment.setdefault("CLBVH_LOG_LEVEL", "info")
    with tempfile.TemporaryDirectory(prefix="clbvh-serve-") as folder, \
            open(Path(folder) / "serve.log", "wb") as log_file:
        process = subprocess.Popen(
            [*(command or [sys.executable, "-m", "clbvh.service.cli"]), "serve",
             "--host", "127.0.0.1", "--port", str(port)],
            env=environment, stdout=log_file, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL)
        server = Server(f"http://127.0.0.1:{port}", process, Path(log_file.name))
        try:
            _wait_ready(server)
            yield server
        finally:
            process.terminate()
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=5)


def _wait_ready(server: Server) -> None:
    deadline = time.monotonic() + STARTUP_TIMEOUT
    while True:
        if server.process.poll() is not None:
            pytest.fail(f"clbvh serve exited with {server.process.returncode}:\n{server.log()}")
        try:
            if httpx.get(f"{server.url}/ready", timeout=2.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            pytest.fail(f"clbvh serve not ready within {STARTUP_TIMEOUT} s:\n{server.log()}")
        time.sleep(0.2)


@pytest.fixture(scope="module")
def server() -> Iterator[Server]:
    with running_server(retry_after_seconds="1") as srv:
        yield srv


@pytest.fixture(scope="module")
def guarded() -> Iterator[Server]:
    """Small limits and API keys."""
    with running_server(max_body_bytes="20000", max_triangles="400",
                        api_keys=f"first-key, {KEY}") as srv:
        yield srv


@pytest.fixture(scope="module")
def tiny_queue() -> Iterator[Server]:
    # No response cache: these tests send the same blocker twice and need it built twice.
    with running_server(queue_size="1", retry_after_seconds="1", cache_bytes="0") as srv:
        yield srv


@pytest.fixture(scope="module")
def client(server: Server) -> Iterator[Client]:
    with Client(server.url, timeout=120.0) as c:
        yield c


# ------------------------------------------------------------------------------ helpers


def _ply_bytes(triangles: np.ndarray) -> bytes:
    mesh = trimesh.Trimesh(triangles.reshape(-1, 3), np.arange(len(triangles) * 3).reshape(-1, 3),
                           process=False)
    return mesh.export(file_type="ply")


def _local(triangles: np.ndarray, **options: object):
    from clbvh.service.engine import build
    from clbvh.service.engine.options import BuildOptions
    from clbvh.service.input.meshio import load_triangles

    return build(load_triangles(triangles), BuildOptions(**options))


def _assert_same_tree(bvh: object, reference: object) -> None:
    for name in ARRAY_NAMES:
        got, want = np.asarray(getattr(bvh, name)), getattr(reference, name)
        assert got.dtype == want.dtype, name
        assert got.shape == want.shape, name
        assert got.tobytes() == want.tobytes(), f"{name} differs"


def _comparable(stats: dict) -> dict:
    """Statistics without the wall-clock timings (which differ run to run) and the
    per-answer fields of a stats-only answer (``cache``, ``tree_id``)."""
    return {k: v for k, v in stats.items()
            if "seconds" not in k and k not in ("cache", "tree_id")}


def _metrics(url: str) -> dict[tuple[str, tuple], float]:
    text = httpx.get(f"{url}/metrics", timeout=10).text
    values = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            values[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
    return values


def _in_flight(url: str, headers: dict | None = None) -> int:
    devices = httpx.get(f"{url}/v1/devices", headers=headers, timeout=10).json()
    return sum(d["in_flight"] for d in devices)


def _wait_for(condition, timeout: float = 30.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.02)


# ------------------------------------------------------------------------------ builds


@pytest.mark.parametrize("options", [
    {},
    {"bins": 8, "max_leaf_size": 2},
    {"c_trav": 1.5, "c_isect": 0.75, "max_leaf_size": 16, "bins": 32},
])
def test_build_equals_local_engine_byte_for_byte(client: Client, tmp_path: Path,
                                                 options: dict) -> None:
    triangles = random_soup(3000, seed=11)
    reference = _local(triangles, **options)
    path = tmp_path / "soup.ply"
    path.write_bytes(_ply_bytes(triangles))
    from_file = client.build(path, **options)
    _assert_same_tree(from_file, reference)
    assert _comparable(from_file.stats) == json.loads(json.dumps(_comparable(reference.stats)))
    from_array = client.build(triangles, **options)  # raw triangles on the wire
    _assert_same_tree(from_array, reference)


def test_a_large_ply_file_equals_the_local_build(client: Client, tmp_path: Path) -> None:
    """Over 1 MiB: the numpy PLY reader, the streamed answer, the pooled buffers."""
    triangles = random_soup(40_000, seed=12)
    path = tmp_path / "big.ply"
    path.write_bytes(_ply_bytes(triangles))
    assert path.stat().st_size >= 1 << 20
    _assert_same_tree(client.build(path), _local(triangles))


def _server_timing(response: httpx.Response) -> dict[str, float]:
    """``Server-Timing`` as {name: milliseconds}, every span described."""
    spans = {}
    for part in response.headers["Server-Timing"].split(", "):
        name, duration, description = part.split(";")
        assert duration.startswith("dur=") and description.startswith('desc="'), part
        spans[name] = float(duration[4:])
    return spans


@pytest.mark.parametrize(("triangles", "fmt"), [(300, "raw"), (300, "ply"), (30000, "raw"),
                                                (30000, "ply"), (70000, "raw")])
def test_server_timing_names_the_phases_of_a_build(server: Server, triangles: int,
                                                   fmt: str) -> None:
    """Small bodies are parsed and encoded on the event loop, larger ones in threads, the
    largest answers sent while they are written: all answer the local engine's tree, with
    the same phases in ``Server-Timing``."""
    soup = random_soup(triangles, seed=21 + (fmt == "ply"))  # each a miss (cache on)
    body, content_type = ((soup.astype("<f4").tobytes(), "application/x-clbvh-triangles")
                          if fmt == "raw" else (_ply_bytes(soup), "model/ply"))
    response = httpx.post(f"{server.url}/v1/bvh", content=body, timeout=120,
                          headers={"Content-Type": content_type})
    assert response.status_code == 200, response.text
    from clbvh.client import BVH

    _assert_same_tree(BVH.from_bytes(response.content), _local(soup))
    spans = _server_timing(response)
    assert next(iter(spans)) == "clbvh"  # the total first, as before the phases
    assert {"read", "parse", "build", "device", "encode", "store", "answer"} <= set(spans)
    total = 1000 * float(response.headers["X-Clbvh-Server-Seconds"])
    assert spans["clbvh"] == pytest.approx(total, abs=2e-3)
    # The phases after the body add up to the total; the device's time is part of build.
    after_body = sum(v for k, v in spans.items() if k not in ("clbvh", "read", "device"))
    assert after_body == pytest.approx(total, abs=0.02)  # rounding of the spans only
    assert 0 < spans["device"] <= spans["build"]


def test_stats_only(client: Client, server: Server) -> None:
    triangles = sphere_triangles(3)
    reference = _local(triangles)
    stats = client.stats(triangles)
    assert stats["triangles"] == len(triangles)
    assert _comparable(stats) == json.loads(json.dumps(_comparable(reference.stats)))
    raw = httpx.post(f"{server.url}/v1/bvh", params={"stats_only": "true"},
                     content=triangles.astype("<f4").tobytes(),
                     headers={"Content-Type": "application/x-clbvh-triangles"}, timeout=60)
    assert raw.status_code == 200 and raw.headers["content-type"] == "application/json"
    assert raw.json()["sah_cost"] == stats["sah_cost"]


def _bad_ply_index() -> bytes:
    return (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            b"property float z\nelement face 2\nproperty list uchar int vertex_indices\n"
            b"end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n3 0 1 7\n")


def _big_bad_ply(problem: str) -> bytes:
    """A binary PLY over 1 MiB (the numpy reader's layout) with one bad face: the answer
    must name it as for a small one."""
    data = bytearray(_ply_bytes(random_soup(40_000, seed=5)))
    assert len(data) > 1 << 20 and data.startswith(b"ply")
    faces_at = data.index(b"end_header\n") + 11 + 12 * 3 * 40_000
    if problem == "index":  # face 31 names vertex 120000, one past the last
        data[faces_at + 13 * 31 + 1: faces_at + 13 * 31 + 5] = np.int32(120_000).tobytes()
    else:  # a NaN y of triangle 17's second corner
        vertex_at = data.index(b"end_header\n") + 11 + 12 * (3 * 17 + 1) + 4
        data[vertex_at: vertex_at + 4] = np.float32(np.nan).tobytes()
    return bytes(data)


def _nan_triangles() -> bytes:
    triangles = random_soup(20, seed=3)
    triangles[[4, 9], 1, 2] = np.nan
    return triangles.tobytes()


RAW = "application/x-clbvh-triangles"
OCTET = "application/octet-stream"
BAD_INPUTS = [
    # (name, params, content type, body, status, kind, words in the message, details)
    ("garbage", {"format": "ply"}, OCTET, b"\x00\xffgarbage" * 50, 400, "unreadable_mesh",
     "PLY", {}),
    ("garbage-unknown", {}, OCTET, b"\x01\x02 not a mesh \x03" * 10, 400,
     "unsupported_format", "format", {}),
    ("truncated-ply", {"format": "ply"}, OCTET, _ply_bytes(random_soup(50))[:700], 400,
     "unreadable_mesh", "truncated", {}),
    ("unknown-format", {"format": "xyz"}, OCTET, b"whatever", 400, "unsupported_format",
     "'xyz'", {"format": "xyz"}),
    ("unknown-content-type", {}, "image/png", b"\x89PNG", 400, "unsupported_format",
     "image/png", {}),
    ("nan", {}, RAW, _nan_triangles(), 400, "non_finite_coordinates", "NaN",
     {"triangles": [4, 9], "count": 2}),
    ("index", {"format": "ply"}, OCTET, _bad_ply_index(), 400, "index_out_of_range",
     "do not exist", {"triangles": [1]}),
    ("index-big-ply", {"format": "ply"}, OCTET, _big_bad_ply("index"), 400,
     "index_out_of_range", "do not exist", {"triangles": [31]}),
    ("nan-big-ply", {"format": "ply"}, OCTET, _big_bad_ply("nan"), 400,
     "non_finite_coordinates", "NaN", {"triangles": [17], "count": 1}),
    ("empty-mesh", {"format": "ply"}, OCTET,
     b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
     b"property float z\nelement face 0\nproperty list uchar int vertex_indices\n"
     b"end_header\n0 0 0\n1 0 0\n0 1 0\n", 400, "empty_mesh", "no", {}),
    ("zero-triangles", {}, RAW, b"", 400, "empty_mesh", "no triangles", {}),
    ("raw-length", {}, RAW, b"\x00" * 40, 400, "unreadable_mesh", "36 bytes", {}),
    ("bins", {"bins": "1"}, RAW, random_soup(5).tobytes(), 422, "invalid_option", "bins",
     {"option": "bins"}),
    ("bins-text", {"bins": "many"}, RAW, random_soup(5).tobytes(), 422, "invalid_option",
     "bins", {"option": "bins"}),
    ("method", {"method": "magic"}, RAW, random_soup(5).tobytes(), 422, "invalid_option",
     "method", {"option": "method"}),
    ("c_trav", {"c_trav": "-1"}, RAW, random_soup(5).tobytes(), 422, "invalid_option",
     "c_trav", {"option": "c_trav"}),
    ("typo", {"max_leaf": "4"}, RAW, random_soup(5).tobytes(), 422, "invalid_option",
     "max_leaf", {"option": "max_leaf"}),
]


def test_every_bad_input_gets_its_4xx_and_a_good_build_still_works(
        client: Client, server: Server) -> None:
    with httpx.Client(base_url=server.url, timeout=60) as http:
        for name, params, content_type, body, status, kind, words, details in BAD_INPUTS:
            response = http.post("/v1/bvh", params=params, content=body,
                                 headers={"Content-Type": content_type})
            assert response.status_code == status, (name, response.text)
            assert response.headers["content-type"] == "application/json", name
            payload = response.json()
            assert payload["error"] == kind, (name, payload)
            assert words in payload["message"], (name, payload)
            for key, value in details.items():
                assert payload[key] == value, (name, key, payload)
    # The client maps them to its typed exceptions.
    bad = random_soup(8, seed=4)
    bad[2, 0, 0] = np.inf
    with pytest.raises(MeshRejected) as info:
        client.build(bad)
    assert info.value.kind == "non_finite_coordinates" and info.value.details["triangles"] == [2]
    with pytest.raises(OptionRejected) as info:
        client.build(random_soup(8), max_leaf_size=0)
    assert info.value.details["option"] == "max_leaf_size"
    # drop_invalid turns the NaN mesh into a build of the rest.
    dropped = client.stats(np.frombuffer(_nan_triangles(), np.float32).reshape(-1, 3, 3),
                           drop_invalid=True)
    assert dropped["triangles"] == 18 and dropped["dropped_triangles"] == 2
    # After all that, a good build still works and is right.
    triangles = sphere_triangles(2)
    _assert_same_tree(client.build(triangles), _local(triangles))
    assert server.process.poll() is None


def test_concurrent_clients_all_get_correct_trees(server: Server) -> None:
    meshes = [random_soup(400 + 150 * i, seed=100 + i) for i in range(4)]
    references = [_local(m) for m in meshes]

    def worker(thread: int) -> int:
        with Client(server.url, timeout=120.0,
                    retries=RetryPolicy(retries=20, backoff=0.2, total=100.0)) as c:
            for round_ in range(3):
                k = (thread + round_) % len(meshes)
                _assert_same_tree(c.build(meshes[k]), references[k])
        return thread

    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        futures = [pool.submit(worker, t) for t in range(8)]
        done = [f.result(timeout=180) for f in futures]
    assert sorted(done) == list(range(8))


# ------------------------------------------------------------------------------ limits, keys


def _raw_request(url: str, head: str, body: bytes = b"", timeout: float = 20.0) -> tuple[
        int, dict]:
    """Send ``head`` (request line + headers) and ``body`` on a socket, return the status
    and JSON body of the response, without ever sending more than given."""
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=timeout) as sock:
        sock.sendall(head.encode() + b"\r\n" + body)
        data = b""
        while b"\r\n\r\n" not in data or len(data) < data.find(b"\r\n\r\n") + 4 + int(
                _header(data, "content-length") or 0):
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    status = int(data.split(b" ", 2)[1])
    return status, json.loads(data.split(b"\r\n\r\n", 1)[1] or b"{}")


def _header(data: bytes, name: str) -> str | None:
    for line in data.split(b"\r\n\r\n", 1)[0].split(b"\r\n")[1:]:
        key, _, value = line.decode("latin-1").partition(":")
        if key.strip().lower() == name:
            return value.strip()
    return None


def test_body_over_the_limit_is_refused_without_reading_it(guarded: Server) -> None:
    auth = f"Authorization: Bearer {KEY}\r\n"
    # Declared too large: refused from the header alone, no byte of the body sent.
    status, body = _raw_request(guarded.url, (
        "POST /v1/bvh HTTP/1.1\r\nHost: x\r\nContent-Type: application/x-clbvh-triangles\r\n"
        f"{auth}Content-Length: 5000000000\r\n"))
    assert status == 413 and body["error"] == "body_too_large"
    assert body["max_body_bytes"] == 20000
    # Streamed (chunked, no length): refused once 20 000 bytes have arrived; the client
    # never sends the rest (nor the final chunk), so the server cannot have read it all.
    chunk = b"\x00" * 4096
    chunks = b"".join(b"%x\r\n%s\r\n" % (len(chunk), chunk) for _ in range(6))
    status, body = _raw_request(guarded.url, (
        "POST /v1/bvh HTTP/1.1\r\nHost: x\r\nContent-Type: application/x-clbvh-triangles\r\n"
        f"{auth}Transfer-Encoding: chunked\r\n"), chunks)
    assert status == 413 and body["error"] == "body_too_large"
    # The triangle limit (400) is a 413 too, and a small build still works.
    with Client(guarded.url, api_key=KEY, retries=0) as c:
        response = httpx.post(f"{guarded.url}/v1/bvh", content=random_soup(401).tobytes(),
                              headers={"Content-Type": RAW, "Authorization": f"Bearer {KEY}"})
        assert response.status_code == 413 and response.json()["error"] == "mesh_too_large"
        assert response.json()["max_triangles"] == 400
        assert c.stats(random_soup(400))["triangles"] == 400


def test_api_keys(guarded: Server) -> None:
    mesh = random_soup(30).tobytes()
    headers = {"Content-Type": RAW}
    missing = httpx.post(f"{guarded.url}/v1/bvh", content=mesh, headers=headers)
    assert missing.status_code == 401 and missing.json()["error"] == "unauthorized"
    assert missing.headers["www-authenticate"] == "Bearer"
    wrong = httpx.post(f"{guarded.url}/v1/bvh", content=mesh,
                       headers={**headers, "Authorization": "Bearer first-key-but-longer"})
    assert wrong.status_code == 401
    assert httpx.get(f"{guarded.url}/v1/devices").status_code == 401
    for key in ("first-key", KEY):  # every configured key works, blanks trimmed
        ok = httpx.post(f"{guarded.url}/v1/bvh", content=mesh, params={"stats_only": "true"},
                        headers={**headers, "Authorization": f"Bearer {key}"}, timeout=60)
        assert ok.status_code == 200 and ok.json()["triangles"] == 30
    assert httpx.get(f"{guarded.url}/health").status_code == 200
    with Client(guarded.url, retries=0) as anonymous, pytest.raises(Unauthorized):
        anonymous.devices()
    with Client(guarded.url, api_key=KEY) as c:
        assert len(c.devices()) >= 1


# ------------------------------------------------------------------------------ queue

#: A build that keeps the single device busy for a second or more, whatever the engine's
#: speed: the exact sweep (several times slower than binning) over half a million triangles.
BLOCKER_TRIANGLES = 500_000
#: A build that keeps the device busy for a few seconds (the exact sweep level by level, its
#: slowest form), so the tests' steps fit inside it.
BLOCKER_PARAMS = {"stats_only": "true", "method": "sweep", "subtree_threshold": "0"}


def test_overfull_queue_gets_503_and_client_retries_absorb_them(tiny_queue: Server) -> None:
    """queue_size=1 on one device: one build running + one queued; the rest get 503."""
    url = tiny_queue.url
    blocker = random_soup(BLOCKER_TRIANGLES, seed=5).tobytes()
    small = random_soup(300, seed=6)
    reference = _local(small)

    def post_blocker() -> int:
        return httpx.post(f"{url}/v1/bvh", content=blocker, params=BLOCKER_PARAMS,
                          headers={"Content-Type": RAW}, timeout=120).status_code

    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        running = pool.submit(post_blocker)
        _wait_for(lambda: _in_flight(url) == 1, what="the blocker to start")
        raw = [pool.submit(httpx.post, f"{url}/v1/bvh", content=small.tobytes(),
                           headers={"Content-Type": RAW}, timeout=120) for _ in range(3)]
        responses = [f.result(timeout=120) for f in raw]
        statuses = sorted(r.status_code for r in responses)
        assert statuses.count(503) >= 2, statuses  # one may take the single queue slot
        busy = next(r for r in responses if r.status_code == 503)
        assert busy.headers["retry-after"] == "1" and busy.json()["error"] == "busy"
        assert running.result(timeout=120) == 200

        # The same overload through the client: its retries absorb the 503s.
        running = pool.submit(post_blocker)
        _wait_for(lambda: _in_flight(url) == 1, what="the blocker to start")

        def retried() -> None:
            with Client(url, timeout=120.0,
                        retries=RetryPolicy(retries=60, total=150.0, jitter=0.5)) as c:
                _assert_same_tree(c.build(small), reference)

        clients = [pool.submit(retried) for _ in range(4)]
        for f in clients:
            f.result(timeout=180)
        assert running.result(timeout=120) == 200
    metrics = _metrics(url)
    assert metrics[("clbvh_errors_total", (("kind", "busy"),))] >= 2
    assert metrics[("clbvh_builds_total", (("outcome", "ok"),))] >= 7


def test_disconnected_client_cancels_its_queued_build(tiny_queue: Server) -> None:
    url = tiny_queue.url
    blocker = random_soup(BLOCKER_TRIANGLES, seed=7).tobytes()
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        running = pool.submit(httpx.post, f"{url}/v1/bvh", content=blocker,
                              params=BLOCKER_PARAMS, headers={"Content-Type": RAW},
                              timeout=120)
        _wait_for(lambda: _in_flight(url) == 1, what="the blocker to start")
        body = random_soup(50).tobytes()
        sock = socket.create_connection(("127.0.0.1", int(url.rsplit(":", 1)[1])))
        sock.sendall((f"POST /v1/bvh HTTP/1.1\r\nHost: x\r\nContent-Type: {RAW}\r\n"
                      f"Content-Length: {len(body)}\r\n\r\n").encode() + body)
        queued = ("clbvh_queue_depth", ())
        _wait_for(lambda: _metrics(url)[queued] == 1, what="the build to be queued")
        sock.close()  # the client goes away while its build waits
        _wait_for(lambda: _metrics(url)[queued] == 0, timeout=10, what="the cancellation")
        assert _in_flight(url) == 1, "the blocker should still be running"
        assert running.result(timeout=120).status_code == 200


# ------------------------------------------------------------------------------ the rest


def test_metrics_count_builds_and_errors(client: Client, server: Server) -> None:
    before = _metrics(server.url)
    ok, bad = ("clbvh_builds_total", (("outcome", "ok"),)), \
        ("clbvh_errors_total", (("kind", "unreadable_mesh"),))
    client.stats(random_soup(64))
    httpx.post(f"{server.url}/v1/bvh?format=stl", content=b"nonsense")
    after = _metrics(server.url)
    assert after[ok] == before.get(ok, 0) + 1
    assert after[bad] == before.get(bad, 0) + 1
    assert after[("clbvh_build_triangles_count", ())] >= 1
    assert ("clbvh_queue_depth", ()) in after
    assert ("clbvh_device_in_flight", (("device", "0"),)) in after


def test_devices_health_ready_docs_and_logs(client: Client, server: Server) -> None:
    devices = client.devices()
    assert devices and {"index", "name", "compute_units", "sub_device", "in_flight",
                        "healthy"} <= set(devices[0])
    assert devices[0]["healthy"] is True and devices[0]["compute_units"] >= 1
    assert httpx.get(f"{server.url}/health").json() == {"status": "ok"}
    assert httpx.get(f"{server.url}/ready").json()["ready"] is True
    assert httpx.get(f"{server.url}/docs").status_code == 200
    assert "/v1/bvh" in httpx.get(f"{server.url}/openapi.json").json()["paths"]
    missing = httpx.get(f"{server.url}/v2/nothing")
    assert missing.status_code == 404 and missing.json()["error"] == "not_found"
    client.stats(random_soup(10))

    def access_lines() -> list[dict]:
        return [json.loads(line) for line in server.log().splitlines() if line.startswith("{")]

    def small_builds(lines: list[dict]) -> list[dict]:
        return [r for r in lines if r["path"] == "/v1/bvh" and r["status"] == 200
                and r["triangles"] == 10]

    # The access line is written after the answer's last byte: it may lag the client a bit.
    deadline = time.monotonic() + 10
    while not small_builds(lines := access_lines()) and time.monotonic() < deadline:
        time.sleep(0.05)
    builds = small_builds(lines)
    assert builds and builds[-1]["bytes_in"] == 360
    assert {"method", "seconds", "bytes_out", "error"} <= set(builds[-1])
    errors = [r for r in lines if r["status"] == 404]
    assert errors and errors[-1]["error"] == "not_found"


# ------------------------------------------------------------------------------ scheduler


def _fake_devices(n: int) -> list[SimpleNamespace]:
    return [SimpleNamespace(index=i, name=f"fake{i}") for i in range(n)]


def test_scheduler_retries_a_failed_device_elsewhere_and_cancels_queued_jobs() -> None:
    from clbvh.service.http.metrics import Metrics
    from clbvh.service.http.scheduler import Busy, Scheduler

    release = threading.Event()
    calls: list[tuple[str, int]] = []

    def build(triangles, options, device, cancel=None):
        calls.append((triangles, device.index))
        if triangles == "fails-on-0" and device.index == 0:
            raise DeviceError("simulated device loss")
        if triangles == "block":
            release.wait(10)
        if triangles in ("a", "b"):
            time.sleep(0.2)  # both still loaded when the second one is placed
        if triangles == "until-cancelled":
            assert cancel is not None and cancel.wait(10), "cancel was never set"
            raise RuntimeError("stopped between levels")  # what the engine does
        return (triangles, device.index)

    async def scenario() -> None:
        metrics = Metrics()
        devices = _fake_devices(2)
        scheduler = Scheduler(devices, queue_size=1, metrics=metrics, build=build)
        scheduler.start()
        try:
            # Least loaded: two jobs in parallel land on different devices.
            results = await asyncio.gather(scheduler.submit("a"), scheduler.submit("b"))
            assert sorted(d for _, d in results) == [0, 1]
            # A device error takes device 0 (idle, the lowest index: first pick) out of
            # rotation and the job succeeds on device 1.
            assert [scheduler.in_flight(d) for d in devices] == [0, 0]
            assert await scheduler.submit("fails-on-0") == ("fails-on-0", 1)
            assert not scheduler.is_healthy(devices[0]) and ("fails-on-0", 0) in calls
            assert scheduler.healthy_devices() == [devices[1]]
            assert metrics.device_failures.labels("0")._value.get() == 1
        finally:
            scheduler.close()

        # One device, one queue slot: running + queued fill it; a third is Busy; a
        # cancelled queued job gives its slot back and never runs.
        single = _fake_devices(1)
        scheduler = Scheduler(single, queue_size=1, metrics=metrics, build=build)
        scheduler.start()
        try:
            blocked = asyncio.ensure_future(scheduler.submit("block"))
            while scheduler.in_flight(single[0]) != 1:
                await asyncio.sleep(0.01)
            queued = asyncio.ensure_future(scheduler.submit("queued"))
            await asyncio.sleep(0.05)
            assert scheduler.pending == 1
            with pytest.raises(Busy) as info:
                await scheduler.submit("third")
            assert info.value.details["retry_after"] == scheduler.retry_after
            queued.cancel()
            with pytest.raises(asyncio.CancelledError):
                await queued
            assert scheduler.pending == 0
            after = asyncio.ensure_future(scheduler.submit("after"))
            await asyncio.sleep(0.05)
            assert scheduler.pending == 1
            release.set()
            assert await blocked == ("block", 0)
            assert await after == ("after", 0)
            assert ("queued", 0) not in calls  # the cancelled job never ran
            # A running build gets its cancel event set and frees the device.
            running = asyncio.ensure_future(scheduler.submit("until-cancelled"))
            while scheduler.in_flight(single[0]) != 1:
                await asyncio.sleep(0.01)
            running.cancel()
            with pytest.raises(asyncio.CancelledError):
                await running
            while scheduler.in_flight(single[0]):
                await asyncio.sleep(0.01)
            assert await scheduler.submit("next") == ("next", 0)
            assert scheduler.is_healthy(single[0])  # a cancel is not a device failure
        finally:
            release.set()
            scheduler.close()

    asyncio.run(asyncio.wait_for(scenario(), 30))


def test_the_scheduler_runs_other_device_work_like_a_build() -> None:
    """A refit is device work on the scheduler: run by the device's worker (counted in its
    ``in_flight``), retried elsewhere after a device error that takes the device out of
    rotation, and admitted against the same queue as builds."""
    from clbvh.service.http.scheduler import Busy, Scheduler

    release = threading.Event()

    def build(triangles, options, device, cancel=None):
        release.wait(10)
        return (triangles, device.index)

    async def scenario() -> None:
        devices = _fake_devices(2)
        scheduler = Scheduler(devices, queue_size=1, build=build)
        scheduler.start()
        ran: list[tuple[int, str, int]] = []

        def work(device):
            ran.append((device.index, threading.current_thread().name,
                        scheduler.in_flight(device)))
            if device.index == 0:
                raise DeviceError("simulated device loss during a refit")
            return "refit"

        try:
            assert await scheduler.run(work) == "refit"
            assert ran == [(0, "clbvh-device-0", 1), (1, "clbvh-device-1", 1)]
            assert not scheduler.is_healthy(devices[0])
            assert [scheduler.in_flight(d) for d in devices] == [0, 0]
            # One healthy device left; two admission slots (queue_size x devices): a
            # running build, then a queued refit and a queued build fill them.
            blocked = asyncio.ensure_future(scheduler.submit("block"))
            while scheduler.in_flight(devices[1]) != 1:
                await asyncio.sleep(0.01)
            queued = [asyncio.ensure_future(scheduler.run(work)),
                      asyncio.ensure_future(scheduler.submit("queued"))]
            while scheduler.pending != 2:
                await asyncio.sleep(0.01)
            with pytest.raises(Busy):
                await scheduler.run(work)
            release.set()
            assert await blocked == ("block", 1)
            assert await asyncio.gather(*queued) == ["refit", ("queued", 1)]
        finally:
            release.set()
            scheduler.close()

    asyncio.run(asyncio.wait_for(scenario(), 30))


def test_a_parent_a_pool_build_reports_failed_is_excluded_from_later_pool_builds() -> None:
    """The engine reports the devices a pool build lost (a sub-devices' parent too); the
    scheduler keeps them out of rotation and tells later pool builds to leave them out."""
    from clbvh.service.http.scheduler import Scheduler

    parent = SimpleNamespace(index=-1, name="parent")
    devices = [SimpleNamespace(index=i, name=f"sub{i}", parent=parent) for i in range(2)]
    calls: list[dict] = []

    def build(triangles, options, device, cancel=None, devices=None, exclude=()):
        calls.append({"pool": [d.index for d in devices or []],
                      "exclude": [d.index for d in exclude]})
        lost = [{"index": -1, "name": "parent", "phase": "whole", "error": "simulated"}]
        return SimpleNamespace(stats={"device_failures": lost if len(calls) == 1 else []})

    async def scenario() -> None:
        scheduler = Scheduler(devices, build=build, shared_min_triangles=10)
        scheduler.start()
        try:
            mesh = np.zeros((10, 3, 3), np.float32)
            await scheduler.submit(mesh)
            assert not scheduler.is_healthy(parent)
            assert scheduler.healthy_devices() == devices  # its sub-devices still serve
            await scheduler.submit(mesh)
        finally:
            scheduler.close()

    asyncio.run(asyncio.wait_for(scenario(), 30))
    assert calls == [{"pool": [0, 1], "exclude": []}, {"pool": [0, 1], "exclude": [-1]}]


def test_an_unexpected_exception_is_a_json_500(monkeypatch: pytest.MonkeyPatch) -> None:
    """The safety net: a bug (not bad input) still answers JSON, never a bare traceback."""
    from clbvh.service.http import body as body_module
    from clbvh.service.http.app import create_app
    from clbvh.service.http.settings import Settings

    def broken(*args: object, **kwargs: object) -> None:
        raise RuntimeError("a bug in the parser")

    monkeypatch.setattr(body_module, "load_triangles", broken)

    async def post() -> httpx.Response:
        transport = httpx.ASGITransport(app=create_app(Settings()),
                                        raise_app_exceptions=False)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:
            return await http.post("/v1/bvh", content=random_soup(3).tobytes(),
                                   headers={"Content-Type": RAW})

    response = asyncio.run(post())
    assert response.status_code == 500
    assert response.json()["error"] == "internal_error"
    assert "a bug in the parser" in response.json()["message"]


def test_a_streamed_answer_cut_by_a_server_failure_is_a_client_error(monkeypatch):
    """A large answer starts before its statistics exist; if they fail (an engine bug, here
    injected), the answer is cut, the client raises a typed error instead of decoding a
    partial tree or hanging, the failure is logged, and the next build is whole. A real
    uvicorn server in this process, so the failure can be injected."""
    import uvicorn
    from clbvh.client import FormatError, TransportError
    from clbvh.service.engine import api as engine
    from clbvh.service.http.app import create_app
    from clbvh.service.http.settings import Settings
    from clbvh.service.http.streaming import STREAM_TRIANGLES

    real = engine.finish_statistics
    calls: list[int] = []

    def fails_once(result, options, *args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("injected: the statistics failed")
        return real(result, options, *args, **kwargs)

    port = _free_port()
    app = create_app(Settings(host="127.0.0.1", port=port, cache_bytes=0))
    uvicorn_server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port,
                                                   log_level="critical", lifespan="on"))
    thread = threading.Thread(target=uvicorn_server.run, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + STARTUP_TIMEOUT
        while not uvicorn_server.started or httpx.get(f"{url}/ready").status_code != 200:
            assert time.monotonic() < deadline and thread.is_alive(), "server not ready"
            time.sleep(0.1)
        # Only now: the device's warm-up build at startup computes statistics too.
        monkeypatch.setattr(engine, "finish_statistics", fails_once)
        triangles = random_soup(STREAM_TRIANGLES + 1000, seed=17)
        logged: list[str] = []
        handler = logging.Handler(logging.ERROR)
        handler.emit = lambda record: logged.append(record.getMessage())  # type: ignore
        logging.getLogger("clbvh.service").addHandler(handler)  # it does not propagate
        with Client(url, timeout=60, retries=0) as client:
            try:
                with pytest.raises((TransportError, FormatError)):
                    client.build(triangles)
            finally:
                logging.getLogger("clbvh.service").removeHandler(handler)
            assert "writing a blob or its statistics failed" in logged
            bvh = client.build(triangles)  # the server is fine, the next answer whole
            assert bvh.node_count == bvh.stats["node_count"] and len(calls) == 2
            assert httpx.get(f"{url}/health").status_code == 200
    finally:
        uvicorn_server.should_exit = True
        thread.join(timeout=15)
