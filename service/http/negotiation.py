"""What a request is and what it accepts: the mesh format of its body (``Content-Type`` or
``?format=``) and the answer's media type (``Accept``, ``stats_only``).

The media types are the wire format's (``clbvh.client.wire``): the client defines them.
"""

from __future__ import annotations

from clbvh.client.wire import BVH_MEDIA_TYPE, INSTANCED_MEDIA_TYPE, TRIANGLES_MEDIA_TYPE
from fastapi import Request

from ..engine.errors import UnsupportedFormat
from ..input.meshio import normalize_format

JSON_MEDIA_TYPE = "application/json"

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


def content_type(request: Request) -> str:
    """The request's media type, lower case, without parameters ("" if none)."""
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def request_format(request: Request, given: str | None) -> str | None:
    """``?format=`` wins; else the ``Content-Type``; ``octet-stream``/none means sniff."""
    if given:
        return normalize_format(given)
    media_type = content_type(request)
    if not media_type:
        return None
    if media_type in CONTENT_TYPES:
        return CONTENT_TYPES[media_type]
    raise UnsupportedFormat(
        f"unsupported Content-Type {media_type!r}: send a mesh file as "
        "application/octet-stream with ?format=, or raw triangles as "
        f"{TRIANGLES_MEDIA_TYPE}", content_type=media_type)


def wants_json(request: Request, stats_only: bool) -> bool:
    """Whether the answer is the statistics as JSON rather than the wire blob."""
    accept = request.headers.get("accept", "")
    return stats_only or (JSON_MEDIA_TYPE in accept and BVH_MEDIA_TYPE not in accept)


def accepts_instanced(accept: str, as_json: bool) -> bool:
    """Whether an answer may be the instanced container (``INSTANCED_MEDIA_TYPE``)."""
    return as_json or not accept.strip() or any(
        kind in accept for kind in (INSTANCED_MEDIA_TYPE, "*/*", "application/*"))
