"""Where answers and trees are kept: in this process, or in the shared Redis.

``CLBVH_REDIS_URL`` unset: the embedded :class:`~.cache.ResponseCache` and
:class:`~.store.TreeStore`. Set: their Redis twins over one :class:`~.redis_link.RedisLink`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from starlette.concurrency import run_in_threadpool

from .cache import ResponseCache, ReuseCollector
from .settings import Settings
from .store import TreeStore

T = TypeVar("T")


def is_remote(store: Any) -> bool:
    """Whether ``store``'s calls go over the network (Redis) rather than to memory."""
    return getattr(store, "link", None) is not None


async def offload(method: Callable[..., T], *args: Any) -> T:
    """``method(*args)`` of a cache or store: in a worker thread when it talks to Redis (a
    slow Redis must not stall the event loop, i.e. every other request), else inline."""
    if is_remote(getattr(method, "__self__", None)):
        return await run_in_threadpool(method, *args)
    return method(*args)


@dataclass
class Reuse:
    cache: Any  # ResponseCache | RedisResponseCache
    trees: Any  # TreeStore | RedisTreeStore
    #: The Redis link (None: in-process state).
    redis: Any = None

    def status(self) -> dict[str, object]:
        """For ``/ready``: where the state lives, and whether that store answers."""
        return self.redis.status() if self.redis is not None else {"store": "memory"}

    def register(self, registry: Any) -> None:
        registry.register(ReuseCollector(self.cache, self.trees))
        if self.redis is not None:
            from .redis_link import RedisCollector

            registry.register(RedisCollector(self.redis))
            registry.register(_BypassCollector(self.cache))

    def close(self) -> None:
        if self.redis is not None:
            self.redis.close()


class _BypassCollector:
    def __init__(self, cache: Any) -> None:
        self.cache = cache

    def collect(self) -> Any:
        from prometheus_client.core import CounterMetricFamily

        yield CounterMetricFamily("clbvh_cache_bypassed", "Cache lookups and writes skipped "
                                  "because Redis failed (the build went on without).",
                                  value=self.cache.bypassed)


def reuse_for(settings: Settings) -> Reuse:
    if not settings.redis_url:
        return Reuse(ResponseCache(settings.cache_bytes),
                     TreeStore(settings.tree_store_bytes, settings.tree_ttl_seconds))
    from .redis_cache import RedisResponseCache
    from .redis_link import RedisLink
    from .redis_store import RedisTreeStore

    link = RedisLink(settings.redis_url, settings.redis_timeout_seconds,
                     settings.redis_retry_seconds)
    return Reuse(RedisResponseCache(link, settings.cache_bytes),
                 RedisTreeStore(link, settings.tree_store_bytes, settings.tree_ttl_seconds),
                 link)
