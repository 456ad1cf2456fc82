"""What the OpenAPI spec says of the answers: each route's error statuses (from the errors
it raises, through ``errors.status_of_class``), the JSON error body, and the headers that
go with a status (``Retry-After``, ``WWW-Authenticate``)."""

from __future__ import annotations

from typing import Any

from clbvh.client.wire import BVH_MEDIA_TYPE, INSTANCED_MEDIA_TYPE
from pydantic import BaseModel, ConfigDict, Field

from .errors import InternalError, status_of_class
from .negotiation import JSON_MEDIA_TYPE


class ErrorBody(BaseModel):
    """Every error answer's body: ``{"error": kind, "message": text, ...details}``."""

    model_config = ConfigDict(extra="allow", title="Error")

    error: str = Field(description="Machine-readable kind (e.g. unreadable_mesh, "
                       "invalid_option, busy); also the metrics' label")
    message: str = Field(description="What went wrong, for a person")


class NotReady(BaseModel):
    """``/ready``'s answer while the service cannot build."""

    ready: bool = Field(description="False")
    reason: str = Field(description="Why: starting, warming up, no healthy device, ...")


RETRY_AFTER = {"Retry-After": {"description": "Seconds to wait before retrying",
                               "schema": {"type": "integer", "minimum": 0}}}
WWW_AUTHENTICATE = {"WWW-Authenticate": {"description": "Bearer",
                                         "schema": {"type": "string"}}}

#: What each status means, as the spec says it.
DESCRIPTIONS = {
    400: "The body is not a mesh clbvh can build: unreadable, unsupported format, empty, "
         "non-finite or out-of-range coordinates, bad indices, or a refit body whose "
         "triangle count is not the tree's",
    401: "A valid API key is required (Authorization: Bearer <key>)",
    404: "No stored tree has this id: unknown, expired or evicted",
    406: f"instancing=keep answers {INSTANCED_MEDIA_TYPE}, which Accept excludes",
    408: "The body stopped arriving (body_idle_timeout_seconds), or arrives slower than "
         "body_min_bytes_per_second; the connection is closed",
    413: "The body is larger than max_body_bytes (or than body_budget_bytes), or the mesh "
         "has more triangles than max_triangles",
    422: "A query option is unknown or out of its domain (the body names the option); "
         "quality and max_cost_overhead together",
    500: "A bug on the server (bad input never gets here)",
    503: "The queue is full, the bodies in flight hold body_budget_bytes, or no healthy "
         "device is left: retry after Retry-After seconds",
}

#: The headers that go with a status.
HEADERS = {401: WWW_AUTHENTICATE, 503: RETRY_AFTER}

BINARY = {"schema": {"type": "string", "format": "binary"}}
STATISTICS = {"schema": {"type": "object", "additionalProperties": True,
                         "description": "The build's statistics (docs/FORMAT.md)"}}


def error_responses(*errors: type[BaseException], descriptions: dict[int, str] | None = None
                    ) -> dict[int | str, dict[str, Any]]:
    """The spec's answers for the errors a route raises (and 500, which any may answer);
    ``descriptions`` overrides the general ones for this route."""
    statuses = sorted({status_of_class(error) for error in (*errors, InternalError)})
    given = descriptions or {}
    return {status: error_response(status, given.get(status)) for status in statuses}


def error_response(status: int, description: str | None = None) -> dict[str, Any]:
    """One error status: its description, the error body, its headers."""
    answer: dict[str, Any] = {"description": description or DESCRIPTIONS[status],
                              "model": ErrorBody}
    if status in HEADERS:
        answer["headers"] = HEADERS[status]
    return answer


def tree_answer(description: str, instanced: bool = False) -> dict[str, Any]:
    """A 200 that is a wire blob (or, for a scene, the instanced container) or the
    statistics as JSON."""
    content = {BVH_MEDIA_TYPE: BINARY, JSON_MEDIA_TYPE: STATISTICS}
    if instanced:
        content[INSTANCED_MEDIA_TYPE] = BINARY
    return {"description": description, "content": content}
