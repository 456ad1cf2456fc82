"""What the sync and async clients share: request building, response parsing, retry policy.

Everything here is free of I/O (no sockets, no sleeping), so ``Client`` and ``AsyncClient``
are thin loops around it and behave identically by construction.
"""

from __future__ import annotations

import email.utils
import functools
import os
import random
import time
from collections.abc import AsyncIterator, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from . import wire
from .bvh import BVH
from .checksum import crc32
from .errors import (
    MESH_ERROR_KINDS,
    OPTION_ERROR_KIND,
    TREE_NOT_FOUND_KIND,
    FormatError,
    MeshInputError,
    MeshRejected,
    OptionRejected,
    PayloadTooLarge,
    ProxyError,
    RequestTimeout,
    ServiceBusy,
    ServiceError,
    TransportError,
    TreeNotFound,
    Unauthorized,
)
from .meshes import mesh_triangles

DEFAULT_BASE_URL = "http://127.0.0.1:8000"
#: Builds of large meshes take a while on CPU devices: generous read, short connect.
DEFAULT_TIMEOUT = httpx.Timeout(300.0, connect=10.0)
#: ``Content-Type`` of a mesh file (its format travels as ``?format=<suffix>``).
FILE_MEDIA_TYPE = "application/octet-stream"
#: Status codes worth retrying: the service says "busy, come back later" (503), or a proxy
#: in front of it lost the replica (502) or timed out on it (504). Builds and refits are
#: idempotent by content, so sending one again is safe.
RETRY_STATUSES = frozenset({502, 503, 504})
#: Transport failures worth retrying: the connection failed or broke (a replica died), not
#: a read timeout (a build that takes longer than ``timeout`` would only take longer again).
RETRY_TRANSPORT_ERRORS = (httpx.ConnectError, httpx.ConnectTimeout, httpx.RemoteProtocolError,
                          httpx.ReadError, httpx.WriteError)
#: Response header naming the stored tree of a build (the id a refit takes).
TREE_ID_HEADER = "X-Clbvh-Tree-Id"


@functools.cache
def _user_agent() -> str:
    try:
        from importlib.metadata import version

        return f"clbvh-client/{version('clbvh')}"
    except Exception:  # not installed as a distribution (e.g. a source checkout)
        return "clbvh-client"


@dataclass(frozen=True)
class RetryPolicy:
    """How long to keep re-sending a request that failed in a way that passes: the service
    busy (503), a proxy that lost or timed out on a replica (502, 504), a connection that
    failed or broke. The body is sent again from its start each time.

    The wait before retry *k* (0-based) is the service's ``Retry-After`` when given,
    otherwise ``backoff · 2^k`` capped at ``max_backoff``; plus up to ``jitter`` of it at
    random, so that many clients told the same ``Retry-After`` do not return in lockstep.
    The client gives up after ``retries`` retries, or as soon as the next wait would end
    more than ``total`` seconds after the first attempt started.
    """

    retries: int = 4
    backoff: float = 0.5
    max_backoff: float = 30.0
    total: float = 120.0
    jitter: float = 0.1

    def delay(self, attempt: int, retry_after: float | None, elapsed: float,
              rand: float | None = None) -> float | None:
        """Seconds to wait before retry number ``attempt`` (0-based), or None to give up."""
        if attempt >= self.retries:
            return None
        if retry_after is not None:
            wait = max(0.0, retry_after)
        else:
            wait = min(self.max_backoff, self.backoff * 2.0**attempt)
        wait *= 1.0 + self.jitter * (random.random() if rand is None else rand)
        if elapsed + wait > self.total:
            return None
        return wait


DEFAULT_RETRY_POLICY = RetryPolicy()


# ---------------------------------------------------------------------------------------
# meshes -> request bodies


