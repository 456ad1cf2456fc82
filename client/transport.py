"""The clients' default httpx transports: httpx's own, reading large answers in large pieces.

Why: httpcore reads at most 64 KiB from the socket per call, and h11 turns every read into
an event; a 60 MB answer (a 1M-triangle tree) is then ~900 rounds through h11's buffer and
httpcore's event loop, about half the client's CPU for the whole request. Reads of up to
1 MiB take most of that away (bench/results/service.md is measured with these transports).

The read size is a constant of httpcore's HTTP/1.1 connection, not an option, so these
transports give httpx's connection pool a network backend (httpcore's public extension
point) whose streams ask the socket for more once a read comes back full: 64 KiB, then
twice that per full read, up to ``MAX_READ_BYTES``, and half as much after a read that
brought less than a quarter of its size, so small answers soon read as they did. (Under
asyncio a read gets what the event loop's transport has buffered, so the async pieces stay
smaller.) Everything else is ``httpx.HTTPTransport``
/ ``httpx.AsyncHTTPTransport``; with a proxy, or where httpx's transport is not built as
expected, they are exactly those.
"""

from __future__ import annotations

import typing

import httpcore
import httpx

#: The most bytes one socket read asks for.
MAX_READ_BYTES = 1 << 20
#: httpx's default connection limits (``httpx.HTTPTransport``'s).
DEFAULT_LIMITS = httpx.Limits(max_connections=100, max_keepalive_connections=20)


class _ReadSize:
    """The size of the next read: at least the caller's; doubled after a full read, up to
    ``MAX_READ_BYTES``; halved after one that brought less than a quarter of it (data
    arrives in pieces of any size, so a short read alone says little)."""

    def __init__(self) -> None:
        self.size = 0

    def ask(self, max_bytes: int) -> int:
        return max(max_bytes, self.size)

    def got(self, asked: int, received: int) -> None:
        if received == asked:
            self.size = min(2 * asked, MAX_READ_BYTES)
        elif received < asked // 4:
            self.size = asked // 2


class _Stream(httpcore.NetworkStream):
    def __init__(self, inner: httpcore.NetworkStream) -> None:
        self._inner = inner
        self._size = _ReadSize()

    def read(self, max_bytes: int, timeout: float | None = None) -> bytes:
        asked = self._size.ask(max_bytes)
        data = self._inner.read(asked, timeout)
        self._size.got(asked, len(data))
        return data

    def write(self, buffer: bytes, timeout: float | None = None) -> None:
        self._inner.write(buffer, timeout)

    def close(self) -> None:
        self._inner.close()

    def start_tls(self, ssl_context: typing.Any, server_hostname: str | None = None,
                  timeout: float | None = None) -> httpcore.NetworkStream:
        return _Stream(self._inner.start_tls(ssl_context, server_hostname, timeout))

    def get_extra_info(self, info: str) -> typing.Any:
        return self._inner.get_extra_info(info)


class _AsyncStream(httpcore.AsyncNetworkStream):
    def __init__(self, inner: httpcore.AsyncNetworkStream) -> None:
        self._inner = inner
        self._size = _ReadSize()

    async def read(self, max_bytes: int, timeout: float | None = None) -> bytes:
        asked = self._size.ask(max_bytes)
        data = await self._inner.read(asked, timeout)
        self._size.got(asked, len(data))
        return data

    async def write(self, buffer: bytes, timeout: float | None = None) -> None:
        await self._inner.write(buffer, timeout)

    async def aclose(self) -> None:
        await self._inner.aclose()

    async def start_tls(self, ssl_context: typing.Any, server_hostname: str | None = None,
                        timeout: float | None = None) -> httpcore.AsyncNetworkStream:
        return _AsyncStream(await self._inner.start_tls(ssl_context, server_hostname, timeout))

    def get_extra_info(self, info: str) -> typing.Any:
        return self._inner.get_extra_info(info)


