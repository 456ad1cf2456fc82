"""Connections that hold the server without sending a request: limited and timed.

uvicorn times idle keep-alive connections, but not a request whose line and headers arrive
one byte a second, nor headers without end, and ``limit_concurrency`` refuses only once a
request's headers are complete. :func:`guarded_protocol` subclasses uvicorn's httptools
protocol (``clbvh serve`` passes it as ``http=``) with three guards:

* a connection beyond ``max_connections`` is answered 503 (``Retry-After``) and closed as
  soon as it is accepted;
* the request line and headers must be complete ``header_timeout_seconds`` after the
  connection opened (or after the first byte of a later request on it): 408 otherwise;
* they may be at most ``max_header_bytes`` long: 431 beyond.

Each refusal is a JSON error body like the app's, then the connection is closed; it is
counted in ``clbvh_errors`` and logged as an access line (the app never sees the request).
"""

from __future__ import annotations

import asyncio
import json
import logging
from typing import Any

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from .metrics import Metrics
from .settings import Settings

access_log = logging.getLogger("clbvh.access")

_REASONS = {408: "Request Timeout", 431: "Request Header Fields Too Large",
            503: "Service Unavailable"}


def refusal(status: int, kind: str, message: str, headers: dict[str, str] | None = None,
            **details: object) -> bytes:
    """A whole HTTP/1.1 answer with the app's JSON error body, closing the connection."""
    body = json.dumps({"error": kind, "message": message, **details}).encode()
    lines = [f"HTTP/1.1 {status} {_REASONS[status]}", "content-type: application/json",
             f"content-length: {len(body)}", "connection: close",
             *(f"{name}: {value}" for name, value in (headers or {}).items())]
    return ("\r\n".join(lines) + "\r\n\r\n").encode() + body


def guarded_protocol(settings: Settings, metrics: Metrics | None = None
                     ) -> type[HttpToolsProtocol]:
    """uvicorn's httptools protocol with the module's guards, configured by ``settings``."""

    class GuardedHttpToolsProtocol(HttpToolsProtocol):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self._header_timer: asyncio.TimerHandle | None = None
            self._in_headers = True
            self._header_bytes = 0

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            if len(self.connections) > settings.max_connections:
                self._refuse(503, "too_many_connections",
                             f"the server holds its limit of {settings.max_connections} "
                             f"connections; retry in {settings.retry_after_seconds} s",
                             {"Retry-After": str(settings.retry_after_seconds)},
                             max_connections=settings.max_connections)
                return
            self._arm_header_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            self._cancel_header_timer()
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self._in_headers and not self.transport.is_closing():
                self._header_bytes += len(data)
                if self._header_bytes > settings.max_header_bytes:
                    self._refuse(431, "headers_too_large",
                                 f"the request line and headers exceed "
                                 f"{settings.max_header_bytes} bytes",
                                 max_header_bytes=settings.max_header_bytes)

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._in_headers = True
            self._header_bytes = 0
            if self._header_timer is None:
                self._arm_header_timer()

        def on_headers_complete(self) -> None:
            self._in_headers = False
            self._cancel_header_timer()
            super().on_headers_complete()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._in_headers = True  # the next bytes are a new request's (or none)
            self._header_bytes = 0

        def _arm_header_timer(self) -> None:
            self._header_timer = self.loop.call_later(settings.header_timeout_seconds,
                                                      self._header_timeout)

        def _cancel_header_timer(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _header_timeout(self) -> None:
            self._header_timer = None
            if self.transport.is_closing():
                return
            if self.cycle is not None and not self.cycle.response_complete:
                self.transport.close()  # a pipelined answer is being written: no 408 now
                return
            self._refuse(408, "header_timeout",
                         f"the request line and headers did not arrive within "
                         f"{settings.header_timeout_seconds:g} s",
                         header_timeout_seconds=settings.header_timeout_seconds)

        def _refuse(self, status: int, kind: str, message: str,
                    headers: dict[str, str] | None = None, **details: object) -> None:
            self._cancel_header_timer()
            self.transport.write(refusal(status, kind, message, headers, **details))
            self.transport.close()
            if metrics is not None:
                metrics.errors.labels(kind).inc()
                metrics.requests.labels("-", "unmatched", str(status)).inc()
            client = self.client[0] if self.client else None
            access_log.info(json.dumps({"method": None, "path": None, "status": status,
                                        "client": client, "error": kind},
                                       separators=(",", ":")))

    return GuardedHttpToolsProtocol
