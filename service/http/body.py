"""The request body: read within the size limit (hashed as it arrives, for the cache), then
parsed into validated triangles, on the event loop when that is cheaper than a thread hop."""

from __future__ import annotations

import functools
import logging
from typing import Any

from fastapi import Request
from starlette.concurrency import run_in_threadpool

from ..engine.errors import ClbvhError
from ..input.meshio import Triangles, load_triangles
from .body_buffer import GrowingBody
from .errors import BodyTooLarge, InternalError

log = logging.getLogger("clbvh.service")

#: Bodies up to this size in a format numpy reads (raw triangles, .npy, binary PLY) are
#: parsed on the event loop: such a parse takes well under a millisecond, less than the hop
#: to a worker thread and back.
INLINE_PARSE_BYTES = 256 * 1024


def declared_length(request: Request) -> int | None:
    """The request's ``Content-Length`` as a number, or None (absent or not a number)."""
    declared = request.headers.get("content-length")
    if declared is None:
        return None
    try:
        return int(declared)
    except ValueError:
        return None


async def read_body(request: Request, limit: int, hasher: Any = None) -> memoryview:
    """The body, refused with 413 as soon as it passes ``limit`` (never held whole first).
    ``hasher`` (a hashlib object), if given, is updated with every chunk as it arrives.

    The chunks are written into one buffer that grows as they arrive (``GrowingBody``:
    never more than a few times what has arrived, whatever ``Content-Length`` declares),
    a writable ``memoryview`` the caller owns, so raw triangles can be used in place
    (``load_triangles(..., copy=False)``).
    """
    length = declared_length(request)
    if length is not None and length > limit:
        raise BodyTooLarge(f"the body is {length} bytes, more than the limit of {limit}",
                           bytes=length, max_body_bytes=limit)
    expected = length if length is not None and length >= 0 else None
    body = GrowingBody(expected)
    async for chunk in request.stream():
        size = len(chunk)
        if expected is not None and body.size + size > expected:
            # More than declared (the server stops it first).
            raise BodyTooLarge(f"the body is longer than its Content-Length {expected}",
                               max_body_bytes=limit)
        if body.size + size > limit:
            raise BodyTooLarge(f"the body is larger than the limit of {limit} bytes",
                               max_body_bytes=limit)
        if size:
            body.append(chunk)
            if hasher is not None:
                hasher.update(chunk)
    return body.view()


def inline_parse(body: bytes | memoryview, fmt: str | None) -> bool:
    """Whether parsing ``body`` is cheap enough for the event loop (``INLINE_PARSE_BYTES``
    of raw triangles, .npy or binary PLY: numpy work only, no trimesh)."""
    if len(body) > INLINE_PARSE_BYTES:
        return False
    if fmt in ("raw", "npy"):
        return True
    head = bytes(body[:64])
    return fmt in ("ply", None) and head.startswith(b"ply") and b"format binary_" in head


async def parse_triangles(source: Any, fmt: str | None, *, drop_invalid: bool = False,
                          max_triangles: int, inline: bool) -> Triangles:
    """``load_triangles`` of a body (or an already parsed scene), on the event loop when
    ``inline``, else in a worker thread. Anything but the project's typed errors is a bug
    and becomes an ``InternalError`` (500)."""
    parse = functools.partial(load_triangles, source, fmt, drop_invalid=drop_invalid,
                              max_triangles=max_triangles, copy=False)
    try:
        return parse() if inline else await run_in_threadpool(parse)
    except ClbvhError:
        raise
    except Exception as exc:  # meshio converts everything; this is a bug if reached
        log.exception("mesh parsing raised an unexpected error")
        raise InternalError(f"unexpected error while reading the mesh: {exc}") from exc
