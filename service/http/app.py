"""The HTTP service: ``create_app(settings) -> FastAPI`` (API: docs/ARCHITECTURE.md).

The app touches only the two ends of the data flow: request bytes → triangles with
``meshio.load_triangles`` (in a worker thread, except small numpy-readable bodies, which
are parsed on the event loop: ``inline_parse``), and ``BuildResult`` → bytes with
``clbvh.client.wire`` (``encode_buffer``; large answers are sent while a worker thread
writes them, ``_streamed_answer``). Builds run on the
:class:`~clbvh.service.http.scheduler.Scheduler`'s device threads, never on the event loop.
Every answer's ``Server-Timing`` names its phases (:class:`Timing`).

Status codes (one per error class, so a new error kind needs no new ``except``):

=================================  ======  =================================================
error                              status  why
=================================  ======  =================================================
``MeshTooLarge``, body too large   413     the request is refused for its size alone
``MeshError`` (any other kind)     400     the *body* is bad: unreadable, unsupported format,
                                           empty, NaN, out of range, bad indices
``OptionError``, bad query value   422     the body may be fine, a *parameter* is not; the
                                           body names the ``option``
missing / wrong API key            401     with ``WWW-Authenticate: Bearer``
``Busy``                           503     queue full; ``Retry-After`` says when to retry
``DeviceError``                    503     no healthy device left; ``Retry-After`` too
anything unexpected                500     JSON body as well; bad input must never get here
=================================  ======  =================================================

Every error body is ``err.to_dict()``: ``{"error": <kind>, "message": <text>, ...details}``.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import hmac
import json
import logging
import sys
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, Literal

import numpy as np
from fastapi import APIRouter, Depends, FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response, StreamingResponse
from starlette.background import BackgroundTask
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from ..engine.device import Device
from ..engine.errors import ClbvhError, DeviceError, MeshError, MeshTooLarge, OptionError
from ..engine.options import BuildOptions, parse_optimize, resolve_options
from ..engine.stats import plain_json
from ..input.meshio import load_triangles, normalize_format
from . import cache as response_cache
from .cache import CacheEntry, ResponseCache, ReuseCollector
from .metrics import Metrics
from .scheduler import Busy, Cancelled, Scheduler
from .settings import Settings
from .store import StoredTree, TreeStore, new_tree_id

log = logging.getLogger("clbvh.service")
access_log = logging.getLogger("clbvh.access")

BVH_MEDIA_TYPE = "application/x-clbvh-bvh"
TRIANGLES_MEDIA_TYPE = "application/x-clbvh-triangles"

#: ``Content-Type`` → mesh format. ``application/octet-stream`` (or none) means "sniff the
#: bytes" unless ``?format=`` says otherwise.
CONTENT_TYPES: dict[str, str | None] = {
    TRIANGLES_MEDIA_TYPE: "raw",
    "application/octet-stream": None,
    # curl's default for --data-binary, and plain text (ASCII PLY/OBJ/OFF): sniff those too.
    "application/x-www-form-urlencoded": None, "text/plain": None,
    "model/ply": "ply", "application/ply": "ply", "application/x-ply": "ply",
    "model/obj": "obj", "application/x-obj": "obj", "text/x-obj": "obj",
    "model/stl": "stl", "application/sla": "stl", "application/vnd.ms-pki.stl": "stl",
    "model/x.stl-binary": "stl", "model/x.stl-ascii": "stl", "application/x-stl": "stl",
    "model/off": "off", "application/x-off": "off",
    "model/gltf-binary": "glb", "model/gltf+json": "gltf",
    "application/x-npy": "npy", "application/npy": "npy",
}

#: Bodies up to this size in a format numpy reads (raw triangles, .npy, binary PLY) are
#: parsed on the event loop: such a parse takes well under a millisecond, less than the hop
#: to a worker thread and back.
INLINE_PARSE_BYTES = 256 * 1024
#: Builds of at most this many triangles are encoded and kept on the event loop too, and
#: their cache keys hashed there (a few hundred microseconds at most).
INLINE_TRIANGLES = 8192
#: Blob answers of builds of at least this many triangles are sent while they are written
#: (``wire.BlobWriter``) and while their host statistics are computed (format version 2
#: puts them last): the client receives the records meanwhile, instead of waiting for the
#: statistics (~20 ms) and the whole blob (60 MB, ~50 ms) for 1M triangles.
STREAM_TRIANGLES = 65536

_OPTION_NAMES = ("bins", "method", "c_trav", "c_isect", "max_leaf_size", "drop_invalid",
                 "subtree_threshold", "adaptive_bins", "quality", "max_cost_overhead",
                 "optimize")
_KNOWN_QUERY = {*_OPTION_NAMES, "format", "stats_only", "instancing", "dedupe"}


class BodyTooLarge(ClbvhError):
    """The request body exceeds ``max_body_bytes`` (413)."""

    kind = "body_too_large"


class Unauthorized(ClbvhError):
    """Missing or wrong ``Authorization: Bearer`` key (401)."""

    kind = "unauthorized"


class HTTPProblem(ClbvhError):
    """A protocol-level refusal from the router: no such route (404), method (405) …"""

    kind = "http_error"

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status
        self.kind = {404: "not_found", 405: "method_not_allowed"}.get(status, "http_error")


class TreeNotFound(HTTPProblem):
    """No stored tree has the id of a refit: unknown, expired or evicted (404)."""

    def __init__(self, message: str, **details: object) -> None:
        super().__init__(message, 404)
        self.kind = "tree_not_found"
        self.details = details


class InternalError(ClbvhError):
    """A bug: something raised that is not a ``ClbvhError`` (500)."""

    kind = "internal_error"


def status_of(error: ClbvhError) -> int:
    """The HTTP status of an error (the table in the module docstring)."""
    if isinstance(error, MeshTooLarge | BodyTooLarge):
        return 413
    if isinstance(error, MeshError):
        return 400
    if isinstance(error, OptionError):
        return 422
    if isinstance(error, Unauthorized):
        return 401
    if isinstance(error, Busy | DeviceError):
        return 503
    if isinstance(error, Cancelled):
        return 499  # nginx's "client closed request": nobody is there to read it
    if isinstance(error, HTTPProblem):
        return error.status
    if isinstance(error, InternalError):
        return 500
    return 400




# ------------------------------------------------------------------------------ app state


class ServiceState:
    """What the routes share: settings, metrics, devices and the scheduler."""

    def __init__(self, settings: Settings, devices: list[Device] | None) -> None:
        self.settings = settings
        self.metrics = Metrics()
        self.devices: list[Device] = list(devices or [])
        self.scheduler: Scheduler | None = None
        #: Why the service cannot build (device discovery failed), if it cannot.
        self.startup_error: ClbvhError | None = None
        #: Answers by content (service/cache.py) and trees by id for refits (store.py).
        self.cache = ResponseCache(settings.cache_bytes)
        self.trees = TreeStore(settings.tree_store_bytes, settings.tree_ttl_seconds)
        self.metrics.registry.register(ReuseCollector(self.cache, self.trees))
        self.refits_running = 0

    def start(self) -> None:
        """Open the devices and start the scheduler (its workers warm up in the background:
        ``/ready`` turns 200 once every device has compiled its programs)."""
        try:
            if not self.devices:
                from ..engine.device import select_devices

                self.devices = select_devices(self.settings.devices)
            self.scheduler = Scheduler(self.devices, self.settings.queue_size,
                                       retry_after=self.settings.retry_after_seconds,
                                       metrics=self.metrics)
            self.scheduler.start(warmup=warm_up)
        except ClbvhError as exc:
            log.error("no devices: %s", exc.message)
            self.startup_error = exc if isinstance(exc, DeviceError) else DeviceError(
                exc.message, **exc.details)

    def stop(self) -> None:
        if self.scheduler is not None:
            self.scheduler.close()


def warm_up(device: Device) -> None:
    """Build a tiny mesh on ``device`` so its programs are compiled before ``/ready``.

    The default options must succeed (else the device is not ready); the sweep method is
    warmed up too, but its failure only logs: binned builds can still be served.
    """
    from ..engine.api import build  # lazily: the engine pulls in OpenCL and the kernels

    rng = np.random.default_rng(0)
    soup = (rng.random((300, 1, 3)) + 0.05 * rng.standard_normal((300, 3, 3)))
    soup = soup.astype(np.float32)
    build(soup, BuildOptions(), device)
    try:
        build(soup, BuildOptions(method="sweep"), device)
    except Exception as exc:
        log.warning("warm-up of method=sweep on device %s failed: %s", device.index, exc)


# ------------------------------------------------------------------------------ middleware


class AccessLog:
    """Pure ASGI middleware: one JSON log line and request metrics per HTTP request.

    Pure ASGI rather than ``BaseHTTPMiddleware`` so the body still streams chunk by chunk
    to the route (which enforces the size limit) and client disconnects reach it.
    """

    def __init__(self, app: Callable[..., Awaitable[None]], state: ServiceState) -> None:
        self.app = app
        self.state = state

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        info: dict[str, Any] = {"status": 500, "bytes_in": 0, "bytes_out": 0}

        async def counting_receive() -> dict:
            message = await receive()
            if message["type"] == "http.request":
                info["bytes_in"] += len(message.get("body", b""))
            return message

        async def counting_send(message: dict) -> None:
            if message["type"] == "http.response.start":
                info["status"] = message["status"]
            elif message["type"] == "http.response.body":
                info["bytes_out"] += len(message.get("body", b""))
            await send(message)

        try:
            await self.app(scope, counting_receive, counting_send)
        finally:
            extra = scope.get("state", {})
            route = scope.get("route")
            path_template = getattr(route, "path", None) or "unmatched"
            record = {
                "method": scope["method"], "path": scope["path"], "status": info["status"],
                "bytes_in": info["bytes_in"], "bytes_out": info["bytes_out"],
                "triangles": extra.get("triangles"), "seconds": round(
                    time.perf_counter() - started, 6), "error": extra.get("error_kind"),
            }
            access_log.info(json.dumps(record, separators=(",", ":")))
            self.state.metrics.requests.labels(scope["method"], path_template,
                                               str(info["status"])).inc()


# ------------------------------------------------------------------------------ factory


def create_app(settings: Settings | None = None, *,
               devices: list[Device] | None = None) -> FastAPI:
    """The FastAPI app. Devices are opened at startup (lifespan), not here, so building the
    app (e.g. to list its routes) needs no OpenCL."""
    settings = settings or Settings()
    state = ServiceState(settings, devices)
    _configure_logging(settings.log_level)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await run_in_threadpool(state.start)
        try:
            yield
        finally:
            await run_in_threadpool(state.stop)

    app = FastAPI(
        title="clbvh", version=_version(), lifespan=lifespan,
        description="SAH bounding volume hierarchies over triangle meshes, built with "
                    "OpenCL on PoCL CPU devices.",
    )
    app.state.service = state

    async def require_key(request: Request) -> None:
        keys = settings.keys
        if not keys:
            return
        header = request.headers.get("authorization", "")
        scheme, _, token = header.partition(" ")
        token = token.strip()
        # Compare against every key (no early exit) so timing does not tell which matched.
        matches = [hmac.compare_digest(token.encode(), key.encode()) for key in keys]
        if scheme.lower() != "bearer" or not token or not any(matches):
            raise Unauthorized("a valid API key is required: Authorization: Bearer <key>")

    v1 = APIRouter(prefix="/v1", dependencies=[Depends(require_key)])

    @v1.post(
        "/bvh",
        summary="Build the BVH of a mesh",
        response_class=Response,
        responses={200: {"content": {BVH_MEDIA_TYPE: {}, "application/json": {}},
                         "description": "The wire blob, or the statistics as JSON"}},
        openapi_extra={"requestBody": {"required": True, "content": {
            "application/octet-stream": {}, TRIANGLES_MEDIA_TYPE: {}, "model/ply": {},
            "model/obj": {}, "model/stl": {}, "model/gltf-binary": {}}}},
    )
    async def build_bvh(
        request: Request,
        format: str | None = Query(None, description="ply, obj, stl, off, glb, gltf, npy or "
                                   "raw; default from Content-Type, else sniffed"),
        stats_only: bool = Query(False, description="Return only the statistics as JSON"),
        bins: int | None = Query(None, description="Centroid bins per axis (2..256)"),
        method: Literal["binned", "sweep"] | None = Query(None, description="Split search"),
        c_trav: float | None = Query(None, description="SAH traversal cost"),
        c_isect: float | None = Query(None, description="SAH intersection cost"),
        max_leaf_size: int | None = Query(None, description="Largest leaf (1..255)"),
        drop_invalid: bool | None = Query(None, description="Drop non-finite/out-of-range "
                                          "triangles instead of refusing the mesh"),
        subtree_threshold: int | None = Query(None, description="Finish nodes this small "
                                              "in one launch (0..4096)"),
        adaptive_bins: bool | None = Query(None, description="Fewer bins for small nodes: "
                                           "min(bins, 4 + n/16)"),
        quality: Literal["fast", "balanced", "high", "max"] | None = Query(
            None, description="Preset of bins/method (max: the exact sweep, then the "
            "optimiser); explicit options override it"),
        max_cost_overhead: float | None = Query(
            None, description="Accepted SAH cost above the exact sweep (0.02 = 2%; "
            "negative: below it): the fastest preset within it"),
        optimize: str | None = Query(
            None, description="Treelet restructuring after the greedy build: 0 (off), "
            "passes (1..16) or auto"),
        instancing: Literal["auto", "keep", "flatten"] = Query(
            "auto", description="glb/gltf scenes: keep instances as a two-level BVH "
            "(application/x-clbvh-instanced), flatten them, or auto: keep when a mesh is "
            "placed more than once and Accept allows it (service/instancing.py)"),
        dedupe: Literal["name", "content"] = Query(
            "name", description="Kept scenes: meshes are distinct by geometry name, or "
            "also by content"),
    ) -> Response:
        unknown = sorted(set(request.query_params) - _KNOWN_QUERY)
        if unknown:
            raise OptionError(f"unknown option {unknown[0]!r}; known: "
                              f"{', '.join(sorted(_KNOWN_QUERY))}", option=unknown[0])
        given = {"bins": bins, "method": method, "c_trav": c_trav, "c_isect": c_isect,
                 "max_leaf_size": max_leaf_size, "drop_invalid": drop_invalid,
                 "subtree_threshold": subtree_threshold, "adaptive_bins": adaptive_bins,
                 "optimize": parse_optimize(optimize)}
        options = resolve_options(quality, max_cost_overhead, **given)
        fmt = _request_format(request, format)
        accept = request.headers.get("accept", "")
        as_json = stats_only or ("application/json" in accept and BVH_MEDIA_TYPE not in accept)

        # The cache's body key is hashed while the body streams in, so a repeated request
        # is answered as soon as it has arrived, before parsing (service/cache.py).
        timing = Timing()
        body_hash = response_cache.hasher() if state.cache.enabled else None
        body = await _read_body(request, settings.max_body_bytes, body_hash)
        timing.body_complete("read", "read body")
        scene, answer = await _instanced(request, state, body, fmt, options, instancing,
                                         dedupe, as_json, timing)
        if answer is not None:  # a scene kept as two levels (never cached)
            return answer
        body_digest = body_hash.digest() if body_hash is not None else None
        key = response_cache.body_key(body_digest, fmt, options) if body_digest else None
        cached = state.cache.get(key, "body")
        if cached is not None:
            timing.lap("cache", "cache lookup")
            return await _answer(request, state, cached, as_json, "hit", timing)
        try:
            source = body if scene is None else scene
            parse_args = (source, fmt)
            parse_options = {"drop_invalid": options.drop_invalid,
                             "max_triangles": settings.max_triangles, "copy": False}
            if scene is None and inline_parse(body, fmt):  # a thread hop costs more
                triangles = load_triangles(*parse_args, **parse_options)
            else:
                triangles = await run_in_threadpool(
                    functools.partial(load_triangles, *parse_args, **parse_options))
        except ClbvhError:
            raise
        except Exception as exc:  # meshio converts everything; this is a bug if reached
            log.exception("mesh parsing raised an unexpected error")
            raise InternalError(f"unexpected error while reading the mesh: {exc}") from exc
        del body, source, parse_args
        timing.lap("parse", "parse + validate")
        request.state.triangles = triangles.count
        triangles_key = None
        if state.cache.enabled:  # the same mesh in another encoding is a hit too
            if triangles.count <= INLINE_TRIANGLES or (fmt == "raw" and triangles.dropped == 0):
                triangles_key = _triangles_key(triangles, fmt, body_digest, options)
            else:
                triangles_key = await run_in_threadpool(_triangles_key, triangles, fmt,
                                                        body_digest, options)
            cached = state.cache.get(triangles_key, "triangles")
            timing.lap("cache", "cache keys + lookup")
            if cached is not None:
                state.cache.alias(key, cached)
                return await _answer(request, state, cached, as_json, "hit", timing)
        state.cache.miss()

        # A large tree goes out while its host statistics are computed (_streamed_answer).
        stream = not as_json and triangles.count >= STREAM_TRIANGLES
        result = await _schedule(request, state, triangles, options, statistics=not stream)
        timing.lap("build", "queue wait + build" + ("" if stream else " + host statistics"))
        state.metrics.builds.labels("ok").inc()
        state.metrics.triangles.observe(triangles.count)
        seconds = result.stats.get("build_seconds")
        if isinstance(seconds, int | float):
            state.metrics.build_seconds.observe(float(seconds))
            timing.add("device", float(seconds), "device build (part of build)")

        encode = state.cache.enabled or not as_json
        if stream:
            return await _streamed_answer(state, result, triangles.count, options,
                                          [key, triangles_key], timing)
        if triangles.count <= INLINE_TRIANGLES:
            entry = _keep(state, result, triangles.count, options, encode, timing)
        else:
            entry = await run_in_threadpool(_keep, state, result, triangles.count, options,
                                            encode, timing)
        state.cache.put([key, triangles_key], entry)
        return await _answer(request, state, entry, as_json, "miss", timing)

    @v1.post(
        "/bvh/{tree_id}/refit",
        summary="Refit a built tree to moved vertices (same triangles, same order)",
        response_class=Response,
        responses={200: {"content": {BVH_MEDIA_TYPE: {}, "application/json": {}},
                         "description": "The refit tree's wire blob, or its statistics"},
                   404: {"description": "No tree with this id (unknown, expired, evicted)"}},
        openapi_extra={"requestBody": {"required": True, "content": {
            TRIANGLES_MEDIA_TYPE: {}}}},
    )
    async def refit_bvh(
        request: Request, tree_id: str,
        stats_only: bool = Query(False, description="Return only the statistics as JSON"),
    ) -> Response:
        """New bounds for the tree ``tree_id`` (the ``X-Clbvh-Tree-Id`` of its build) over
        new positions of its triangles: raw little-endian float32 (T, 3, 3) in the order of
        the build, the same T. The topology is kept; the boxes are refit bottom-up on a
        device. The statistics carry the refit tree's ``sah_cost``, the build's
        (``build_sah_cost``) and their ratio (``sah_cost_ratio``)."""
        from ..engine.refit import RAW_TRIANGLE_BYTES, TopologyMismatch

        unknown = sorted(set(request.query_params) - {"stats_only"})
        if unknown:
            raise OptionError(f"unknown option {unknown[0]!r} for a refit; known: stats_only",
                              option=unknown[0])
        content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if content_type not in ("", TRIANGLES_MEDIA_TYPE, "application/octet-stream"):
            from ..engine.errors import UnsupportedFormat

            raise UnsupportedFormat(f"a refit body is raw triangles ({TRIANGLES_MEDIA_TYPE}),"
                                    f" not {content_type!r}", content_type=content_type)
        tree = state.trees.get(tree_id)
        if tree is None:
            raise TreeNotFound(f"no tree with id {tree_id!r}: unknown, expired (idle for "
                               f"{settings.tree_ttl_seconds:g} s) or evicted; build it again",
                               tree_id=tree_id)
        expected = RAW_TRIANGLE_BYTES * tree.topology.triangle_count
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) != expected:
            raise TopologyMismatch.of(tree, int(declared))
        timing = Timing()
        body = await _read_body(request, settings.max_body_bytes)
        timing.body_complete("read", "read body")
        if len(body) != expected:
            raise TopologyMismatch.of(tree, len(body))
        parse = functools.partial(load_triangles, body, "raw",
                                  max_triangles=settings.max_triangles, copy=False)
        triangles = parse() if inline_parse(body, "raw") else await run_in_threadpool(parse)
        del body, parse
        timing.lap("parse", "parse + validate")
        request.state.triangles = triangles.count
        return await _refit(request, state, tree, triangles.array, stats_only, timing)

    @v1.get("/devices", summary="The OpenCL devices builds run on")
    async def list_devices() -> list[dict[str, Any]]:
        return [device.describe() for device in state.devices]

    app.include_router(v1)

    @app.get("/health", summary="Liveness: the process answers (always open, no device work)")
    async def health() -> dict[str, Any]:
        return {"status": "ok"}

    @app.get("/ready", summary="Readiness: devices open and programs compiled")
    async def ready() -> JSONResponse:
        scheduler = state.scheduler
        if scheduler is not None and scheduler.ready:
            healthy = len(scheduler.healthy_devices())
            return JSONResponse({"ready": True, "devices": healthy})
        if state.startup_error is not None:
            reason = state.startup_error.message
        elif scheduler is None:
            reason = "starting"
        elif any(d.healthy for d in state.devices):
            reason = "devices are warming up (compiling programs)"
        else:
            reason = "no healthy device"
        return JSONResponse({"ready": False, "reason": reason}, status_code=503,
                            headers={"Retry-After": str(settings.retry_after_seconds)})

    @app.get("/metrics", summary="Prometheus metrics", response_class=Response)
    async def metrics() -> Response:
        return Response(state.metrics.render(), media_type=state.metrics.content_type)

    _install_error_handlers(app, state)
    app.add_middleware(AccessLog, state=state)
    return app


# ------------------------------------------------------------------------------ helpers


def _request_format(request: Request, given: str | None) -> str | None:
    """``?format=`` wins; else the ``Content-Type``; ``octet-stream``/none means sniff."""
    if given:
        return normalize_format(given)
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if not content_type:
        return None
    if content_type in CONTENT_TYPES:
        return CONTENT_TYPES[content_type]
    from ..engine.errors import UnsupportedFormat

    raise UnsupportedFormat(
        f"unsupported Content-Type {content_type!r}: send a mesh file as "
        "application/octet-stream with ?format=, or raw triangles as "
        f"{TRIANGLES_MEDIA_TYPE}", content_type=content_type)


async def _read_body(request: Request, limit: int,
                     hasher: Any = None) -> bytes | memoryview:
    """The body, refused with 413 as soon as it passes ``limit`` (never held whole first).
    ``hasher`` (a hashlib object), if given, is updated with every chunk as it arrives.

    With a ``Content-Length`` the chunks are written straight into one buffer of that
    size (``wire.new_buffer``; no list of chunks joined at the end): a writable ``memoryview``
    the caller owns, so raw triangles can be used in place (``load_triangles(...,
    copy=False)``). Without one (chunked uploads) the chunks are joined into ``bytes``.
    """
    declared = request.headers.get("content-length")
    length = -1
    if declared is not None:
        try:
            length = int(declared)
        except ValueError:
            length = -1
        if length > limit:
            raise BodyTooLarge(f"the body is {length} bytes, more than the limit of {limit}",
                               bytes=length, max_body_bytes=limit)
    if length >= 0:
        from clbvh.client.wire import new_buffer

        buffer = new_buffer(length)
        received = 0
        async for chunk in request.stream():
            size = len(chunk)
            if received + size > length:  # more than declared (the server stops it first)
                raise BodyTooLarge(f"the body is longer than its Content-Length {length}",
                                   max_body_bytes=limit)
            buffer[received: received + size] = chunk
            received += size
            if hasher is not None and size:
                hasher.update(chunk)
        return buffer[:received]
    chunks: list[bytes] = []
    received = 0
    async for chunk in request.stream():
        received += len(chunk)
        if received > limit:
            raise BodyTooLarge(f"the body is larger than the limit of {limit} bytes",
                               max_body_bytes=limit)
        chunks.append(chunk)
        if hasher is not None:
            hasher.update(chunk)
    return b"".join(chunks)


def inline_parse(body: bytes | memoryview, fmt: str | None) -> bool:
    """Whether parsing ``body`` is cheap enough for the event loop (``INLINE_PARSE_BYTES``
    of raw triangles, .npy or binary PLY: numpy work only, no trimesh)."""
    if len(body) > INLINE_PARSE_BYTES:
        return False
    if fmt in ("raw", "npy"):
        return True
    head = bytes(body[:64])
    return fmt in ("ply", None) and head.startswith(b"ply") and b"format binary_" in head


class Timing:
    """The phases of one request, for the ``Server-Timing`` header.

    Each ``lap`` ends a phase where the previous one ended, so the phases add up to the
    request's time; ``add`` notes a figure measured elsewhere (the device's build time,
    part of ``build``). The total span ``clbvh`` (and ``X-Clbvh-Server-Seconds``) runs
    from the complete body to the answer, as before the phases existed.
    """

    def __init__(self) -> None:
        self.started = self.mark = self.received = time.perf_counter()
        self.spans: list[tuple[str, float, str]] = []

    def lap(self, name: str, description: str) -> None:
        now = time.perf_counter()
        self.spans.append((name, now - self.mark, description))
        self.mark = now

    def body_complete(self, name: str, description: str) -> None:
        self.lap(name, description)
        self.received = self.mark

    def add(self, name: str, seconds: float, description: str) -> None:
        self.spans.append((name, seconds, description))

    def header(self, total: float) -> str:
        """The total first (as before the phases existed), then the phases in order."""
        spans = [("clbvh", total, "body to answer"), *self.spans]
        return ", ".join(f'{name};dur={1000 * seconds:.3f};desc="{description}"'
                         for name, seconds, description in spans)


async def _schedule(request: Request, state: ServiceState, triangles: Any,
                    options: BuildOptions, statistics: bool = True) -> Any:
    """Submit to the scheduler; if the client disconnects first, cancel the job.
    ``statistics=False``: the result comes without its host statistics."""
    if state.scheduler is None:
        raise state.startup_error or DeviceError("no device is available")
    build = asyncio.ensure_future(state.scheduler.submit(triangles, options,
                                                         statistics=statistics))
    gone = asyncio.ensure_future(_disconnected(request))
    try:
        await asyncio.wait({build, gone}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        if not build.done():
            build.cancel()
            with contextlib.suppress(asyncio.CancelledError, ClbvhError):
                await build
        gone.cancel()
    if build.cancelled():
        raise Cancelled("the client disconnected before the build finished")
    return build.result()


async def _disconnected(request: Request) -> None:
    """Returns when the client closes the connection (the body is consumed by then)."""
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":
            return


def _encode(result: Any, triangle_count: int) -> memoryview:
    """The wire blob of a result, in one buffer (``wire.encode_buffer``: not copied into a
    ``bytes``; the response sends the buffer as it is)."""
    from clbvh.client.wire import encode_buffer  # the client owns the wire format

    # The engine's own output: skip the encoder's whole-tree walk (clients check on decode).
    return encode_buffer(result.arrays(), plain_json(result.stats),
                         triangle_count=triangle_count, check_tree=False)


# ------------------------------------------------------------------------------ reuse


def _triangles_key(triangles: Any, fmt: str | None, body_digest: bytes | None,
                   options: BuildOptions) -> str:
    """The cache's triangle key; a raw body with nothing dropped *is* the triangles, so its
    digest is reused rather than hashing the same bytes again."""
    if fmt == "raw" and triangles.dropped == 0 and body_digest is not None:
        digest = body_digest
    else:
        digest = response_cache.digest(triangles.array)
    return response_cache.triangles_key(digest, triangles.dropped, options)


def _keep(state: ServiceState, result: Any, triangle_count: int, options: BuildOptions,
          encode: bool, timing: Timing) -> CacheEntry:
    """A finished build as a cache entry (the blob encoded if it may be served), its tree
    kept in the tree store."""
    from ..engine.refit import Topology

    stats = plain_json(result.stats)
    blob = _encode(result, triangle_count) if encode else b""
    timing.lap("encode", "statistics + wire encode")
    tree_id = state.trees.put(Topology.of(result, triangle_count), options, stats)
    timing.lap("store", "tree store")
    return CacheEntry(blob, stats, triangle_count, tree_id)


async def _streamed_answer(state: ServiceState, result: Any, triangle_count: int,
                           options: BuildOptions, keys: list[str | None],
                           timing: Timing) -> Response:
    """A fresh build's blob, sent while worker threads write it and compute its statistics.

    ``result`` comes without its host statistics (``engine.build(statistics=False)``). One
    thread checks and writes the header and the arrays (``wire.BlobWriter.write_arrays``;
    arrays that fail the checks, an engine bug, cut the answer before its first byte, and
    are logged) while another
    computes the float64 statistics (``engine.finish_statistics``); every range of the
    buffer goes out as soon as it is final, and the statistics and the trailer last (format
    version 2 puts them after the arrays). The length is not known when the answer starts,
    so it is sent chunked. The tree store and the cache take the tree once its statistics
    exist; its id is drawn before, for the header. ``Server-Timing`` ends where the answer
    starts: its ``encode`` is the layout; the checks, the writing and the statistics
    overlap the transfer.
    """
    from clbvh.client.wire import BlobWriter

    from ..engine.api import finish_statistics
    from ..engine.refit import Topology

    loop = asyncio.get_running_loop()

    def statistics() -> dict[str, Any]:
        # One thread: the other core is busy sending the answer, so a second statistics
        # thread only competes with it (A/B, igea_loop1: 512 vs 516 ms raw, 515 vs 527 PLY).
        finish_statistics(result, options, parallel=False)
        return plain_json(result.stats)

    # The statistics first: they take longest, and need nothing but the result. The
    # writer's constructor only lays the blob out (microseconds); its checks of the arrays
    # run in its thread before the first byte is final, so the answer starts at once.
    stats = loop.run_in_executor(None, statistics)
    writer = BlobWriter(result.arrays(), None, triangle_count=triangle_count, check_tree=False)
    timing.lap("encode", "wire layout (the blob and its statistics are made as it is sent)")
    topology = Topology.of(result, triangle_count)
    tree_id = new_tree_id() if state.trees.admits(topology.nbytes) else None
    timing.lap("store", "tree store")
    ready: asyncio.Queue[int | None] = asyncio.Queue()

    def report(end: int) -> None:  # in the writer's thread, or on the loop for the last
        loop.call_soon_threadsafe(ready.put_nowait, end)

    arrays = loop.run_in_executor(None, writer.write_arrays, report)

    async def complete() -> tuple[memoryview, dict[str, Any]]:
        try:
            await arrays
            done = await stats
            return writer.finish(done), done  # statistics, trailer, checksum: microseconds
        except Exception:  # logged here: a client that went away never awaits this
            log.exception("writing a blob or its statistics failed")
            raise
        finally:
            ready.put_nowait(None)

    completion = asyncio.ensure_future(complete())
    # Its failure is logged in complete(); mark it seen, for a client that went away.
    completion.add_done_callback(lambda task: task.cancelled() or task.exception())

    async def keep() -> None:
        """After the answer's last byte: the tree store (which copies the topology) and
        the cache take the tree, off the answer's path."""
        blob, done = await completion
        if tree_id is not None:
            await run_in_threadpool(state.trees.put, topology, options, done, tree_id)
        state.cache.put(keys, CacheEntry(blob, done, triangle_count, tree_id))

    async def body() -> AsyncIterator[memoryview]:
        sent = 0
        while True:
            end = await ready.get()
            if end is None:
                break
            assert writer.view is not None
            if end > sent:
                yield writer.view[sent:end]
                sent = end
        await completion  # raises if writing or the statistics failed: the answer is cut
        assert writer.total_length is not None and writer.view is not None
        if sent < writer.total_length:
            yield writer.view[sent: writer.total_length]

    response = StreamingResponse(body(), media_type=BVH_MEDIA_TYPE,
                                 background=BackgroundTask(keep))
    return _timed(response, timing, tree_id, "miss")