class ArrayBody:
    """Raw triangles (or a file's bytes, :meth:`of_file`) as a request body, sent as slices
    of the array's own memory.

    No copy of the whole body into one ``bytes`` first (38.7 MB for 1M triangles): the
    HTTP layer copies one slice at a time, while it is in cache. Iterable any number of
    times (a retry sends it again); :meth:`chunks` for ``httpx.Client``, :meth:`achunks`
    for ``httpx.AsyncClient``; ``bytes(body)`` is the whole body.
    """

    CHUNK = 1 << 20

    def __init__(self, triangles: np.ndarray) -> None:
        array = np.ascontiguousarray(triangles, dtype="<f4")
        self._array = array  # the memory the view points into
        self._view = memoryview(array).cast("B")

    @classmethod
    def of_file(cls, path: Path) -> ArrayBody:
        """A file's bytes, read into one pooled buffer (``wire.new_array``: pages mapped up
        front) and sent in slices like triangles, instead of one fresh ``bytes`` of the whole
        file that the HTTP layer would copy again."""
        with path.open("rb", buffering=0) as file:
            size = os.fstat(file.fileno()).st_size
            buffer = wire.new_array((size,), np.uint8)
            view = memoryview(buffer).cast("B")
            filled = 0
            while filled < size:
                read = file.readinto(view[filled:])
                if not read:  # the file shrank while it was read
                    break
                filled += read
        body = cls.__new__(cls)
        body._array = buffer
        body._view = view[:filled]
        return body

    def __len__(self) -> int:
        return self._view.nbytes

    def __bytes__(self) -> bytes:
        return self._view.tobytes()

    def chunks(self) -> Iterator[memoryview]:
        for start in range(0, len(self), self.CHUNK):
            yield self._view[start: start + self.CHUNK]

    async def achunks(self) -> AsyncIterator[memoryview]:
        for chunk in self.chunks():
            yield chunk


def request_content(content: bytes | ArrayBody | None, asynchronous: bool = False) -> object:
    """What httpx sends for a :class:`RequestSpec`'s content (an ``ArrayBody``'s slices,
    whose ``Content-Length`` the spec's headers give)."""
    if isinstance(content, ArrayBody):
        return content.achunks() if asynchronous else content.chunks()
    return content


@dataclass(frozen=True)
class MeshBody:
    """A mesh ready to send: the body, its content type and query parameters."""

    content: bytes | ArrayBody
    content_type: str
    params: dict[str, str] = field(default_factory=dict)


def mesh_body(mesh: object) -> MeshBody:
    """The request body for ``mesh``: a file's bytes with ``?format=``, or raw triangles.

    Paths (``str`` or ``os.PathLike``) are sent verbatim with their suffix as the format,
    except ``.npy`` files, which hold (T,3,3) triangles and are sent as raw triangles.
    """
    if isinstance(mesh, str | os.PathLike):
        path = Path(mesh)
        suffix = path.suffix.lower().lstrip(".")
        if suffix == "npy":
            return _triangle_body(np.load(path, allow_pickle=False))
        params = {"format": suffix} if suffix else {}
        large = path.stat().st_size > ArrayBody.CHUNK  # small files: one bytes is cheaper
        return MeshBody(ArrayBody.of_file(path) if large else path.read_bytes(),
                        FILE_MEDIA_TYPE, params)
    if isinstance(mesh, bytes | bytearray | memoryview):
        raise MeshInputError(
            "raw bytes are ambiguous: pass a path, a (T, 3, 3) array or (vertices, faces)"
        )
    return _triangle_body(mesh)


def _triangle_body(mesh: object) -> MeshBody:
    return MeshBody(ArrayBody(mesh_triangles(mesh)), wire.TRIANGLES_MEDIA_TYPE)


def option_params(options: Mapping[str, object]) -> dict[str, str]:
    """Build options as query parameters; ``None`` means "the service's default"."""
    params: dict[str, str] = {}
    for name, value in options.items():
        if value is None:
            continue
        if isinstance(value, bool):
            params[name] = "true" if value else "false"
        elif isinstance(value, np.generic):
            params[name] = str(value.item())
        else:
            params[name] = str(value)
    return params


# ---------------------------------------------------------------------------------------
# requests and responses


@dataclass(frozen=True)
class RequestSpec:
    """One logical request; the clients send it, re-sending it on 503 if ``retry``."""

    method: str
    path: str
    params: dict[str, str] = field(default_factory=dict)
    headers: dict[str, str] = field(default_factory=dict)
    content: bytes | ArrayBody | None = None
    retry: bool = True


def parse_retry_after(value: str | None, now: float | None = None) -> float | None:
    """``Retry-After`` in seconds: delta-seconds or an HTTP-date; None if absent or invalid."""
    if value is None:
        return None
    value = value.strip()
    try:
        seconds = float(value)
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return None
        seconds = when.timestamp() - (time.time() if now is None else now)
    if seconds != seconds:  # NaN
        return None
    return max(0.0, seconds)


def _validation_message(detail: object) -> tuple[str, bool]:
    """FastAPI's default error ``detail``: its text, and whether it is about query params."""
    if isinstance(detail, list):
        parts, all_query = [], bool(detail)
        for item in detail:
            if isinstance(item, Mapping):
                location = [str(p) for p in item.get("loc", [])]
                all_query &= bool(location) and location[0] == "query"
                parts.append(f"{'.'.join(location[1:]) or 'request'}: {item.get('msg', item)}")
            else:
                all_query = False
                parts.append(str(item))
        return "; ".join(parts), all_query
    return str(detail), False


