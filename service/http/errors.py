"""The HTTP layer's own errors and the one status mapping of every error an answer reports.

=================================  ======  =================================================
error                              status  why
=================================  ======  =================================================
``MeshTooLarge``, ``BodyTooLarge`` 413     the request is refused for its size alone
``MeshError`` (any other kind)     400     the *body* is bad: unreadable, unsupported format,
                                           empty, NaN, out of range, bad indices
``OptionError``, bad query value   422     the body may be fine, a *parameter* is not; the
                                           body names the ``option``
``Unauthorized``                   401     with ``WWW-Authenticate: Bearer``
``TreeNotFound``, no such route    404     unknown, expired or evicted tree; unknown path
``MethodNotAllowed``               405     with ``Allow`` (RFC 9110)
``NotAcceptable``                  406     ``Accept`` excludes the only type the answer has
``BodyTimeout``                    408     the body stopped arriving, or came too slowly
``Busy``                           503     queue full; ``Retry-After`` says when to retry
``BodyBudgetExhausted``            503     the bodies in flight hold the memory budget
``DeviceError``                    503     no healthy device left; ``Retry-After`` too
``Cancelled``                      499     the client went away (nobody reads the answer)
``ClientDisconnected``             499     the client dropped its upload (logged, no trace)
``InternalError``                  500     anything unexpected; bad input must never get here
=================================  ======  =================================================

Every error body is ``error.to_dict()``: ``{"error": <kind>, "message": <text>, ...details}``.
"""

from __future__ import annotations

from ..engine.errors import (
    ClbvhError,
    DeviceError,
    KindedError,
    MeshError,
    MeshTooLarge,
    OptionError,
)
from .scheduler import Busy, Cancelled


class HTTPError(KindedError):
    """Base of the errors the HTTP layer raises on its own (not the engine's)."""

    kind = "http_error"


class BodyTooLarge(HTTPError):
    """The request body exceeds ``max_body_bytes`` (413)."""

    kind = "body_too_large"


class Unauthorized(HTTPError):
    """Missing or wrong ``Authorization: Bearer`` key (401)."""

    kind = "unauthorized"


class NotFound(HTTPError):
    """No such route (404)."""

    kind = "not_found"


class TreeNotFound(NotFound):
    """No stored tree has the id of a refit: unknown, expired or evicted (404)."""

    kind = "tree_not_found"


class MethodNotAllowed(HTTPError):
    """The route exists, the method does not (405); ``allow`` lists the methods it has."""

    kind = "method_not_allowed"

    def __init__(self, message: str, allow: str = "", **details: object) -> None:
        super().__init__(message, **details)
        self.allow = allow


class NotAcceptable(HTTPError):
    """The request's ``Accept`` excludes the media type its answer has (406)."""

    kind = "not_acceptable"


class BodyTimeout(HTTPError):
    """A request body that stopped arriving, or arrives too slowly (408;
    ``uploads.UploadGuard``)."""

    kind = "body_timeout"


class BodyBudgetExhausted(Busy):
    """The request bodies in flight hold the whole ``body_budget_bytes`` (503 with
    ``Retry-After``; ``uploads.UploadGuard``)."""

    kind = "body_budget_exhausted"


class ClientDisconnected(HTTPError):
    """The client closed the connection before its upload was complete (499): its own
    doing, so no traceback, only the access line and the metrics."""

    kind = "client_disconnected"


class HTTPProblem(HTTPError):
    """Any other protocol-level refusal from the router, with its own status."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


class InternalError(HTTPError):
    """A bug: something raised that is neither a ``ClbvhError`` nor an ``HTTPError`` (500)."""

    kind = "internal_error"


#: Answerable errors. A ``ClbvhError`` or ``HTTPError`` is an ``AnswerableError``.
AnswerableError = ClbvhError | HTTPError

#: Status by error class; an error takes the entry of the nearest class in its MRO.
STATUSES: dict[type[Exception], int] = {
    MeshTooLarge: 413,
    BodyTooLarge: 413,
    MeshError: 400,
    OptionError: 422,
    Unauthorized: 401,
    NotFound: 404,
    MethodNotAllowed: 405,
    NotAcceptable: 406,
    BodyTimeout: 408,
    ClientDisconnected: 499,
    Busy: 503,
    DeviceError: 503,
    Cancelled: 499,  # nginx's "client closed request": nobody is there to read it
    InternalError: 500,
    # Without an entry of its own, an error raised on purpose is the caller's doing.
    ClbvhError: 400,
    HTTPError: 400,  # an HTTPProblem instance has its own status
}

#: Statuses whose answers carry ``Retry-After``.
RETRY_STATUSES = frozenset({503})


#: Statuses no client reads: 499 is logged for a client that went away.
UNSENT_STATUSES = frozenset({499})


def status_of_class(error_class: type[BaseException]) -> int:
    """The HTTP status of errors of ``error_class`` (nearest entry of ``STATUSES``)."""
    for cls in error_class.__mro__:
        if cls in STATUSES:
            return STATUSES[cls]
    return 500


def status_of(error: BaseException) -> int:
    """The HTTP status of an error (the table in the module docstring)."""
    if isinstance(error, HTTPProblem):
        return error.status
    return status_of_class(type(error))