def _restore_tree(state: ServiceState, entry: CacheEntry) -> str | None:
    """Put a cached answer's tree back into the store (it expired or was evicted)."""
    from clbvh.client.wire import decode

    from ..engine.refit import Topology

    arrays, stats = decode(entry.blob, verify_checksum=False)
    options = BuildOptions(**stats["options"])  # type: ignore[arg-type]
    return state.trees.put(Topology.of(arrays, entry.triangle_count), options, stats)


def _timed(response: Response, timing: Timing, tree_id: str | None,
           cache: str | None) -> Response:
    """The reuse and timing headers; the server's time runs from the complete body to this
    response, ``Server-Timing`` has its phases (``Timing``)."""
    timing.lap("answer", "answer")
    seconds = timing.mark - timing.received  # exactly the phases after the body
    response.headers["X-Clbvh-Server-Seconds"] = f"{seconds:.6f}"
    response.headers["Server-Timing"] = timing.header(seconds)
    if cache is not None:
        response.headers["X-Clbvh-Cache"] = cache
    if tree_id is not None:
        response.headers["X-Clbvh-Tree-Id"] = tree_id
    return response


async def _answer(request: Request, state: ServiceState, entry: CacheEntry, as_json: bool,
                  cache: str, timing: Timing) -> Response:
    """A build's answer from ``entry`` (fresh or cached): the blob or the statistics."""
    if cache == "hit":
        request.state.triangles = entry.triangle_count  # for the access log
        state.metrics.builds.labels("ok").inc()
    if cache == "hit" and entry.tree_id is not None and not state.trees.touch(entry.tree_id):
        # The answer outlived its tree in the store (TTL, memory): keep the tree again.
        entry.tree_id = await run_in_threadpool(_restore_tree, state, entry)
    if as_json:
        extra = {"cache": cache, **({"tree_id": entry.tree_id} if entry.tree_id else {})}
        response: Response = JSONResponse({**entry.stats, **extra})
    else:
        response = Response(entry.blob, media_type=BVH_MEDIA_TYPE)
    return _timed(response, timing, entry.tree_id, cache)


