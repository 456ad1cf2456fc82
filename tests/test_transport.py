"""The clients' default transports (client/transport.py): large answers are read in large
pieces, small ones as before, and the bytes are httpx's bytes."""

from __future__ import annotations

import asyncio
import hashlib
import http.server
import threading
from collections.abc import Iterator

import httpcore
import httpx
import pytest
from clbvh.client import AsyncClient, Client
from clbvh.client import transport as large
from clbvh.client.transport import (
    MAX_READ_BYTES,
    AsyncLargeReadTransport,
    LargeReadTransport,
)

BODY = hashlib.sha256(b"clbvh").digest() * (5 * (1 << 20) // 32)  # 5 MiB, not all alike


class _Handler(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def do_GET(self) -> None:
        body = BODY if self.path == "/big" else b"small"
        self.send_response(200)
        self.send_header("Content-Type", "application/octet-stream")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture(scope="module")
def server() -> Iterator[str]:
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}"
    finally:
        httpd.shutdown()
        httpd.server_close()


def test_read_sizes_grow_after_full_reads_and_shrink_after_nearly_empty_ones() -> None:
    size = large._ReadSize()
    asked = []
    # Share of the ask each read brings: full ones, a short but sizeable one, tiny ones.
    for share in (1, 1, 1, 1, 1, 1, 0.5, 0.1, 0.1, 0.1, 0.1, 0.1, 1):
        ask = size.ask(64 << 10)
        asked.append(ask)
        size.got(ask, int(ask * share))
    kib = [a >> 10 for a in asked]
    assert kib == [64, 128, 256, 512, 1024, 1024, 1024, 1024, 512, 256, 128, 64, 64]
    assert max(asked) == MAX_READ_BYTES


@pytest.fixture()
def reads(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The sizes the transports' streams ask their sockets for."""
    asked: list[int] = []
    ask = large._ReadSize.ask

    def recording(self: large._ReadSize, max_bytes: int) -> int:
        asked.append(ask(self, max_bytes))
        return asked[-1]

    monkeypatch.setattr(large._ReadSize, "ask", recording)
    return asked


def test_a_large_answer_is_read_in_large_pieces(server: str, reads: list[int]) -> None:
    with httpx.Client(transport=LargeReadTransport()) as client:
        assert client.get(f"{server}/big").content == BODY
        big = list(reads)
        reads.clear()
        assert client.get(f"{server}/small").content == b"small"  # the same connection
    assert max(big) == MAX_READ_BYTES
    # Far fewer rounds than 64 KiB reads (80): how full each read comes back depends on how
    # far the server thread is ahead (a loaded CI machine gave 23 rounds), so the bound
    # leaves room for that and fails only if the reads do not grow.
    assert len(big) < len(BODY) // (64 << 10) // 2
    assert reads and max(reads) <= MAX_READ_BYTES


def test_the_async_transport_reads_the_same_way(server: str, reads: list[int]) -> None:
    async def fetch() -> bytes:
        async with httpx.AsyncClient(transport=AsyncLargeReadTransport()) as client:
            return (await client.get(f"{server}/big")).content

    assert asyncio.run(fetch()) == BODY
    # asyncio's transport hands over what it has read (its own reads are 256 KiB at most),
    # so the asks grow less far than the sync ones, but past httpcore's 64 KiB.
    assert max(reads) > 64 << 10


def test_the_clients_use_them_unless_given_a_transport() -> None:
    with Client("http://127.0.0.1:9") as client:
        transport = client._http._transport
        assert isinstance(transport, LargeReadTransport)
        assert isinstance(transport._pool._network_backend, large.LargeReadBackend)
    mock = httpx.MockTransport(lambda request: httpx.Response(200))
    with Client("http://127.0.0.1:9", transport=mock) as client:
        assert client._http._transport is mock
    aclient = AsyncClient("http://127.0.0.1:9")
    assert isinstance(aclient._http._transport, AsyncLargeReadTransport)
    asyncio.run(aclient.aclose())


def test_with_a_proxy_it_is_httpx_own_transport() -> None:
    transport = LargeReadTransport(proxy="http://127.0.0.1:9")
    assert isinstance(transport._pool, httpcore.HTTPProxy)
    transport.close()
