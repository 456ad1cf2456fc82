"""The HTTP service: ``create_app(settings) -> FastAPI`` (API: docs/ARCHITECTURE.md).

The app touches only the two ends of the data flow: request bytes → triangles
(``body.py``, with ``meshio.load_triangles``), and ``BuildResult`` → bytes with
``clbvh.client.wire`` (``answers.py``; large answers are sent while they are written,
``streaming.py``). Builds run on the :class:`~clbvh.service.http.scheduler.Scheduler`'s
device threads, never on the event loop. Every answer's ``Server-Timing`` names its
phases (``timing.py``); every error is JSON with the status of ``errors.status_of``.
"""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from ..engine.device import Device
from .access_log import AccessLog, configure_logging
from .handlers import install_error_handlers
from .routes import build, operations, refit
from .settings import Settings
from .state import ServiceState
from .streaming import STREAM_TRIANGLES
from .uploads import BodyBudget, UploadGuard

__all__ = ["STREAM_TRIANGLES", "create_app"]


def create_app(settings: Settings | None = None, *,
               devices: list[Device] | None = None) -> FastAPI:
    """The FastAPI app. Devices are opened at startup (lifespan), not here, so building the
    app (e.g. to list its routes) needs no OpenCL."""
    settings = settings or Settings()
    state = ServiceState(settings, devices)
    configure_logging(settings.log_level)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await run_in_threadpool(state.start)
        try:
            yield
        finally:
            await run_in_threadpool(state.stop)

    app = FastAPI(
        title="clbvh", version=package_version(), lifespan=lifespan,
        description="SAH bounding volume hierarchies over triangle meshes, built with "
                    "OpenCL on PoCL CPU devices.",
    )
    app.state.service = state
    for router in (build.router, refit.router, operations.devices_router,
                   operations.probes_router):
        app.include_router(router)
    install_error_handlers(app, state)
    app.add_middleware(UploadGuard, budget=BodyBudget(settings.body_budget_bytes),
                       idle_seconds=settings.body_idle_timeout_seconds,
                       min_bytes_per_second=settings.body_min_bytes_per_second,
                       retry_after=settings.retry_after_seconds,
                       on_change=state.metrics.body_bytes_in_flight.set)
    app.add_middleware(AccessLog, metrics=state.metrics)
    return app


def package_version() -> str:
    """The installed clbvh's version ("0" when not installed)."""
    try:
        from importlib.metadata import version

        return version("clbvh")
    except Exception:
        return "0"
