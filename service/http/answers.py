"""A build's answer: the wire blob or the statistics as JSON, from a fresh build or the
cache, and the entry the cache and the tree store keep of it."""

from __future__ import annotations

from typing import Any

from clbvh.client.wire import BVH_MEDIA_TYPE, decode, encode_buffer, encode_wide
from fastapi import Request
from fastapi.responses import JSONResponse, Response, StreamingResponse
from starlette.concurrency import run_in_threadpool

from ..engine.options import BuildOptions
from ..engine.stats import plain_json
from ..engine.topology import Topology
from .cache import CacheEntry
from .reuse import offload
from .state import ServiceState
from .timing import Timing, timed

#: Builds of at most this many triangles are encoded and kept on the event loop, and their
#: cache keys hashed there (a few hundred microseconds at most).
INLINE_TRIANGLES = 8192


def encode_result(result: Any, triangle_count: int) -> memoryview:
    """The wire blob of a result, in one buffer (``wire.encode_buffer``: not copied into a
    ``bytes``; the response sends the buffer as it is)."""
    # The engine's own output: skip the encoder's whole-tree walk (clients check on decode).
    if result.wide is not None:
        return memoryview(encode_wide(result.wide.arrays(), plain_json(result.stats),
                                      triangle_count=triangle_count, check_tree=False))
    return encode_buffer(result.arrays(), plain_json(result.stats),
                         triangle_count=triangle_count, check_tree=False)


def keep_result(state: ServiceState, result: Any, triangle_count: int,
                options: BuildOptions, encode: bool, timing: Timing) -> CacheEntry:
    """A finished build as a cache entry (the blob encoded if it may be served), its tree
    kept in the tree store."""
    stats = plain_json(result.stats)
    blob = encode_result(result, triangle_count) if encode else b""
    timing.lap("encode", "statistics + wire encode")
    tree_id = state.trees.put(Topology.of(result, triangle_count), options, stats)
    timing.lap("store", "tree store")
    return CacheEntry(blob, stats, triangle_count, tree_id)


def restore_tree(state: ServiceState, entry: CacheEntry) -> str | None:
    """Put a cached answer's tree back into the store (it expired or was evicted)."""
    blob = entry.blob if entry.source is None else entry.source.read()
    arrays, stats = decode(blob, verify_checksum=False)
    options = BuildOptions(**stats["options"])  # type: ignore[arg-type]
    return state.trees.put(Topology.of(arrays, entry.triangle_count), options, stats)


async def answer_entry(request: Request, state: ServiceState, entry: CacheEntry,
                       as_json: bool, cache: str, timing: Timing) -> Response:
    """A build's answer from ``entry`` (fresh or cached): the blob or the statistics."""
    if cache == "hit":
        request.state.triangles = entry.triangle_count  # for the access log
        state.metrics.builds.labels("ok").inc()
    if cache == "hit" and entry.tree_id is not None and not await offload(
            state.trees.touch, entry.tree_id):
        # The answer outlived its tree in the store (TTL, memory): keep the tree again.
        entry.tree_id = await run_in_threadpool(restore_tree, state, entry)
    if as_json:
        extra = {"cache": cache, **({"tree_id": entry.tree_id} if entry.tree_id else {})}
        response: Response = JSONResponse({**entry.stats, **extra})
    elif entry.source is not None:  # a large answer in Redis: sent as its chunks arrive
        response = StreamingResponse(entry.source.stream(), media_type=BVH_MEDIA_TYPE,
                                     headers={"Content-Length": str(entry.source.length)})
    else:
        response = Response(entry.blob, media_type=BVH_MEDIA_TYPE)
    return timed(response, timing, entry.tree_id, cache)