def error_from_response(response: httpx.Response) -> ServiceError:
    """The typed exception for a non-2xx response (mapping: ``client/errors.py``)."""
    status = response.status_code
    try:
        parsed = response.json()
    except ValueError:
        parsed = None
    about_query = False
    body: Mapping[str, object] | str
    if isinstance(parsed, dict) and isinstance(parsed.get("error"), str):
        body, kind = parsed, parsed["error"]
        message = str(parsed.get("message") or response.reason_phrase)
    elif isinstance(parsed, dict) and "detail" in parsed:  # FastAPI's own errors
        body, kind = parsed, "request_validation" if status == 422 else "http_error"
        message, about_query = _validation_message(parsed["detail"])
    else:
        body, kind = response.text, "unknown"
        message = _page_title(response.text) or response.reason_phrase
        if status not in (401, 413):  # nginx's own 413 is still "too large" to the caller
            if not message.startswith(str(status)):
                message = f"{status} {message}"
            return ProxyError(status, response.headers.get("Server"), message, body)

    if status == 401 or kind == "unauthorized":
        return Unauthorized(status, kind, message, body)
    if status == 413:
        return PayloadTooLarge(status, kind, message, body)
    if status == 503 or kind == "busy":
        retry_after = parse_retry_after(response.headers.get("Retry-After"))
        if retry_after is None and isinstance(body, Mapping):
            candidate = body.get("retry_after")
            if isinstance(candidate, int | float) and not isinstance(candidate, bool):
                retry_after = max(0.0, float(candidate))
        return ServiceBusy(status, kind, message, body, retry_after=retry_after)
    if status == 404 and kind == TREE_NOT_FOUND_KIND:
        return TreeNotFound(status, kind, message, body)
    if 400 <= status < 500:
        if kind == OPTION_ERROR_KIND or (kind == "request_validation" and about_query):
            return OptionRejected(status, kind, message, body)
        if kind in MESH_ERROR_KINDS:
            return MeshRejected(status, kind, message, body)
    return ServiceError(status, kind, message, body)


def _page_title(text: str) -> str:
    """The title of an HTML error page (nginx: ``<title>502 Bad Gateway</title>``), else
    the start of the text."""
    import re

    match = re.search(r"<title>([^<]{1,200})</title>", text, re.IGNORECASE)
    return match.group(1).strip() if match else text.strip()[:300]


def _media_type(response: httpx.Response) -> str:
    return response.headers.get("Content-Type", "").split(";")[0].strip().lower()


#: Media types of a build's binary answer (read into a :class:`BlobSink`).
BLOB_MEDIA_TYPES = frozenset({wire.BVH_MEDIA_TYPE, wire.INSTANCED_MEDIA_TYPE, FILE_MEDIA_TYPE})


