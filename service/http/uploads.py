"""Request bodies in flight: admitted against a memory budget, and timed while they arrive.

:class:`UploadGuard` (pure ASGI middleware) wraps every request's ``receive``:

* the first read of a body reserves its declared ``Content-Length`` from the
  :class:`BodyBudget` (a chunked body reserves its bytes as they arrive); an upload the
  budget cannot hold is refused with ``BodyBudgetExhausted`` (503, ``Retry-After``)
  before its body is read (one that could never fit is a 413), and the reservation is
  given back when the request ends;
* every read while the body is incomplete waits at most ``body_idle_timeout_seconds``, and
  once that grace has passed the body must keep up ``body_min_bytes_per_second`` on average:
  otherwise ``BodyTimeout`` (408);
* an answer that starts before its body was read whole (an early refusal) carries
  ``Connection: close``, so the server stops reading what the client still sends.

The errors are raised inside the route's read, so the app's error handlers answer them like
any other (JSON body, metrics, access log).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from typing import Any

from .errors import BodyBudgetExhausted, BodyTimeout, BodyTooLarge


class BodyBudget:
    """Bytes reserved by the request bodies in flight, at most ``total`` (event-loop only)."""

    def __init__(self, total: int) -> None:
        self.total = total
        self.reserved = 0

    def try_reserve(self, nbytes: int) -> bool:
        if self.reserved + nbytes > self.total:
            return False
        self.reserved += nbytes
        return True

    def release(self, nbytes: int) -> None:
        self.reserved -= nbytes


def _declared_length(scope: dict) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            try:
                return max(int(value), 0)
            except ValueError:
                return None
    return None


class UploadGuard:
    """The middleware of the module docstring; ``on_change(reserved)`` hears every change of
    the budget (a metrics gauge)."""

    def __init__(self, app: Callable[..., Awaitable[None]], *, budget: BodyBudget,
                 idle_seconds: float, min_bytes_per_second: float, retry_after: int,
                 on_change: Callable[[int], None] | None = None) -> None:
        self.app = app
        self.budget = budget
        self.idle_seconds = idle_seconds
        self.min_rate = min_bytes_per_second
        self.retry_after = retry_after
        self.on_change = on_change or (lambda reserved: None)

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _declared_length(scope)
        budget = self.budget
        body: dict[str, Any] = {"reserved": 0, "received": 0, "complete": False,
                                "started": None}

        def reserve(nbytes: int) -> None:
            if body["reserved"] + nbytes > budget.total:  # would never be admitted
                raise BodyTooLarge(
                    f"the body needs {body['reserved'] + nbytes} bytes, more than the "
                    f"{budget.total} the server admits for all bodies in flight",
                    bytes=body["reserved"] + nbytes, body_budget_bytes=budget.total)
            if nbytes and not budget.try_reserve(nbytes):
                raise BodyBudgetExhausted(
                    f"the request bodies in flight hold {budget.reserved} of the "
                    f"{budget.total} bytes the server admits; this one needs {nbytes} more. "
                    f"Retry in {self.retry_after} s", retry_after=self.retry_after,
                    body_budget_bytes=budget.total)
            body["reserved"] += nbytes
            self.on_change(budget.reserved)

        async def guarded_receive() -> dict:
            if body["complete"]:
                return await receive()  # after the body: disconnect notices, untimed
            now = time.monotonic()
            if body["started"] is None:
                body["started"] = now
                reserve(declared or 0)
            wait = self.idle_seconds
            reason = f"nothing arrived for {self.idle_seconds:g} s"
            if self.min_rate > 0:
                due = body["started"] + self.idle_seconds + body["received"] / self.min_rate
                if due - now < wait:
                    wait = due - now
                    reason = f"it arrives slower than {self.min_rate:g} bytes/s"
            try:
                if wait <= 0:
                    raise TimeoutError
                async with asyncio.timeout(wait):
                    message = await receive()
            except TimeoutError:
                raise BodyTimeout(
                    f"the server stopped waiting for the request body: {reason} "
                    f"({body['received']} bytes received)", received_bytes=body["received"],
                    body_idle_timeout_seconds=self.idle_seconds,
                    body_min_bytes_per_second=self.min_rate) from None
            if message["type"] == "http.request":
                size = len(message.get("body", b""))
                body["received"] += size
                if declared is None:
                    reserve(size)  # chunked: reserved as it arrives
                body["complete"] = not message.get("more_body", False)
            else:  # http.disconnect: the route raises ClientDisconnect
                body["complete"] = True
            return message

        async def guarded_send(message: dict) -> None:
            if message["type"] == "http.response.start" and not body["complete"] and (
                    body["started"] is not None or declared):
                # Refused before the whole body came: do not read the rest.
                message = {**message, "headers": [*message.get("headers", ()),
                                                  (b"connection", b"close")]}
            await send(message)

        try:
            await self.app(scope, guarded_receive, guarded_send)
        finally:
            if body["reserved"]:
                budget.release(body["reserved"])
                self.on_change(budget.reserved)
