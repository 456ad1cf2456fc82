"""glb/gltf scenes answered as two levels (``input/scenes.py``) when the request's
``instancing`` mode and ``Accept`` ask for it, or when ``auto`` finds repeated geometry."""

from __future__ import annotations

from typing import Any

from clbvh.client.wire import INSTANCED_MEDIA_TYPE
from fastapi import Request
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from ..engine.options import BuildOptions
from ..engine.stats import plain_json
from ..input.meshio import load_scene, sniff_format
from ..input.scenes import (
    SCENE_FORMATS,
    build_instanced_async,
    keep_instanced,
    scene_instances,
)
from .dispatch import schedule_build
from .errors import NotAcceptable
from .negotiation import accepts_instanced
from .state import ServiceState
from .timing import Timing, timed


async def instanced_answer(request: Request, state: ServiceState, body: bytes | memoryview,
                           fmt: str | None, options: BuildOptions, mode: str, dedupe: str,
                           as_json: bool, timing: Timing) -> tuple[Any, Response | None]:
    """A glb/gltf scene built as two levels: ``(scene, answer)``.

    ``(None, None)``: not a scene, ``instancing=flatten``, or ``auto`` for a client whose
    ``Accept`` does not take the instanced type (the usual path runs, untouched).
    ``(scene, None)``: a scene ``auto`` flattens (no repeated geometry); the parsed scene
    is handed on so it is not parsed twice. ``keep`` with an ``Accept`` that excludes the
    instanced type is a 406.
    """
    accept = request.headers.get("accept", "")
    accepted = accepts_instanced(accept, as_json)
    if mode == "flatten" or (mode == "auto" and not accepted):
        return None, None
    scene_format = fmt or sniff_format(body)
    if scene_format not in SCENE_FORMATS:
        return None, None
    if not accepted:
        raise NotAcceptable(f"instancing=keep answers {INSTANCED_MEDIA_TYPE}, which the Accept "
                            f"header {accept!r} does not allow")
    scene = await run_in_threadpool(load_scene, body, scene_format)
    instances = await run_in_threadpool(
        scene_instances, scene, scene_format, dedupe=dedupe,
        drop_invalid=options.drop_invalid, max_triangles=state.settings.max_triangles)
    if not keep_instanced(mode, instances):
        return scene, None
    request.state.triangles = instances.triangles_stored
    return scene, await build_two_levels(request, state, instances, options, mode, as_json,
                                         timing)


async def build_two_levels(request: Request, state: ServiceState, instances: Any,
                           options: BuildOptions, mode: str, as_json: bool,
                           timing: Timing) -> Response:
    """The two-level build of a kept scene, each of its builds through the scheduler."""

    async def schedule(triangles: Any, build_options: BuildOptions) -> Any:
        return await schedule_build(request, state, triangles, build_options)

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
    return timed(response, timing, None, None)