class BlobSink:
    """A binary answer written into one buffer as its chunks arrive (no list of chunks
    joined at the end), its CRC-32 computed on the way over every byte but the last 4 (the
    stored checksum), while each chunk is still in cache, so the decoder compares
    checksums instead of reading the whole blob again.

    ``length``: the answer's ``Content-Length``; ``None`` for a streamed answer of unknown
    length (a version 2 blob sent while its statistics are computed): the buffer is then
    sized from the blob's header (the arrays, plus room for the statistics) and grows if
    it must.
    """

    def __init__(self, length: int | None) -> None:
        self.length = length
        self.buffer: memoryview | None = wire.new_buffer(length) if length is not None else None
        self.received = 0
        #: CRC-32 of bytes ``[0, _crc_end)``: all but the last 4 once the answer is complete.
        self.crc = 0
        self._crc_end = 0
        self._head = bytearray()  # unknown length: the first bytes, until the header is in
        #: Derives the tree's links while the records arrive (``wire.LinkDecoder``).
        self.links: wire.LinkDecoder | None = None
        self._links_tried = False

    def write(self, chunk: bytes) -> None:
        start, end = self.received, self.received + len(chunk)
        if self.length is not None:
            if end > self.length:
                raise FormatError(f"the answer is longer than its Content-Length {self.length}")
            crc_end = min(end, self.length - wire.CHECKSUM_SIZE)
        else:
            crc_end = end - wire.CHECKSUM_SIZE  # the last 4 bytes so far may be the checksum
            if (self.buffer is None or end > len(self.buffer)) and not self._reserve(chunk, end):
                return  # the header is not complete yet
        assert self.buffer is not None
        self.buffer[start:end] = chunk
        self.received = end
        if crc_end > self._crc_end:
            self.crc = crc32(self.buffer[self._crc_end:crc_end], self.crc)
            self._crc_end = crc_end
        if not self._links_tried and end >= wire.HEADER_SIZE:
            self._links_tried = True
            self.links = wire.LinkDecoder.start(self.buffer[: wire.HEADER_SIZE])
        if self.links is not None:
            self.links.feed(self.buffer, end)

    def _reserve(self, chunk: bytes, end: int) -> bool:
        """Make room for ``end`` bytes; False while the header is still incomplete (the
        chunk is kept aside until it is)."""
        if self.buffer is None:
            self._head += chunk
            if len(self._head) < wire.HEADER_SIZE:
                return False
            head, self._head = bytes(self._head), bytearray()
            self.buffer = wire.new_buffer(max(wire.expected_length(head), len(head)))
            self.received = 0
            self.write(head)
            return False
        grown = wire.new_buffer(max(end, 2 * len(self.buffer)))
        grown[: self.received] = self.buffer[: self.received]
        self.buffer = grown
        return True

    def result(self) -> memoryview:
        """The whole answer (read-only); ``FormatError`` if it ended early."""
        if self.length is not None and self.received != self.length:
            raise FormatError(f"truncated: the answer ended after {self.received} of its "
                              f"{self.length} bytes")
        if self.buffer is None:  # shorter than a header: the decoder says what is wrong
            return memoryview(bytes(self._head))
        return self.buffer[: self.received].toreadonly()

    @classmethod
    def for_response(cls, response: httpx.Response) -> BlobSink | None:
        """A sink for a successful binary answer without content coding, of known length
        or streamed; None for anything else (read as usual)."""
        length = response.headers.get("Content-Length")
        coding = response.headers.get("Content-Encoding", "identity").strip().lower()
        if (not response.is_success or coding != "identity"
                or (length is not None and not length.isdigit())
                or _media_type(response) not in BLOB_MEDIA_TYPES):
            return None
        return cls(None if length is None else int(length))


