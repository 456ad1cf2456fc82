"""``Client``: the blocking HTTP client (all protocol logic lives in ``_base``)."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from types import TracebackType

import httpx

from ._base import (
    DEFAULT_BASE_URL,
    DEFAULT_RETRY_POLICY,
    DEFAULT_TIMEOUT,
    BlobSink,
    ClientCore,
    RequestSpec,
    RetryPolicy,
    request_content,
    transport_error,
)
from .bvh import BVH
from .transport import LargeReadTransport


class Client:
    """Build BVHs on a clbvh service.

    >>> with Client("http://127.0.0.1:8000") as client:  # doctest: +SKIP
    ...     bvh = client.build("bunny.ply", max_leaf_size=4)

    ``retries`` is a retry count or a :class:`RetryPolicy` (503, a proxy's 502/504 and
    broken connections: builds and refits are idempotent by content; other errors are not
    transient). ``transport`` is any ``httpx.BaseTransport``, e.g. ``httpx.MockTransport``
    in tests. Not thread-safe to reconfigure, safe to share for requests (like httpx).
    ``check_tree=True`` checks the structure of every tree on decode (a walk over the whole
    tree); by default each answer's checksum is verified and ``BVH.intersect`` checks the
    structure before its first traversal.
    """

    def __init__(
        self,
        base_url: str = DEFAULT_BASE_URL,
        *,
        timeout: float | httpx.Timeout | None = DEFAULT_TIMEOUT,
        api_key: str | None = None,
        retries: int | RetryPolicy = DEFAULT_RETRY_POLICY,
        transport: httpx.BaseTransport | None = None,
        headers: Mapping[str, str] | None = None,
        check_tree: bool = False,
    ) -> None:
        self._core = ClientCore(base_url, api_key=api_key, retries=retries,
                                check_tree=check_tree)
        self._http = httpx.Client(transport=transport or LargeReadTransport(),
                                  **self._core.http_options(timeout, headers))
        #: Injectable for tests: how to wait between retries, and the clock that bounds them.
        self._sleep: Callable[[float], None] = time.sleep
        self._clock: Callable[[], float] = time.monotonic

    @property
    def base_url(self) -> str:
        return self._core.base_url

    def build(self, mesh: object, /, **options: object) -> BVH:
        """Build a BVH over ``mesh`` (path, (T,3,3) array, ``(vertices, faces)`` or trimesh).

        Options (``bins``, ``method``, ``c_trav``, ``c_isect``, ``max_leaf_size``,
        ``drop_invalid``, …) are sent as query parameters and validated by the service.
        """
        response, sink = self._send_for_blob(self._core.build_request(mesh, options))
        return self._core.parse_build(response, sink)

    def stats(self, mesh: object, /, **options: object) -> dict[str, object]:
        """Only the statistics of the build (the tree itself is not transferred)."""
        response = self._send(self._core.build_request(mesh, options, stats_only=True))
        return self._core.parse_stats(response)

    def refit(self, tree_id: str | BVH, triangles: object, /) -> BVH:
        """The tree ``tree_id`` (a ``BVH.tree_id``, or the ``BVH`` itself) refit by the
        service to new positions of its triangles: a (T, 3, 3) array (or any in-memory mesh
        the client accepts) with the build's T triangles in the build's order.

        Only the boxes change; ``stats["sah_cost_ratio"]`` is the refit tree's SAH cost over
        the build's (rebuild when it grows). Raises ``TreeNotFound`` when the service no
        longer keeps the tree, ``MeshRejected`` for a different triangle count.
        """
        response, sink = self._send_for_blob(self._core.refit_request(tree_id, triangles))
        return self._core.parse_build(response, sink)

    def devices(self) -> list[dict[str, object]]:
        """The service's OpenCL devices as it reports them."""
        return self._core.parse_devices(self._send(self._core.devices_request()))

    def health(self) -> dict[str, object]:
        """The liveness document of ``GET /health`` (raises if the service is unhealthy)."""
        return self._core.parse_health(self._send(self._core.health_request()))

    def _send(self, spec: RequestSpec) -> httpx.Response:
        return self._send_for_blob(spec, blob=False)[0]

    def _send_for_blob(self, spec: RequestSpec, *, blob: bool = True
                       ) -> tuple[httpx.Response, BlobSink | None]:
        """Send ``spec`` (re-sending on 503 as the retry policy says). With ``blob``, a
        binary answer is read into a :class:`BlobSink` instead of ``response.content``."""
        started = self._clock()
        attempt = 0
        while True:
            sink = None
            try:
                request = self._http.build_request(
                    spec.method, spec.path, params=spec.params, headers=spec.headers,
                    content=request_content(spec.content),
                )
                response = self._http.send(request, stream=True)
                try:
                    sink = BlobSink.for_response(response) if blob else None
                    if sink is None:
                        response.read()
                    elif response.is_stream_consumed:  # e.g. a mock transport's answer
                        sink.write(response.content)
                    else:
                        for chunk in response.iter_raw():
                            sink.write(chunk)
                finally:
                    response.close()
            except httpx.RequestError as exc:
                # A broken connection (a replica died) is retried with the body sent again
                # from its start; the policy bounds how often and for how long.
                delay = self._core.retry_delay_after_error(spec, exc, attempt,
                                                           self._clock() - started)
                if delay is None:
                    raise transport_error(self._core.describe(spec), exc) from exc
            else:
                delay = self._core.retry_delay(spec, response, attempt,
                                               self._clock() - started)
                if delay is None:
                    return self._core.check(response), sink
            self._sleep(delay)
            attempt += 1

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 traceback: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Client({self.base_url!r})"
