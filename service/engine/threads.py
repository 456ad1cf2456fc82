"""Host work split over the calling thread and one helper thread, piece by piece.

numpy releases the GIL inside large array operations, so two threads run them on two cores.
Pieces are taken in turn by whichever thread is free rather than split in fixed halves, so
both threads end together even when one is slowed by what else runs. The helper is shared;
a caller that finishes every piece before the helper started on its share does not wait
for it.
"""

from __future__ import annotations

import concurrent.futures
import threading
from collections.abc import Callable
from typing import Any

_helper: concurrent.futures.ThreadPoolExecutor | None = None
_helper_lock = threading.Lock()


def _helper_pool() -> concurrent.futures.ThreadPoolExecutor:
    global _helper
    with _helper_lock:
        if _helper is None:
            _helper = concurrent.futures.ThreadPoolExecutor(1, "clbvh-helper")
        return _helper


def run_pieces(count: int, work: Callable[[int], None]) -> None:
    """``work(k)`` for every ``k`` in ``range(count)``, each once, on this thread and the
    helper; returns when all are done. ``work`` must only touch piece ``k``'s output."""
    pieces = iter(range(count))
    pieces_lock = threading.Lock()

    def take_pieces() -> None:
        while True:
            with pieces_lock:
                k = next(pieces, None)
            if k is None:
                return
            work(k)

    helper = _helper_pool().submit(take_pieces)
    take_pieces()
    if not helper.cancel():  # started (or done): it may still be in its last piece
        helper.result()


def side_by_side(*tasks: Callable[[], Any]) -> list[Any]:
    """Every task's result, the tasks run on this thread and the helper (``run_pieces``;
    numpy releases the GIL in its array loops). Each task must only write its own arrays."""
    results: list[Any] = [None] * len(tasks)

    def run(k: int) -> None:
        results[k] = tasks[k]()

    run_pieces(len(tasks), run)
    return results
