"""A request's build, handed to the scheduler and cancelled if the client goes away."""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

from fastapi import Request

from ..engine.errors import ClbvhError
from ..engine.options import BuildOptions
from .scheduler import Cancelled
from .state import ServiceState


async def schedule_build(request: Request, state: ServiceState, triangles: Any,
                         options: BuildOptions, statistics: bool = True) -> Any:
    """Submit to the scheduler; if the client disconnects first, cancel the job.
    ``statistics=False``: the result comes without its host statistics."""
    scheduler = state.running_scheduler()
    build = asyncio.ensure_future(scheduler.submit(triangles, options, statistics=statistics))
    gone = asyncio.ensure_future(disconnected(request))
    try:
        await asyncio.wait({build, gone}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        if not build.done():
            build.cancel()
            with contextlib.suppress(asyncio.CancelledError, ClbvhError):
                await build
        gone.cancel()
    if build.cancelled():
        raise Cancelled("the client disconnected before the build finished")
    return build.result()


async def disconnected(request: Request) -> None:
    """Returns when the client closes the connection (the body is consumed by then)."""
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":
            return
