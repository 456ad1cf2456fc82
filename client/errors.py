"""Typed exceptions of the clbvh client (httpx-style: one base, one class per way to fail).

Catch :class:`ClbvhClientError` for "anything the client raises on purpose"; catch a subclass
to react to one cause (e.g. :class:`ServiceBusy` to queue the job for later). Every
:class:`ServiceError` carries the service's own ``kind`` and ``message`` (its JSON error body
is ``{"error": <kind>, "message": <text>, ...details}``), so the cause is never lost.

=====================  =============================================================
exception              raised when
=====================  =============================================================
``FormatError``        a wire blob is malformed, or arrays do not fit the wire format
``MeshInputError``     the ``mesh`` argument cannot be turned into triangles (no request
                       was sent)
``TransportError``     connection refused, DNS, broken responses (wraps the ``httpx``
                       exception as ``__cause__``)
``RequestTimeout``     a ``TransportError`` caused by a timeout
``ServiceError``       any other non-2xx answer
``MeshRejected``       400/422 with a mesh kind (``unreadable_mesh``, ``empty_mesh``, …)
``OptionRejected``     400/422 with ``invalid_option`` (or FastAPI's query validation)
``Unauthorized``       401
``PayloadTooLarge``    413
``ServiceBusy``        503, after the retries ran out; ``retry_after`` in seconds or None
``TreeNotFound``       404 ``tree_not_found``: a refit of a tree the service no longer
                       keeps (unknown id, expired, evicted): build it again
``ProxyError``         an error page that is not the service's JSON (a proxy's 502/504
                       when a replica died, after the retries ran out): ``proxy`` names it
=====================  =============================================================
"""

from __future__ import annotations

from collections.abc import Mapping

#: The service's mesh error kinds (``service/errors.py``: subclasses of ``MeshError``).
MESH_ERROR_KINDS = frozenset({
    "invalid_mesh",
    "unreadable_mesh",
    "unsupported_format",
    "empty_mesh",
    "non_finite_coordinates",
    "coordinate_out_of_range",
    "index_out_of_range",
    "mesh_too_large",
    "topology_mismatch",
})

#: The service's kind for a refit of a tree it does not keep (404).
TREE_NOT_FOUND_KIND = "tree_not_found"

#: The service's option error kind (``service/errors.py: OptionError``).
OPTION_ERROR_KIND = "invalid_option"


class ClbvhClientError(Exception):
    """Base of every exception the client raises on purpose."""


class FormatError(ClbvhClientError, ValueError):
    """A wire blob is not a valid clbvh BVH (or arrays cannot be encoded as one)."""


class MeshInputError(ClbvhClientError, ValueError):
    """The ``mesh`` argument is not something the client can send (nothing was sent)."""


class TransportError(ClbvhClientError):
    """The request did not get an HTTP answer: connection, timeout or protocol failure."""


class RequestTimeout(TransportError):
    """A connect, write, read or pool timeout (raise ``timeout=`` for large builds)."""


class ServiceError(ClbvhClientError):
    """The service answered with a non-2xx status.

    ``kind`` is the service's stable error kind (``"unknown"`` when the body was not the
    service's JSON, e.g. a proxy's HTML page), ``message`` its text, ``body`` the decoded
    JSON object (or the raw text).
    """

    def __init__(
        self, status: int, kind: str, message: str, body: Mapping[str, object] | str | None = None
    ) -> None:
        super().__init__(f"{status} {kind}: {message}")
        self.status = status
        self.kind = kind
        self.message = message
        self.body = body

    @property
    def details(self) -> dict[str, object]:
        """The body's fields other than ``error`` and ``message`` (e.g. ``option``, ``value``)."""
        if not isinstance(self.body, Mapping):
            return {}
        return {k: v for k, v in self.body.items() if k not in ("error", "message")}


class MeshRejected(ServiceError):
    """The service refused the mesh (unreadable, empty, non-finite, out of range, …)."""


class OptionRejected(ServiceError):
    """The service refused a build option (out of its documented domain)."""


class TreeNotFound(ServiceError):
    """A refit named a tree the service does not keep (unknown, expired or evicted)."""


class Unauthorized(ServiceError):
    """Missing or wrong API key (pass ``api_key=`` to the client)."""


class PayloadTooLarge(ServiceError):
    """The request body exceeds the service's size limit."""


class ServiceBusy(ServiceError):
    """The service stayed busy (503) through every retry.

    ``retry_after`` is the service's last ``Retry-After`` in seconds (None if absent).
    """

    def __init__(
        self,
        status: int,
        kind: str,
        message: str,
        body: Mapping[str, object] | str | None = None,
        retry_after: float | None = None,
    ) -> None:
        super().__init__(status, kind, message, body)
        self.retry_after = retry_after


class ProxyError(ServiceError):
    """An error answer that is not the service's JSON: a proxy or load balancer in front
    of it answered (nginx's 502 when a replica died, 504 on its timeout), after the retries
    ran out. ``proxy`` is the answer's ``Server`` header (e.g. ``nginx/1.22.1``) or None."""

    def __init__(self, status: int, proxy: str | None, message: str,
                 body: Mapping[str, object] | str | None = None) -> None:
        super().__init__(status, "proxy_error",
                         f"{'a proxy (' + proxy + ')' if proxy else 'a proxy'} answered "
                         f"instead of the service: {message}", body)
        self.proxy = proxy
