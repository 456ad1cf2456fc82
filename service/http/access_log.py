"""One JSON access-log line and the request metrics per HTTP request, and the service's
log handlers."""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Awaitable, Callable
from typing import Any

from .metrics import Metrics

log = logging.getLogger("clbvh.service")
access_log = logging.getLogger("clbvh.access")


class AccessLog:
    """Pure ASGI middleware: one JSON log line and request metrics per HTTP request.

    Pure ASGI rather than ``BaseHTTPMiddleware`` so the body still streams chunk by chunk
    to the route (which enforces the size limit) and client disconnects reach it.
    """

    def __init__(self, app: Callable[..., Awaitable[None]], metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        info: dict[str, Any] = {"status": 500, "bytes_in": 0, "bytes_out": 0}

        async def counting_receive() -> dict:
            message = await receive()
            if message["type"] == "http.request":
                info["bytes_in"] += len(message.get("body", b""))
            return message

        async def counting_send(message: dict) -> None:
            if message["type"] == "http.response.start":
                info["status"] = message["status"]
            elif message["type"] == "http.response.body":
                info["bytes_out"] += len(message.get("body", b""))
            await send(message)

        try:
            await self.app(scope, counting_receive, counting_send)
        finally:
            self.record(scope, info, time.perf_counter() - started)

    def record(self, scope: dict, info: dict[str, Any], seconds: float) -> None:
        """The log line and the request counter of a finished request."""
        extra = scope.get("state", {})
        route = scope.get("route")
        path_template = getattr(route, "path", None) or "unmatched"
        line = {
            "method": scope["method"], "path": scope["path"], "status": info["status"],
            "bytes_in": info["bytes_in"], "bytes_out": info["bytes_out"],
            "triangles": extra.get("triangles"), "seconds": round(seconds, 6),
            "error": extra.get("error_kind"),
        }
        access_log.info(json.dumps(line, separators=(",", ":")))
        self.metrics.requests.labels(scope["method"], path_template,
                                     str(info["status"])).inc()


def configure_logging(level: str) -> None:
    """JSON access lines go to stderr as they are (the message already is the JSON)."""
    for logger in (access_log, log, logging.getLogger("clbvh.scheduler")):
        if not logger.handlers:
            handler = logging.StreamHandler(sys.stderr)
            handler.setFormatter(logging.Formatter(
                "%(message)s" if logger is access_log else "%(levelname)s %(name)s: %(message)s"))
            logger.addHandler(handler)
            logger.propagate = False
        logger.setLevel("DEBUG" if level == "trace" else level.upper())