class LargeReadBackend(httpcore.NetworkBackend):
    """httpcore's sync backend, its streams reading in growing pieces (see the module)."""

    def __init__(self, inner: httpcore.NetworkBackend | None = None) -> None:
        self._inner = inner or httpcore.SyncBackend()

    def connect_tcp(self, *args: typing.Any, **kwargs: typing.Any) -> httpcore.NetworkStream:
        return _Stream(self._inner.connect_tcp(*args, **kwargs))

    def connect_unix_socket(self, *args: typing.Any,
                            **kwargs: typing.Any) -> httpcore.NetworkStream:
        return _Stream(self._inner.connect_unix_socket(*args, **kwargs))

    def sleep(self, seconds: float) -> None:
        self._inner.sleep(seconds)


class AsyncLargeReadBackend(httpcore.AsyncNetworkBackend):
    """httpcore's async backend, its streams reading in growing pieces (see the module)."""

    def __init__(self, inner: httpcore.AsyncNetworkBackend | None = None) -> None:
        self._inner = inner or httpcore.AnyIOBackend()  # asyncio or trio

    async def connect_tcp(self, *args: typing.Any,
                          **kwargs: typing.Any) -> httpcore.AsyncNetworkStream:
        return _AsyncStream(await self._inner.connect_tcp(*args, **kwargs))

    async def connect_unix_socket(self, *args: typing.Any,
                                  **kwargs: typing.Any) -> httpcore.AsyncNetworkStream:
        return _AsyncStream(await self._inner.connect_unix_socket(*args, **kwargs))

    async def sleep(self, seconds: float) -> None:
        await self._inner.sleep(seconds)


def _pool_options(verify: typing.Any, cert: typing.Any, trust_env: bool,
                  limits: httpx.Limits, kwargs: dict[str, typing.Any]) -> dict[str, typing.Any]:
    """httpcore pool arguments as httpx's own transports give them (no proxy): ``kwargs``
    are the rest of their arguments (``uds``, ``local_address``, ``retries``,
    ``socket_options``; ``http1``/``http2`` as given)."""
    return {
        "ssl_context": httpx.create_ssl_context(verify=verify, cert=cert, trust_env=trust_env),
        "max_connections": limits.max_connections,
        "max_keepalive_connections": limits.max_keepalive_connections,
        "keepalive_expiry": limits.keepalive_expiry,
        "http1": True, "http2": False, **{k: v for k, v in kwargs.items() if k != "proxy"},
    }


def _use_large_reads(transport: typing.Any, pool_type: type, backend: typing.Any,
                     verify: typing.Any, cert: typing.Any, trust_env: bool,
                     limits: httpx.Limits, kwargs: dict[str, typing.Any]) -> None:
    """Give ``transport`` a ``pool_type`` pool on ``backend``, with the options httpx gave
    its own, when httpx built it that very pool without a proxy; else it stays plain
    httpx (and no second SSL context is made)."""
    if kwargs.get("proxy") is None and type(getattr(transport, "_pool", None)) is pool_type:
        transport._pool = pool_type(**_pool_options(verify, cert, trust_env, limits, kwargs),
                                    network_backend=backend)


class LargeReadTransport(httpx.HTTPTransport):
    """``httpx.HTTPTransport`` (HTTP/1.1, no proxy) reading large answers in large pieces."""

    def __init__(self, *, verify: typing.Any = True, cert: typing.Any = None,
                 trust_env: bool = True, limits: httpx.Limits = DEFAULT_LIMITS,
                 **kwargs: typing.Any) -> None:
        super().__init__(verify=verify, cert=cert, trust_env=trust_env, limits=limits,
                         **kwargs)
        _use_large_reads(self, httpcore.ConnectionPool, LargeReadBackend(), verify, cert,
                         trust_env, limits, kwargs)


class AsyncLargeReadTransport(httpx.AsyncHTTPTransport):
    """``httpx.AsyncHTTPTransport`` (HTTP/1.1, no proxy) reading large answers in large
    pieces."""

    def __init__(self, *, verify: typing.Any = True, cert: typing.Any = None,
                 trust_env: bool = True, limits: httpx.Limits = DEFAULT_LIMITS,
                 **kwargs: typing.Any) -> None:
        super().__init__(verify=verify, cert=cert, trust_env=trust_env, limits=limits,
                         **kwargs)
        _use_large_reads(self, httpcore.AsyncConnectionPool, AsyncLargeReadBackend(), verify,
                         cert, trust_env, limits, kwargs)
