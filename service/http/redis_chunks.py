"""Large values in Redis as chunks, published atomically.

A 1M-triangle answer is ~60 MB: one command that size keeps Redis (single-threaded) busy
for longer than the short timeout every call has (``CLBVH_REDIS_TIMEOUT_SECONDS``), and
every other replica's calls wait behind it. So a value goes in pieces of
:data:`CHUNK_BYTES`, each a quick command: first *staged* under temporary keys (which
expire on their own if the writer dies), then published in the caller's ``MULTI``/``EXEC``
by ``RENAME`` (constant time) together with the keys that name it. A reader finds a value
whole or not at all; a value one of whose chunks was evicted (``allkeys-lru``) reads as
absent.
"""

from __future__ import annotations

import uuid
from typing import Any

from .redis_link import PREFIX

#: Bytes per chunk: a few milliseconds of Redis's time each.
CHUNK_BYTES = 4 << 20
#: Staged chunks not published by then expire (a writer that died mid-way).
STAGE_MS = 120_000


def chunk_keys(prefix: str, count: int) -> list[str]:
    return [f"{prefix}:c:{index}" for index in range(count)]


def stage(client: Any, data: bytes | bytearray | memoryview) -> list[str]:
    """Write ``data`` in chunks under fresh temporary keys; their names, in order."""
    view = memoryview(data).cast("B")
    base = f"{PREFIX}stage:{uuid.uuid4().hex}"
    count = max(1, -(-len(view) // CHUNK_BYTES))
    names = chunk_keys(base, count)
    with client.pipeline(transaction=False) as pipe:
        for index, name in enumerate(names):
            pipe.set(name, bytes(view[index * CHUNK_BYTES:(index + 1) * CHUNK_BYTES]),
                     px=STAGE_MS)
        pipe.execute()
    return names


def publish(pipe: Any, staged: list[str], prefix: str, ttl_ms: int | None) -> None:
    """Queue on ``pipe`` (a ``MULTI``) the renames of ``staged`` to ``prefix``'s chunk keys,
    each then expiring after ``ttl_ms`` (None: never)."""
    for name, final in zip(staged, chunk_keys(prefix, len(staged)), strict=True):
        pipe.rename(name, final)
        if ttl_ms is None:
            pipe.persist(final)
        else:
            pipe.pexpire(final, ttl_ms)


def fetch(client: Any, prefix: str, count: int) -> bytes | None:
    """The value under ``prefix``'s ``count`` chunks, or None if any is gone."""
    with client.pipeline(transaction=False) as pipe:
        for name in chunk_keys(prefix, count):
            pipe.get(name)
        pieces = pipe.execute()
    if any(piece is None for piece in pieces):
        return None
    return pieces[0] if count == 1 else b"".join(pieces)