async def _refit(request: Request, state: ServiceState, tree: StoredTree,
                 triangles: np.ndarray, stats_only: bool, timing: Timing) -> Response:
    """Refit ``tree`` on the least busy healthy device, answer the blob or statistics."""
    from ..engine.refit import refit_on_device

    scheduler = state.scheduler
    if scheduler is None:
        raise state.startup_error or DeviceError("no device is available")
    devices = scheduler.healthy_devices()
    if not devices:
        raise DeviceError("no healthy OpenCL device is left to refit on",
                          retry_after=state.settings.retry_after_seconds)
    capacity = state.settings.queue_size * len(devices)
    if state.refits_running >= capacity:
        raise Busy(f"all {capacity} refit slots are taken; retry in "
                   f"{state.settings.retry_after_seconds:g} s",
                   retry_after=state.settings.retry_after_seconds, queue_size=capacity)
    device = min(devices, key=lambda d: (d.in_flight, d.index))
    state.refits_running += 1
    try:
        output = await run_in_threadpool(refit_on_device, tree.topology, triangles, device)
    finally:
        state.refits_running -= 1
    timing.lap("refit", "refit on the device")
    state.trees.record_refit(tree)
    accept = request.headers.get("accept", "")
    as_json = stats_only or ("application/json" in accept and BVH_MEDIA_TYPE not in accept)
    stats, blob = await run_in_threadpool(_refit_answer, tree, output, not as_json)
    timing.lap("encode", "statistics + wire encode")
    if as_json:
        return _timed(JSONResponse(stats), timing, tree.tree_id, None)
    return _timed(Response(blob, media_type=BVH_MEDIA_TYPE), timing, tree.tree_id, None)


