"""One connection to the shared Redis (``CLBVH_REDIS_URL``), and how the service lives
without it.

Every call to Redis goes through :meth:`RedisLink.call`, with short socket and connect
timeouts (``CLBVH_REDIS_TIMEOUT_SECONDS``). A failed call is counted by operation, logged
(once per outage, not per request) and marks the link *degraded*: for the next
``CLBVH_REDIS_RETRY_SECONDS`` calls fail at once instead of each waiting for a timeout,
then one call tries again. The cache and the tree store turn a failure into "not
cached" / 503 (``redis_cache.py``, ``redis_store.py``); ``/ready`` reports the state.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

from .scheduler import Busy

log = logging.getLogger("clbvh.redis")
T = TypeVar("T")
#: The prefix of every key the service writes (one Redis may serve other things too).
PREFIX = "clbvh:"


class StoreUnavailable(Busy):
    """Redis does not answer: retry later (HTTP 503 with ``Retry-After``, as when busy)."""

    kind = "store_unavailable"


class RedisLink:
    """A redis-py client with fail-fast timeouts, error counts and a degraded state."""

    def __init__(self, url: str, timeout_seconds: float = 0.5, retry_seconds: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        import redis

        self.url = url
        self.client = redis.Redis.from_url(url, socket_timeout=timeout_seconds,
                                           socket_connect_timeout=timeout_seconds,
                                           health_check_interval=0, retry_on_timeout=False)
        self.retry_seconds = float(retry_seconds)
        self._clock = clock
        self._lock = threading.Lock()
        self._down_until = 0.0
        self.last_error: str | None = None
        #: Failed calls by operation (``cache_get``, ``tree_put``, …), and skipped ones.
        self.errors: dict[str, int] = {}

    @property
    def degraded(self) -> bool:
        return self.last_error is not None

    def call(self, operation: str, function: Callable[[Any], T]) -> T:
        """``function(client)``; :class:`StoreUnavailable` if Redis fails or is known down."""
        import redis

        if self._clock() < self._down_until:
            self._count(operation)
            raise StoreUnavailable(f"the shared store is unavailable: {self.last_error}")
        try:
            value = function(self.client)
        except (redis.RedisError, OSError) as exc:
            self._failed(operation, exc)
            raise StoreUnavailable(f"the shared store is unavailable: {self.last_error}") \
                from exc
        if self.last_error is not None:
            with self._lock:
                log.warning("redis is back (%s): the cache and the tree store are shared "
                            "again", self.url)
                self.last_error = None
        return value

    def _failed(self, operation: str, exc: BaseException) -> None:
        with self._lock:
            first = self.last_error is None
            self.last_error = f"{type(exc).__name__}: {exc}"[:200]
            self._down_until = self._clock() + self.retry_seconds
        self._count(operation)
        if first:
            log.error("redis failed (%s, during %s): %s; building without the cache, "
                      "refits answer 503, retrying every %g s", self.url, operation,
                      self.last_error, self.retry_seconds)

    def _count(self, operation: str) -> None:
        with self._lock:
            self.errors[operation] = self.errors.get(operation, 0) + 1

    def status(self) -> dict[str, object]:
        """For ``/ready``: ``{"store": "redis"}``, or degraded with the reason."""
        if self.last_error is None:
            return {"store": "redis"}
        return {"store": "degraded", "store_error": self.last_error}

    def close(self) -> None:
        self.client.close()


class RedisCollector:
    """Prometheus counters of the link (read at scrape time)."""

    def __init__(self, link: RedisLink) -> None:
        self.link = link

    def collect(self) -> Iterator[Any]:
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

        yield GaugeMetricFamily("clbvh_redis_degraded", "1 while the shared store (Redis) "
                                "fails: builds skip the cache, refits answer 503.",
                                value=int(self.link.degraded))
        errors = CounterMetricFamily("clbvh_redis_errors", "Redis calls that failed or were "
                                     "skipped while it was down, by operation.",
                                     labels=["operation"])
        for operation, count in sorted(self.link.errors.items()):
            errors.add_metric([operation], count)
        yield errors
