"""A request's job (a build, a refit), handed to the scheduler and cancelled if the client
goes away."""

from __future__ import annotations

import asyncio
import contextlib
import functools
from collections.abc import Coroutine
from typing import Any

import numpy as np
from fastapi import Request

from ..engine.errors import ClbvhError
from ..engine.options import BuildOptions
from ..engine.refit import RefitOutput
from ..engine.topology import Topology
from .scheduler import Cancelled
from .state import ServiceState


async def schedule_build(request: Request, state: ServiceState, triangles: Any,
                         options: BuildOptions, statistics: bool = True) -> Any:
    """A build on the scheduler, cancelled if the client disconnects first.
    ``statistics=False``: the result comes without its host statistics."""
    scheduler = state.running_scheduler()
    return await unless_disconnected(
        request, scheduler.submit(triangles, options, statistics=statistics), "build")


async def schedule_refit(request: Request, state: ServiceState, topology: Topology,
                         triangles: np.ndarray) -> RefitOutput:
    """A refit of ``topology`` on the scheduler (a device's worker, as builds run), cancelled
    if the client disconnects first."""
    from ..engine.refit import refit_on_device

    scheduler = state.running_scheduler()
    work = functools.partial(refit_on_device, topology, triangles)
    output: RefitOutput = await unless_disconnected(request, scheduler.run(work, triangles),
                                                    "refit")
    return output


async def unless_disconnected(request: Request, job: Coroutine[Any, Any, Any],
                              what: str) -> Any:
    """``job``'s result; if the client disconnects first, the job is cancelled (the
    scheduler drops it if queued, or asks it to stop) and ``Cancelled`` raised."""
    running = asyncio.ensure_future(job)
    gone = asyncio.ensure_future(disconnected(request))
    try:
        await asyncio.wait({running, gone}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        if not running.done():
            running.cancel()
            with contextlib.suppress(asyncio.CancelledError, ClbvhError):
                await running
        gone.cancel()
    if running.cancelled():
        raise Cancelled(f"the client disconnected before the {what} finished")
    return running.result()


async def disconnected(request: Request) -> None:
    """Returns when the client closes the connection (the body is consumed by then)."""
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":
            return