def _refit_answer(tree: StoredTree, output: Any, encode: bool
                  ) -> tuple[dict, bytes | memoryview]:
    from ..engine.refit import refit_statistics

    result = tree.topology.result(output.node_min, output.node_max)
    result.stats = refit_statistics(result, tree.options, tree.build_stats, output)
    result.stats["tree_id"] = tree.tree_id
    stats = plain_json(result.stats)
    return stats, _encode(result, tree.topology.triangle_count) if encode else b""


# ------------------------------------------------------------------------------ instanced scenes


def _accepts_instanced(accept: str, as_json: bool) -> bool:
    from clbvh.client.wire import INSTANCED_MEDIA_TYPE

    return as_json or not accept.strip() or any(
        kind in accept for kind in (INSTANCED_MEDIA_TYPE, "*/*", "application/*"))


async def _instanced(request: Request, state: ServiceState, body: bytes | memoryview,
                     fmt: str | None, options: BuildOptions, mode: str, dedupe: str,
                     as_json: bool, timing: Timing) -> tuple[Any, Response | None]:
    """A glb/gltf scene built as two levels (``service/instancing.py``): ``(scene, answer)``.

    ``(None, None)``: not a scene, ``instancing=flatten``, or ``auto`` for a client whose
    ``Accept`` does not take the instanced type (the usual path runs, untouched).
    ``(scene, None)``: a scene ``auto`` flattens (no repeated geometry); the parsed scene
    is handed on so it is not parsed twice. ``keep`` with an ``Accept`` that excludes the
    instanced type is a 406.
    """
    from clbvh.client.wire import INSTANCED_MEDIA_TYPE

    from ..engine.instancing import (
        SCENE_FORMATS,
        build_instanced_async,
        keep_instanced,
        scene_instances,
    )
    from ..input.meshio import load_scene, sniff_format

    accept = request.headers.get("accept", "")
    accepted = _accepts_instanced(accept, as_json)
    if mode == "flatten" or (mode == "auto" and not accepted):
        return None, None
    scene_format = fmt or sniff_format(body)
    if scene_format not in SCENE_FORMATS:
        return None, None
    if not accepted:
        raise HTTPProblem(f"instancing=keep answers {INSTANCED_MEDIA_TYPE}, which the Accept "
                          f"header {accept!r} does not allow", 406)
    scene = await run_in_threadpool(load_scene, body, scene_format)
    instances = await run_in_threadpool(
        scene_instances, scene, scene_format, dedupe=dedupe,
        drop_invalid=options.drop_invalid, max_triangles=state.settings.max_triangles)
    if not keep_instanced(mode, instances):
        return scene, None
    request.state.triangles = instances.triangles_stored

    async def schedule(triangles: Any, build_options: BuildOptions) -> Any:
        return await _schedule(request, state, triangles, build_options)

    result = await build_instanced_async(instances, options, schedule)
    result.stats["instancing"] = mode
    state.metrics.builds.labels("ok").inc()
    state.metrics.triangles.observe(instances.triangles_stored)
    state.metrics.build_seconds.observe(float(result.stats["build_seconds"]))  # type: ignore[arg-type]
    if as_json:
        response: Response = JSONResponse(plain_json(result.stats))
    else:
        blob = await run_in_threadpool(result.to_bytes)
        response = Response(blob, media_type=INSTANCED_MEDIA_TYPE)
    timing.lap("build", "parse + builds + encode of the two levels")
    return scene, _timed(response, timing, None, None)


