"""clbvh.service.engine.threads: host work split over the caller and one helper thread."""

from __future__ import annotations

import threading
import time

from clbvh.service.engine import threads


def test_every_piece_runs_once_on_at_most_two_threads() -> None:
    done: list[int] = []
    names: set[str] = set()
    lock = threading.Lock()

    def work(k: int) -> None:
        time.sleep(0.001)  # let the helper take some
        with lock:
            done.append(k)
            names.add(threading.current_thread().name)

    for count in (0, 1, 7, 64):
        done.clear()
        threads.run_pieces(count, work)
        assert sorted(done) == list(range(count))
    assert threading.current_thread().name in names and len(names) <= 2


def test_a_busy_helper_does_not_hold_up_another_caller() -> None:
    """While the helper is busy with one caller's piece, a second caller does all of its
    own pieces and returns without waiting for the helper."""
    release = threading.Event()
    started = threading.Event()

    def slow(k: int) -> None:  # both threads block in their piece until released
        if threading.current_thread().name.startswith("clbvh-helper"):
            started.set()
        release.wait(10)

    first = threading.Thread(target=threads.run_pieces, args=(2, slow))
    first.start()
    assert started.wait(10)  # the helper sits in the first caller's piece
    done: list[int] = []
    begin = time.monotonic()
    threads.run_pieces(5, done.append)
    assert sorted(done) == list(range(5)) and time.monotonic() - begin < 5
    release.set()
    first.join(10)
    assert not first.is_alive()
