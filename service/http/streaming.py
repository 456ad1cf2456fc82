"""A large fresh build's blob, sent while worker threads write it and compute its host
statistics (format version 2 puts them last): the client receives the records meanwhile.

Steps: :func:`streamed_answer` starts the statistics and the writer (:class:`BlobStream`),
the body yields every range of the buffer once final, and the cache and tree store take
the tree after the last byte (:meth:`BlobStream.keep`).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from typing import Any

from clbvh.client.wire import BVH_MEDIA_TYPE, BlobWriter
from fastapi.responses import Response, StreamingResponse
from starlette.background import BackgroundTask
from starlette.concurrency import run_in_threadpool

from ..engine.options import BuildOptions
from ..engine.stats import plain_json
from ..engine.topology import Topology
from .cache import CacheEntry
from .reuse import offload
from .state import ServiceState
from .store import new_tree_id
from .timing import Timing, timed

log = logging.getLogger("clbvh.service")

#: Blob answers of builds of at least this many triangles are sent while they are written
#: (``wire.BlobWriter``) and while their host statistics are computed: the client receives
#: the records meanwhile, instead of waiting for the statistics and the whole blob.
STREAM_TRIANGLES = 65536


class BlobStream:
    """One streamed answer: the writer's thread, the statistics' thread, and the ranges of
    the buffer that are final, in order.

    ``result`` comes without its host statistics (``engine.build(statistics=False)``). One
    thread checks and writes the header and the arrays (``wire.BlobWriter.write_arrays``;
    arrays that fail the checks, an engine bug, cut the answer before its first byte, and
    are logged) while another computes the float64 statistics
    (``engine.finish_statistics``); the statistics and the trailer go last. The length is
    not known when the answer starts, so it is sent chunked.
    """

    def __init__(self, state: ServiceState, result: Any, triangle_count: int,
                 options: BuildOptions, keys: list[str | None]) -> None:
        self.state = state
        self.result = result
        self.triangle_count = triangle_count
        self.options = options
        self.keys = keys
        self.loop = asyncio.get_running_loop()
        self.ready: asyncio.Queue[int | None] = asyncio.Queue()
        self.writer: BlobWriter | None = None
        self.topology: Topology | None = None
        self.tree_id: str | None = None
        self.completion: asyncio.Future[tuple[memoryview, dict[str, Any]]] | None = None

    def statistics(self) -> dict[str, Any]:
        """The host statistics, in a worker thread."""
        from ..engine.api import finish_statistics

        # One thread: the other core is busy sending the answer, so a second statistics
        # thread only competes with it.
        finish_statistics(self.result, self.options, parallel=False)
        return plain_json(self.result.stats)

    def start(self, timing: Timing) -> None:
        """Start the statistics and the writer; draw the tree's id for the header."""
        # The statistics first: they take longest, and need nothing but the result. The
        # writer's constructor only lays the blob out (microseconds); its checks of the
        # arrays run in its thread before the first byte is final, so the answer starts
        # at once.
        stats = self.loop.run_in_executor(None, self.statistics)
        self.writer = BlobWriter(self.result.arrays(), None,
                                 triangle_count=self.triangle_count, check_tree=False)
        timing.lap("encode", "wire layout (the blob and its statistics are made as it is sent)")
        self.topology = Topology.of(self.result, self.triangle_count)
        self.tree_id = new_tree_id() if self.state.trees.admits(self.topology.nbytes) else None
        timing.lap("store", "tree store")
        arrays = self.loop.run_in_executor(None, self.writer.write_arrays, self.report)
        self.completion = asyncio.ensure_future(self.complete(arrays, stats))
        # Its failure is logged in complete(); mark it seen, for a client that went away.
        self.completion.add_done_callback(lambda task: task.cancelled() or task.exception())

    def report(self, end: int) -> None:
        """The buffer is final up to ``end`` (in the writer's thread, or on the loop)."""
        self.loop.call_soon_threadsafe(self.ready.put_nowait, end)

    async def complete(self, arrays: asyncio.Future[Any],
                       stats: asyncio.Future[dict[str, Any]]
                       ) -> tuple[memoryview, dict[str, Any]]:
        """The whole blob and its statistics, once both threads are done."""
        assert self.writer is not None
        try:
            await arrays
            done = await stats
            return self.writer.finish(done), done  # statistics, trailer, checksum: µs
        except Exception:  # logged here: a client that went away never awaits this
            log.exception("writing a blob or its statistics failed")
            raise
        finally:
            self.ready.put_nowait(None)

    async def body(self) -> AsyncIterator[memoryview]:
        """Every range of the buffer as soon as it is final; cut if writing fails."""
        assert self.writer is not None and self.completion is not None
        sent = 0
        while True:
            end = await self.ready.get()
            if end is None:
                break
            assert self.writer.view is not None
            if end > sent:
                yield self.writer.view[sent:end]
                sent = end
        await self.completion  # raises if writing or the statistics failed
        assert self.writer.total_length is not None and self.writer.view is not None
        if sent < self.writer.total_length:
            yield self.writer.view[sent: self.writer.total_length]

    async def keep(self) -> None:
        """After the answer's last byte: the tree store (which copies the topology) and
        the cache take the tree, off the answer's path."""
        assert self.completion is not None
        blob, done = await self.completion
        if self.tree_id is not None:
            await run_in_threadpool(self.state.trees.put, self.topology, self.options, done,
                                    self.tree_id)
        await offload(self.state.cache.put, self.keys,
                      CacheEntry(blob, done, self.triangle_count, self.tree_id))


async def streamed_answer(state: ServiceState, result: Any, triangle_count: int,
                          options: BuildOptions, keys: list[str | None],
                          timing: Timing) -> Response:
    """A fresh build's blob, sent while it is written (``BlobStream``). ``Server-Timing``
    ends where the answer starts: its ``encode`` is the layout; the checks, the writing
    and the statistics overlap the transfer."""
    stream = BlobStream(state, result, triangle_count, options, keys)
    stream.start(timing)
    response = StreamingResponse(stream.body(), media_type=BVH_MEDIA_TYPE,
                                 background=BackgroundTask(stream.keep))
    return timed(response, timing, stream.tree_id, "miss")