def _install_error_handlers(app: FastAPI, state: ServiceState) -> None:
    def respond(request: Request, error: ClbvhError) -> JSONResponse:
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
        return JSONResponse(plain_json(error.to_dict()), status_code=status, headers=headers)

    @app.exception_handler(ClbvhError)
    async def clbvh_error(request: Request, exc: ClbvhError) -> JSONResponse:
        return respond(request, exc)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        problems = exc.errors()
        first = problems[0] if problems else {}
        location = [str(p) for p in first.get("loc", ())]
        name = location[-1] if location else "request"
        message = f"{name}: {first.get('msg', 'invalid value')}"
        details: dict[str, Any] = {"option": name}
        if "input" in first:
            details["value"] = first["input"]
        return respond(request, OptionError(message, **details))

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return respond(request, HTTPProblem(str(exc.detail), exc.status_code))

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.error("unexpected error on %s %s", request.method, request.url.path,
                  exc_info=(type(exc), exc, exc.__traceback__))
        return respond(request, InternalError(f"internal error: {type(exc).__name__}"))


def _configure_logging(level: str) -> None:
    """JSON access lines go to stderr as they are (the message already is the JSON)."""
    for logger in (access_log, log, logging.getLogger("clbvh.scheduler")):
        if not logger.handlers:
            handler = logging.StreamHandler(sys.stderr)
            handler.setFormatter(logging.Formatter(
                "%(message)s" if logger is access_log else "%(levelname)s %(name)s: %(message)s"))
            logger.addHandler(handler)
            logger.propagate = False
        logger.setLevel("DEBUG" if level == "trace" else level.upper())


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("clbvh")
    except Exception:
        return "0"
