"""The phases of one request, for its ``Server-Timing`` and ``X-Clbvh-Server-Seconds``."""

from __future__ import annotations

import time

from fastapi.responses import Response


class Timing:
    """The phases of one request, for the ``Server-Timing`` header.

    Each ``lap`` ends a phase where the previous one ended, so the phases add up to the
    request's time; ``add`` notes a figure measured elsewhere (the device's build time,
    part of ``build``). The total span ``clbvh`` (and ``X-Clbvh-Server-Seconds``) runs
    from the complete body to the answer.
    """

    def __init__(self) -> None:
        self.started = self.mark = self.received = time.perf_counter()
        self.spans: list[tuple[str, float, str]] = []

    def lap(self, name: str, description: str) -> None:
        now = time.perf_counter()
        self.spans.append((name, now - self.mark, description))
        self.mark = now

    def body_complete(self, name: str, description: str) -> None:
        self.lap(name, description)
        self.received = self.mark

    def add(self, name: str, seconds: float, description: str) -> None:
        self.spans.append((name, seconds, description))

    def header(self, total: float) -> str:
        """The total first, then the phases in order."""
        spans = [("clbvh", total, "body to answer"), *self.spans]
        return ", ".join(f'{name};dur={1000 * seconds:.3f};desc="{description}"'
                         for name, seconds, description in spans)


def timed(response: Response, timing: Timing, tree_id: str | None,
          cache: str | None) -> Response:
    """The reuse and timing headers; the server's time runs from the complete body to this
    response, ``Server-Timing`` has its phases (``Timing``)."""
    timing.lap("answer", "answer")
    seconds = timing.mark - timing.received  # exactly the phases after the body
    response.headers["X-Clbvh-Server-Seconds"] = f"{seconds:.6f}"
    response.headers["Server-Timing"] = timing.header(seconds)
    if cache is not None:
        response.headers["X-Clbvh-Cache"] = cache
    if tree_id is not None:
        response.headers["X-Clbvh-Tree-Id"] = tree_id
    return response
