"""Every error becomes a JSON answer with the status of ``errors.status_of``, counted in the
metrics; the headers RFC 9110 asks for (``Retry-After``, ``WWW-Authenticate``, ``Allow``)
go with it."""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from ..engine.errors import ClbvhError, OptionError
from ..engine.stats import plain_json
from .errors import (
    AnswerableError,
    ClientDisconnected,
    HTTPError,
    HTTPProblem,
    InternalError,
    MethodNotAllowed,
    NotFound,
    status_of,
)
from .state import ServiceState

log = logging.getLogger("clbvh.service")


def error_response(request: Request, state: ServiceState,
                   error: AnswerableError) -> JSONResponse:
    """The JSON answer of an error, with its status and headers; counted in the metrics."""
    status = status_of(error)
    request.state.error_kind = error.kind
    state.metrics.errors.labels(error.kind).inc()
    if request.url.path == "/v1/bvh" and request.method == "POST":
        state.metrics.builds.labels(error.kind).inc()
    headers = {}
    if status == 503:
        headers["Retry-After"] = str(state.settings.retry_after_seconds)
    elif status == 401:
        headers["WWW-Authenticate"] = "Bearer"
    elif isinstance(error, MethodNotAllowed) and error.allow:
        headers["Allow"] = error.allow  # RFC 9110: a 405 lists the methods the route has
    return JSONResponse(plain_json(error.to_dict()), status_code=status, headers=headers)


def validation_problem(exc: RequestValidationError) -> OptionError:
    """FastAPI's refusal of a query value as the engine's ``OptionError`` (422)."""
    problems = exc.errors()
    first = problems[0] if problems else {}
    location = [str(p) for p in first.get("loc", ())]
    name = location[-1] if location else "request"
    message = f"{name}: {first.get('msg', 'invalid value')}"
    details: dict[str, Any] = {"option": name}
    if "input" in first:
        details["value"] = first["input"]
    return OptionError(message, **details)


def router_problem(exc: StarletteHTTPException) -> HTTPError:
    """The router's own refusal (no such route, method …) as an ``HTTPError``."""
    message = str(exc.detail)
    if exc.status_code == 404:
        return NotFound(message)
    if exc.status_code == 405:
        allow = (exc.headers or {}).get("Allow", "")
        allowed = sorted(m.strip() for m in allow.split(",") if m.strip())
        return MethodNotAllowed(f"method not allowed; this route allows "
                                f"{', '.join(allowed)}", allow=allow, allowed=allowed)
    return HTTPProblem(message, exc.status_code)


def install_error_handlers(app: FastAPI, state: ServiceState) -> None:
    @app.exception_handler(ClbvhError)
    async def clbvh_error(request: Request, exc: ClbvhError) -> JSONResponse:
        return error_response(request, state, exc)

    @app.exception_handler(HTTPError)
    async def http_error(request: Request, exc: HTTPError) -> JSONResponse:
        return error_response(request, state, exc)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        return error_response(request, state, validation_problem(exc))

    @app.exception_handler(StarletteHTTPException)
    async def router_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return error_response(request, state, router_problem(exc))

    @app.exception_handler(ClientDisconnect)
    async def client_disconnect(request: Request, exc: ClientDisconnect) -> JSONResponse:
        # Nobody reads this answer; it gives the access line and the metrics their 499.
        return error_response(request, state, ClientDisconnected(
            "the client closed the connection before its request body was complete"))

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.error("unexpected error on %s %s", request.method, request.url.path,
                  exc_info=(type(exc), exc, exc.__traceback__))
        return error_response(request, state,
                              InternalError(f"internal error: {type(exc).__name__}"))
