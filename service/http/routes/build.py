"""``POST /v1/bvh``: a mesh in, its BVH out (the wire blob, or the statistics as JSON).

Steps of one build: the options from the query (:func:`build_options`), the body (hashed
as it arrives), a two-level scene answer if asked for, the cache by body, the parse, the
cache by triangles, the build on the scheduler, and the answer (streamed when large).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

from clbvh.client.wire import INSTANCED_MEDIA_TYPE, TRIANGLES_MEDIA_TYPE
from fastapi import Depends, Query, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from ...engine.errors import DeviceError, MeshError, MeshTooLarge, OptionError
from ...engine.options import QUALITY_WORST_OVERHEAD, BuildOptions, parse_optimize, resolve_options
from ...input.meshio import Triangles
from .. import cache as response_cache
from ..answers import INLINE_TRIANGLES, answer_entry, keep_result
from ..body import inline_parse, parse_triangles, read_body
from ..cache import CacheEntry
from ..dispatch import schedule_build
from ..errors import BodyTimeout, BodyTooLarge, NotAcceptable, Unauthorized
from ..instanced import instanced_answer
from ..negotiation import request_format, wants_json
from ..openapi import BINARY, error_responses, tree_answer
from ..reuse import is_remote, offload
from ..scheduler import Busy
from ..state import ServiceState, State
from ..streaming import STREAM_TRIANGLES, streamed_answer
from ..timing import Timing
from . import v1_router

router = v1_router()

#: The build options a query may set (``BuildOptions`` fields), and every query name known.
OPTION_NAMES = ("bins", "method", "c_trav", "c_isect", "max_leaf_size", "drop_invalid",
                "subtree_threshold", "adaptive_bins", "quality", "max_cost_overhead",
                "optimize", "layout")
KNOWN_QUERY = frozenset({*OPTION_NAMES, "format", "stats_only", "instancing", "dedupe"})
#: Options of which a query may give one only (``resolve_options``), and the spec's key
#: that lists such groups.
EXCLUSIVE_OPTIONS = ("quality", "max_cost_overhead")
EXCLUSIVE_KEY = "x-mutually-exclusive-parameters"


def build_options(
    request: Request,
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
        None, description="Preset of bins/method (max: the exact sweep, then the optimiser); "
        "explicit options override it. Exclusive with max_cost_overhead (both: 422)"),
    max_cost_overhead: float | None = Query(
        None, ge=min(QUALITY_WORST_OVERHEAD.values()),
        description="Accepted SAH cost above the exact sweep (0.02 = 2%; negative: below "
        "it): the fastest preset within it. Exclusive with quality (both: 422)"),
    optimize: str | None = Query(
        None, description="Treelet restructuring after the greedy build: 0 (off), passes "
        "(1..16) or auto"),
    layout: Literal["bvh2", "bvh4", "bvh8"] | None = Query(
        None, description="bvh2 (the binary tree), or the tree collapsed by SAH into a 4- or "
        "8-wide tree (docs/FORMAT.md, \"Wide trees\"; answered whole, never streamed)"),
) -> BuildOptions:
    """The build options of the query (a route dependency); an unknown name is a 422."""
    unknown = sorted(set(request.query_params) - KNOWN_QUERY)
    if unknown:
        raise OptionError(f"unknown option {unknown[0]!r}; known: "
                          f"{', '.join(sorted(KNOWN_QUERY))}", option=unknown[0])
    given = {"bins": bins, "method": method, "c_trav": c_trav, "c_isect": c_isect,
             "max_leaf_size": max_leaf_size, "drop_invalid": drop_invalid,
             "subtree_threshold": subtree_threshold, "adaptive_bins": adaptive_bins,
             "optimize": parse_optimize(optimize), "layout": layout}
    return resolve_options(quality, max_cost_overhead, **given)


@dataclass
class BuildRequest:
    """One build request as it goes through the steps of ``build_bvh``."""

    request: Request
    state: ServiceState
    options: BuildOptions
    fmt: str | None
    as_json: bool
    timing: Timing = field(default_factory=Timing)
    #: The cache's key of the body and of the triangles (None: cache off or not yet known).
    body_digest: bytes | None = None
    body_key: str | None = None
    triangles_key: str | None = None

    async def cached(self, entry: CacheEntry) -> Response:
        """The answer of a cache hit."""
        return await answer_entry(self.request, self.state, entry, self.as_json, "hit",
                                  self.timing)


@router.post(
    "/bvh",
    summary="Build the BVH of a mesh",
    response_class=Response,
    responses={200: tree_answer("The wire blob (a kept glb/gltf scene: the instanced "
                                "container), or the statistics as JSON", instanced=True),
               **error_responses(MeshError, MeshTooLarge, BodyTooLarge, OptionError,
                                 Unauthorized, NotAcceptable, BodyTimeout, Busy,
                                 DeviceError)},
    openapi_extra={
        "requestBody": {"required": True, "content": {
            media_type: BINARY for media_type in (
                "application/octet-stream", TRIANGLES_MEDIA_TYPE, "model/ply", "model/obj",
                "model/stl", "model/gltf-binary", "model/gltf+json", "application/x-npy")}},
        # Query parameters are described one by one: the pair that excludes itself is
        # stated here (and in both parameters' descriptions).
        EXCLUSIVE_KEY: [list(EXCLUSIVE_OPTIONS)],
    },
)
async def build_bvh(
    request: Request,
    state: State,
    options: Annotated[BuildOptions, Depends(build_options)],
    format: str | None = Query(None, description="ply, obj, stl, off, glb, gltf, npy or "
                               "raw; default from Content-Type, else sniffed"),
    stats_only: bool = Query(False, description="Return only the statistics as JSON"),
    instancing: Literal["auto", "keep", "flatten"] = Query(
        "auto", description="glb/gltf scenes: keep instances as a two-level BVH "
        f"({INSTANCED_MEDIA_TYPE}), flatten them, or auto: keep when a mesh is "
        "placed more than once and Accept allows it (input/scenes.py)"),
    dedupe: Literal["name", "content"] = Query(
        "name", description="Kept scenes: meshes are distinct by geometry name, or "
        "also by content"),
) -> Response:
    job = BuildRequest(request, state, options, request_format(request, format),
                       wants_json(request, stats_only))
    # The cache's body key is hashed while the body streams in, so a repeated request
    # is answered as soon as it has arrived, before parsing (cache.py).
    body_hash = response_cache.hasher() if state.cache.enabled else None
    body = await read_body(request, state.settings.max_body_bytes, body_hash)
    job.timing.body_complete("read", "read body")
    scene, answer = await instanced_answer(request, state, body, job.fmt, options, instancing,
                                           dedupe, job.as_json, job.timing)
    if answer is not None:  # a scene kept as two levels (never cached)
        return answer
    cached = await lookup_body(job, body_hash)
    if cached is not None:
        return await job.cached(cached)
    triangles = await parse_mesh(job, body if scene is None else scene, scene is None)
    del body, scene  # the triangles are all that is needed from here on
    cached = await lookup_triangles(job, triangles)
    if cached is not None:
        return await job.cached(cached)
    return await build_and_answer(job, triangles)


async def lookup_body(job: BuildRequest, body_hash: Any) -> CacheEntry | None:
    """The cached answer of the same body with the same options, if any."""
    job.body_digest = body_hash.digest() if body_hash is not None else None
    if job.body_digest:
        job.body_key = response_cache.body_key(job.body_digest, job.fmt, job.options)
    cached = await offload(job.state.cache.get, job.body_key, "body")
    if cached is not None:
        job.timing.lap("cache", "cache lookup")
    return cached


async def parse_mesh(job: BuildRequest, source: Any, is_body: bool) -> Triangles:
    """The validated triangles of the body (or of its already parsed scene)."""
    inline = is_body and inline_parse(source, job.fmt)  # a thread hop costs more
    triangles = await parse_triangles(source, job.fmt, drop_invalid=job.options.drop_invalid,
                                      max_triangles=job.state.settings.max_triangles,
                                      inline=inline)
    job.timing.lap("parse", "parse + validate")
    job.request.state.triangles = triangles.count
    return triangles


async def lookup_triangles(job: BuildRequest, triangles: Triangles) -> CacheEntry | None:
    """The cached answer of the same triangles in any encoding, if any (a miss is counted)."""
    cache = job.state.cache
    if not cache.enabled:
        cache.miss()
        return None
    if triangles.count <= INLINE_TRIANGLES or (job.fmt == "raw" and triangles.dropped == 0):
        job.triangles_key = triangles_key(triangles, job.fmt, job.body_digest, job.options)
    else:
        job.triangles_key = await run_in_threadpool(triangles_key, triangles, job.fmt,
                                                    job.body_digest, job.options)
    cached = await offload(cache.get, job.triangles_key, "triangles")
    job.timing.lap("cache", "cache keys + lookup")
    if cached is not None:
        await offload(cache.alias, job.body_key, cached)
        return cached
    cache.miss()
    return None


def triangles_key(triangles: Triangles, fmt: str | None, body_digest: bytes | None,
                  options: BuildOptions) -> str:
    """The cache's triangle key; a raw body with nothing dropped *is* the triangles, so its
    digest is reused rather than hashing the same bytes again."""
    if fmt == "raw" and triangles.dropped == 0 and body_digest is not None:
        digest = body_digest
    else:
        digest = response_cache.digest(triangles.array)
    if triangles.kept is not None:  # prim_index names source triangles: where they were
        digest += response_cache.digest(triangles.kept)
    return response_cache.triangles_key(digest, triangles.dropped, options)


async def build_and_answer(job: BuildRequest, triangles: Triangles) -> Response:
    """Build on the scheduler, count it, and answer: streamed while the host statistics
    are computed for a large tree, else from a cache entry."""
    state, timing = job.state, job.timing
    # Wide trees are collapsed from the finished binary tree: answered whole.
    stream = (not job.as_json and triangles.count >= STREAM_TRIANGLES
              and job.options.layout == "bvh2")
    result = await schedule_build(job.request, state, triangles, job.options,
                                  statistics=not stream)
    timing.lap("build", "queue wait + build" + ("" if stream else " + host statistics"))
    state.metrics.builds.labels("ok").inc()
    state.metrics.triangles.observe(triangles.count)
    seconds = result.stats.get("build_seconds")
    if isinstance(seconds, int | float):
        state.metrics.build_seconds.observe(float(seconds))
        timing.add("device", float(seconds), "device build (part of build)")
    keys = [job.body_key, job.triangles_key]
    if stream:
        return await streamed_answer(state, result, triangles.source_count, job.options,
                                     keys, timing)
    encode = state.cache.enabled or not job.as_json
    if triangles.count <= INLINE_TRIANGLES and not is_remote(state.trees):
        entry = keep_result(state, result, triangles.source_count, job.options, encode,
                            timing)
    else:
        entry = await run_in_threadpool(keep_result, state, result, triangles.source_count,
                                        job.options, encode, timing)
    await offload(state.cache.put, keys, entry)
    return await answer_entry(job.request, state, entry, job.as_json, "miss", timing)
