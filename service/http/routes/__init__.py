"""The HTTP routes, one module per concern: builds, refits, and the operational endpoints."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from ..auth import require_key


def v1_router() -> APIRouter:
    """A router of ``/v1`` routes, behind the API key. The prefix is the router's own (not
    given at inclusion) so that each route's path, the metrics' label, is whole."""
    return APIRouter(prefix="/v1", dependencies=[Depends(require_key)])
