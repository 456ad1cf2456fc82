"""A request body's bytes in one contiguous buffer that grows as they arrive.

Why not one buffer of the declared ``Content-Length`` up front: host buffers are mapped with
their pages (``clbvh.client.memory``), so a client that declares 400 MB and sends 36 bytes
would hold 400 MB of the server's memory for as long as it keeps the connection. Here the
buffer starts at :data:`FIRST_BYTES` and grows :data:`GROWTH`-fold (capped at the declared
length) as the bytes come, so it is never more than ``GROWTH`` times what has arrived; the
copies on the way cost ``1/(GROWTH - 1)`` of the body (a 38 MB body: 1 + 8 MB copied).
"""

from __future__ import annotations

from clbvh.client.memory import host_buffer

#: The first buffer of a body (one pooled size class; smaller bodies get exactly their size).
FIRST_BYTES = 1 << 20
#: How much larger each next buffer is than the bytes it must hold.
GROWTH = 8


class GrowingBody:
    """Append chunks; :meth:`view` is the body so far, a writable ``memoryview`` the caller
    owns (raw triangles are used in place: ``load_triangles(..., copy=False)``)."""

    def __init__(self, expected: int | None = None) -> None:
        #: The declared length, if any: the buffer never grows beyond it.
        self.expected = expected
        self.size = 0
        self._buffer: memoryview | None = None

    @property
    def capacity(self) -> int:
        return 0 if self._buffer is None else len(self._buffer)

    def append(self, chunk: bytes | bytearray | memoryview) -> None:
        end = self.size + len(chunk)
        if end > self.capacity:
            self._grow(end)
        assert self._buffer is not None
        self._buffer[self.size: end] = chunk
        self.size = end

    def _grow(self, needed: int) -> None:
        capacity = max(needed, FIRST_BYTES, GROWTH * self.size)
        if self.expected is not None and needed <= self.expected:
            capacity = min(capacity, self.expected)
        buffer = host_buffer(capacity)
        if self._buffer is not None:
            buffer[: self.size] = self._buffer[: self.size]
        self._buffer = buffer

    def view(self) -> memoryview:
        if self._buffer is None:
            return memoryview(bytearray())
        return self._buffer[: self.size]
