"""``AsyncClient``: the asyncio twin of ``Client`` (same ``_base`` logic, awaited I/O)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Mapping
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
from .transport import AsyncLargeReadTransport


class AsyncClient:
    """Build BVHs on a clbvh service from asyncio code.

    >>> async with AsyncClient("http://127.0.0.1:8000") as client:  # doctest: +SKIP
    ...     bvh = await client.build(triangles)

    Arguments as for :class:`clbvh.client.Client`; ``transport`` is an
    ``httpx.AsyncBaseTransport``. Reading a mesh file and decoding the answer run on the
    event loop (both take milliseconds for typical meshes).
    """

    def __init__(
        self,
        base_url: str = DEFAULT_BASE_URL,
        *,
        timeout: float | httpx.Timeout | None = DEFAULT_TIMEOUT,
        api_key: str | None = None,
        retries: int | RetryPolicy = DEFAULT_RETRY_POLICY,
        transport: httpx.AsyncBaseTransport | None = None,
        headers: Mapping[str, str] | None = None,
        check_tree: bool = False,
    ) -> None:
        self._core = ClientCore(base_url, api_key=api_key, retries=retries,
                                check_tree=check_tree)
        self._http = httpx.AsyncClient(transport=transport or AsyncLargeReadTransport(),
                                       **self._core.http_options(timeout, headers))
        #: Injectable for tests: how to wait between retries, and the clock that bounds them.
        self._sleep: Callable[[float], Awaitable[None]] = asyncio.sleep
        self._clock: Callable[[], float] = time.monotonic

    @property
    def base_url(self) -> str:
        return self._core.base_url

    async def build(self, mesh: object, /, **options: object) -> BVH:
        """Build a BVH over ``mesh``; see :meth:`clbvh.client.Client.build`."""
        response, sink = await self._send_for_blob(self._core.build_request(mesh, options))
        return self._core.parse_build(response, sink)

    async def stats(self, mesh: object, /, **options: object) -> dict[str, object]:
        """Only the statistics of the build."""
        response = await self._send(self._core.build_request(mesh, options, stats_only=True))
        return self._core.parse_stats(response)

    async def refit(self, tree_id: str | BVH, triangles: object, /) -> BVH:
        """Refit a stored tree to moved triangles; see :meth:`clbvh.client.Client.refit`."""
        response, sink = await self._send_for_blob(
            self._core.refit_request(tree_id, triangles))
        return self._core.parse_build(response, sink)

    async def devices(self) -> list[dict[str, object]]:
        return self._core.parse_devices(await self._send(self._core.devices_request()))

    async def health(self) -> dict[str, object]:
        return self._core.parse_health(await self._send(self._core.health_request()))

    async def _send(self, spec: RequestSpec) -> httpx.Response:
        return (await self._send_for_blob(spec, blob=False))[0]

    async def _send_for_blob(self, spec: RequestSpec, *, blob: bool = True
                             ) -> tuple[httpx.Response, BlobSink | None]:
        """As ``Client._send_for_blob``: a binary answer read into a :class:`BlobSink`."""
        started = self._clock()
        attempt = 0
        while True:
            sink = None
            try:
                request = self._http.build_request(
                    spec.method, spec.path, params=spec.params, headers=spec.headers,
                    content=request_content(spec.content, asynchronous=True),
                )
                response = await self._http.send(request, stream=True)
                try:
                    sink = BlobSink.for_response(response) if blob else None
                    if sink is None:
                        await response.aread()
                    elif response.is_stream_consumed:  # e.g. a mock transport's answer
                        sink.write(response.content)
                    else:
                        async for chunk in response.aiter_raw():
                            sink.write(chunk)
                finally:
                    await response.aclose()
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
            await self._sleep(delay)
            attempt += 1

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None,
                        exc: BaseException | None, traceback: TracebackType | None) -> None:
        await self.aclose()

    def __repr__(self) -> str:
        return f"AsyncClient({self.base_url!r})"
