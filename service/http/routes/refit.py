"""``POST /v1/bvh/{tree_id}/refit``: new bounds for a stored tree over moved vertices."""

from __future__ import annotations

import numpy as np
from clbvh.client.protocol import RAW_TRIANGLE_BYTES
from clbvh.client.wire import BVH_MEDIA_TYPE, TRIANGLES_MEDIA_TYPE
from fastapi import Query, Request
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from ...engine.errors import DeviceError, MeshError, OptionError, UnsupportedFormat
from ...engine.refit import RefitOutput, TopologyMismatch, refit_statistics
from ...engine.stats import plain_json
from ..answers import encode_result
from ..body import declared_length, inline_parse, parse_triangles, read_body
from ..dispatch import schedule_refit
from ..errors import BodyTimeout, BodyTooLarge, TreeNotFound, Unauthorized
from ..negotiation import content_type, wants_json
from ..openapi import BINARY, error_responses, tree_answer
from ..reuse import offload
from ..scheduler import Busy
from ..state import ServiceState, State
from ..store import StoredTree
from ..timing import Timing, timed
from . import v1_router

router = v1_router()

#: The media types a refit body may declare ("" = none).
REFIT_CONTENT_TYPES = ("", TRIANGLES_MEDIA_TYPE, "application/octet-stream")


@router.post(
    "/bvh/{tree_id}/refit",
    summary="Refit a built tree to moved vertices (same triangles, same order)",
    response_class=Response,
    responses={200: tree_answer("The refit tree's wire blob, or its statistics"),
               **error_responses(
                   MeshError, TreeNotFound, BodyTooLarge, OptionError, Unauthorized,
                   BodyTimeout, Busy, DeviceError, descriptions={
                       400: "The body is not the tree's triangles: another count, another "
                            "media type, non-finite or out-of-range coordinates",
                       422: "An unknown query option (a refit knows stats_only)"})},
    openapi_extra={"requestBody": {"required": True, "content": {
        media_type: BINARY for media_type in REFIT_CONTENT_TYPES if media_type}}},
)
async def refit_bvh(
    request: Request, tree_id: str,
    state: State,
    stats_only: bool = Query(False, description="Return only the statistics as JSON"),
) -> Response:
    """New bounds for the tree ``tree_id`` (the ``X-Clbvh-Tree-Id`` of its build) over
    new positions of its triangles: raw little-endian float32 (T, 3, 3) in the order of
    the build, the same T. The topology is kept; the boxes are refit bottom-up on a
    device. The statistics carry the refit tree's ``sah_cost``, the build's
    (``build_sah_cost``) and their ratio (``sah_cost_ratio``)."""
    check_refit_request(request)
    tree = await find_tree(state, tree_id)
    expected = RAW_TRIANGLE_BYTES * tree.topology.triangle_count
    declared = declared_length(request)
    if declared is not None and declared >= 0 and declared != expected:
        raise TopologyMismatch.of(tree_id, tree.topology.triangle_count, declared)
    timing = Timing()
    body = await read_body(request, state.settings.max_body_bytes)
    timing.body_complete("read", "read body")
    if len(body) != expected:
        raise TopologyMismatch.of(tree_id, tree.topology.triangle_count, len(body))
    source: object = body
    if tree.topology.prim_index.shape[0] < tree.topology.triangle_count:
        # Built with drop_invalid: the dropped triangles' positions are not read, and the
        # validation names the others by their index in the body.
        positions = np.frombuffer(body, dtype="<f4").reshape(-1, 3, 3)
        blank = tree.topology.blank_unreferenced
        source = (blank(positions) if inline_parse(body, "raw")
                  else await run_in_threadpool(blank, positions))
    fmt = "raw" if source is body else None
    triangles = await parse_triangles(source, fmt, max_triangles=state.settings.max_triangles,
                                      inline=inline_parse(body, "raw"))
    del body
    timing.lap("parse", "parse + validate")
    request.state.triangles = triangles.count
    return await refit_and_answer(request, state, tree, triangles.array,
                                  wants_json(request, stats_only), timing)


def check_refit_request(request: Request) -> None:
    """Refuse unknown query options (422) and a body that is not raw triangles (400)."""
    unknown = sorted(set(request.query_params) - {"stats_only"})
    if unknown:
        raise OptionError(f"unknown option {unknown[0]!r} for a refit; known: stats_only",
                          option=unknown[0])
    media_type = content_type(request)
    if media_type not in REFIT_CONTENT_TYPES:
        raise UnsupportedFormat(f"a refit body is raw triangles ({TRIANGLES_MEDIA_TYPE}),"
                                f" not {media_type!r}", content_type=media_type)


async def find_tree(state: ServiceState, tree_id: str) -> StoredTree:
    """The stored tree of ``tree_id``, or a 404 that says why it may be gone."""
    tree = await offload(state.trees.get, tree_id)
    if tree is None:
        raise TreeNotFound(f"no tree with id {tree_id!r}: unknown, expired (idle for "
                           f"{state.settings.tree_ttl_seconds:g} s) or evicted; build it again",
                           tree_id=tree_id)
    return tree


async def refit_and_answer(request: Request, state: ServiceState, tree: StoredTree,
                           triangles: np.ndarray, as_json: bool, timing: Timing) -> Response:
    """Refit ``tree`` through the scheduler, answer the blob or the statistics."""
    output = await schedule_refit(request, state, tree.topology, triangles)
    timing.lap("refit", "queue wait + refit on the device")
    await offload(state.trees.record_refit, tree)
    stats, blob = await run_in_threadpool(refit_answer, tree, output, not as_json)
    timing.lap("encode", "statistics + wire encode")
    if as_json:
        return timed(JSONResponse(stats), timing, tree.tree_id, None)
    return timed(Response(blob, media_type=BVH_MEDIA_TYPE), timing, tree.tree_id, None)


def refit_answer(tree: StoredTree, output: RefitOutput, encode: bool
                 ) -> tuple[dict, bytes | memoryview]:
    """The refit tree's statistics and (if ``encode``) its wire blob."""
    result = tree.topology.result(output.node_min, output.node_max)
    result.stats = refit_statistics(result, tree.options, tree.build_stats, output)
    result.stats["tree_id"] = tree.tree_id
    stats = plain_json(result.stats)
    return stats, encode_result(result, tree.topology.triangle_count) if encode else b""
