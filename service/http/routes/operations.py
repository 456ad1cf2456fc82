"""The operational endpoints: the devices (``/v1/devices``, behind the API key), liveness
(``/health``), readiness (``/ready``) and Prometheus metrics (``/metrics``), always open."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST

from ..errors import Unauthorized
from ..openapi import RETRY_AFTER, NotReady, error_responses
from ..state import ServiceState, State
from . import v1_router

#: Under ``/v1`` (and the API key).
devices_router = v1_router()
#: At the root, open to orchestrators and scrapers.
probes_router = APIRouter()


@devices_router.get("/devices", summary="The OpenCL devices builds run on",
                    responses=error_responses(Unauthorized))
async def list_devices(state: State) -> list[dict[str, Any]]:
    scheduler = state.scheduler
    if scheduler is None:  # never started: nothing runs, nothing is in rotation
        return [{**device.describe(), "in_flight": 0, "healthy": False}
                for device in state.devices]
    return [scheduler.describe(device) for device in scheduler.devices]


@probes_router.get("/health",
                   summary="Liveness: the process answers (always open, no device work)",
                   responses=error_responses())
async def health() -> dict[str, Any]:
    return {"status": "ok"}


@probes_router.get("/ready", summary="Readiness: devices open and programs compiled",
                   responses={503: {"description": "Not ready: starting, warming up, or no "
                                    "healthy device", "model": NotReady,
                                    "headers": RETRY_AFTER},
                              **error_responses()})
async def ready(state: State) -> JSONResponse:
    scheduler = state.scheduler
    if scheduler is not None and scheduler.ready:
        healthy = len(scheduler.healthy_devices())
        # A degraded store still builds (without the cache): ready, but said so.
        return JSONResponse({"ready": True, "devices": healthy, **state.reuse.status()})
    return JSONResponse({"ready": False, "reason": not_ready_reason(state)},
                        status_code=503,
                        headers={"Retry-After": str(state.settings.retry_after_seconds)})


def not_ready_reason(state: ServiceState) -> str:
    """Why ``/ready`` is 503."""
    if state.startup_error is not None:
        return state.startup_error.message
    if state.scheduler is None:
        return "starting"
    if state.scheduler.healthy_devices():
        return "devices are warming up (compiling programs)"
    return "no healthy device"


@probes_router.get("/metrics", summary="Prometheus metrics", response_class=Response,
                   responses={200: {"description": "The Prometheus text exposition",
                                    "content": {CONTENT_TYPE_LATEST: {
                                        "schema": {"type": "string"}}}},
                              **error_responses()})
async def metrics(state: State) -> Response:
    return Response(state.metrics.render(), media_type=state.metrics.content_type)