class ClientCore:
    """Configuration plus the request/response halves of every endpoint (no I/O)."""

    def __init__(self, base_url: str, *, api_key: str | None,
                 retries: int | RetryPolicy, check_tree: bool = False) -> None:
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        #: Decode answers with the whole-tree structure check (``wire.decode``'s
        #: ``check_tree``); by default the checksum verifies an answer and the structure is
        #: checked by ``BVH.intersect`` (``BVH.check``) when it is first traversed.
        self.check_tree = check_tree
        self.retry_policy = retries if isinstance(retries, RetryPolicy) else RetryPolicy(
            retries=int(retries)
        )

    def http_options(self, timeout: float | httpx.Timeout | None,
                     headers: Mapping[str, str] | None) -> dict[str, object]:
        """Keyword arguments for ``httpx.Client``/``httpx.AsyncClient``."""
        merged = {"User-Agent": _user_agent()}
        if self.api_key:
            merged["Authorization"] = f"Bearer {self.api_key}"
        merged.update(headers or {})
        return {"base_url": self.base_url, "timeout": timeout, "headers": merged}

    # -- requests ------------------------------------------------------------------------

    def build_request(self, mesh: object, options: Mapping[str, object],
                      *, stats_only: bool = False) -> RequestSpec:
        body = mesh_body(mesh)
        params = {**body.params, **option_params(options)}
        accept = "application/json" if stats_only else wire.BVH_MEDIA_TYPE
        if not stats_only and options.get("instancing") in ("keep", "auto"):
            # Asking for instancing: a scene may come back as a two-level container.
            accept = f"{wire.INSTANCED_MEDIA_TYPE}, {wire.BVH_MEDIA_TYPE};q=0.9"
        return RequestSpec(
            "POST", "/v1/bvh", params=params,
            headers={"Content-Type": body.content_type, "Accept": accept,
                     "Content-Length": str(len(body.content))},
            content=body.content,
        )

    def refit_request(self, tree_id: object, triangles: object, *,
                      stats_only: bool = False) -> RequestSpec:
        """``POST /v1/bvh/{id}/refit``: new positions of the tree's triangles, raw."""
        from urllib.parse import quote

        if isinstance(tree_id, BVH):
            tree_id = tree_id.tree_id
        if not isinstance(tree_id, str) or not tree_id:
            raise ValueError("refit needs the tree id of a build (BVH.tree_id); this tree "
                             "has none (loaded from a file, or the service keeps no trees)")
        body = _triangle_body(triangles)
        accept = "application/json" if stats_only else wire.BVH_MEDIA_TYPE
        return RequestSpec(
            "POST", f"/v1/bvh/{quote(tree_id, safe='')}/refit",
            headers={"Content-Type": body.content_type, "Accept": accept,
                     "Content-Length": str(len(body.content))},
            content=body.content,
        )

    def devices_request(self) -> RequestSpec:
        return RequestSpec("GET", "/v1/devices", headers={"Accept": "application/json"})

    def health_request(self) -> RequestSpec:
        # A health probe reports the state now: no retrying a 503.
        return RequestSpec("GET", "/health", headers={"Accept": "application/json"},
                           retry=False)

    def retry_delay_after_error(self, spec: RequestSpec, exc: httpx.RequestError, attempt: int,
                                elapsed: float) -> float | None:
        """Seconds to wait before re-sending ``spec`` after a transport failure, or None to
        raise it (not retryable, or the policy's budget is spent)."""
        if not spec.retry or not isinstance(exc, RETRY_TRANSPORT_ERRORS):
            return None
        return self.retry_policy.delay(attempt, None, elapsed)

    def describe(self, spec: RequestSpec) -> str:
        return f"{spec.method} {self.base_url}{spec.path}"

    # -- responses -----------------------------------------------------------------------

    def retry_delay(self, spec: RequestSpec, response: httpx.Response, attempt: int,
                    elapsed: float) -> float | None:
        """Seconds to wait before re-sending ``spec``, or None to stop and handle ``response``."""
        if not spec.retry or response.status_code not in RETRY_STATUSES:
            return None
        retry_after = parse_retry_after(response.headers.get("Retry-After"))
        return self.retry_policy.delay(attempt, retry_after, elapsed)

    @staticmethod
    def check(response: httpx.Response) -> httpx.Response:
        if not response.is_success:
            raise error_from_response(response)
        return response

    def parse_build(self, response: httpx.Response, sink: BlobSink | None = None) -> BVH:
        """The tree of a build or refit answer: from ``sink`` when the body was read into
        one (its checksum computed on the way), else from ``response.content``."""
        media_type = _media_type(response)
        data = sink.result() if sink is not None else response.content
        if media_type == wire.INSTANCED_MEDIA_TYPE:
            from .instanced import InstancedBVH

            return InstancedBVH.from_bytes(data)  # type: ignore[return-value]
        if media_type not in (wire.BVH_MEDIA_TYPE, FILE_MEDIA_TYPE, ""):
            raise FormatError(
                f"expected {wire.BVH_MEDIA_TYPE} from the service, got {media_type!r}"
            )
        if wire.peek_layout(data) in wire.WIDE_LAYOUTS:
            from .wide import WideBVH

            return WideBVH.from_bytes(data)  # type: ignore[return-value]
        bvh = BVH.from_bytes(data, check_tree=self.check_tree,
                             checksum=sink.crc if sink is not None else None,
                             links=sink.links if sink is not None else None)
        bvh.tree_id = response.headers.get(TREE_ID_HEADER)
        return bvh

    @staticmethod
    def parse_json(response: httpx.Response) -> object:
        try:
            return response.json()
        except ValueError as exc:
            raise FormatError(
                f"expected JSON from {response.request.url.path}, got {_media_type(response)!r}"
            ) from exc

    def parse_stats(self, response: httpx.Response) -> dict[str, object]:
        stats = self.parse_json(response)
        if not isinstance(stats, dict):
            raise FormatError(f"statistics must be a JSON object, got {type(stats).__name__}")
        return stats

    def parse_devices(self, response: httpx.Response) -> list[dict[str, object]]:
        devices = self.parse_json(response)
        if isinstance(devices, dict) and isinstance(devices.get("devices"), list):
            devices = devices["devices"]  # tolerate an enveloped list
        if not isinstance(devices, list):
            raise FormatError(f"expected a list of devices, got {type(devices).__name__}")
        return devices

    def parse_health(self, response: httpx.Response) -> dict[str, object]:
        health = self.parse_json(response)
        return health if isinstance(health, dict) else {"status": health}


def transport_error(description: str, exc: httpx.RequestError) -> TransportError:
    """Our exception for an httpx request failure (the original stays as ``__cause__``)."""
    kind = RequestTimeout if isinstance(exc, httpx.TimeoutException) else TransportError
    return kind(f"{description}: {type(exc).__name__}: {exc}")
