"""Service settings: every knob of ``clbvh serve``, from ``CLBVH_*`` environment variables.

``clbvh serve --host/--port/--devices`` override the environment (see ``service/cli.py``);
``create_app(Settings(...))`` takes them directly in tests.
"""

from __future__ import annotations

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MiB = 1 << 20


class Settings(BaseSettings):
    """Configuration of the HTTP service (environment prefix ``CLBVH_``)."""

    model_config = SettingsConfigDict(env_prefix="CLBVH_", extra="ignore")

    #: Interface to bind. Loopback by default so that a developer's ``clbvh serve`` is not
    #: reachable from the network by accident; the container passes ``--host 0.0.0.0``.
    host: str = "127.0.0.1"
    #: TCP port (the Dockerfile's ``EXPOSE`` and ``CMD`` use the same default).
    port: int = Field(8000, ge=0, le=65535)
    #: Which OpenCL devices to build on: ``all``, a count ``N`` (one device split into N
    #: sub-devices when there is only one) or a list ``0,2``; parsed by
    #: ``service.device.select_devices``.
    devices: str = "all"
    #: Largest request body accepted, in bytes. Enforced while the body streams in (and
    #: from ``Content-Length`` up front), so an oversized upload is refused with 413 before
    #: it is held in memory. 512 MiB holds ~15 M raw triangles or a large binary PLY.
    max_body_bytes: int = Field(512 * MiB, ge=1)
    #: Largest mesh accepted, in triangles (413 beyond it). Checked from declared header
    #: sizes before parsing where the format declares them. A build needs roughly
    #: 200 bytes of device memory per triangle, so 20 M keeps one build within ~4 GiB.
    max_triangles: int = Field(20_000_000, ge=1)
    #: Builds admitted but not yet started, per device. A full queue answers 503 with
    #: ``Retry-After`` instead of letting latency grow without bound.
    queue_size: int = Field(8, ge=1)
    #: Comma-separated API keys. Empty: no authentication. Set: every ``/v1`` request needs
    #: ``Authorization: Bearer <key>``; ``/health``, ``/ready`` and ``/metrics`` stay open so
    #: orchestrators and scrapers need no secret.
    api_keys: str = ""
    #: Seconds a client is told to wait (``Retry-After``) when the queue is full or no
    #: device is available.
    retry_after_seconds: int = Field(2, ge=0)
    #: Log level of the ``clbvh`` loggers and uvicorn (``debug``, ``info``, ``warning``…).
    log_level: str = "info"
    #: Bytes of build answers kept by the response cache (``service/cache.py``): a repeated
    #: request is answered without building. 0 disables it.
    cache_bytes: int = Field(1 << 30, ge=0)
    #: Bytes of trees kept for refits (``service/store.py``; ~20 bytes per triangle), least
    #: recently used evicted first. 0: no tree ids, no refits.
    tree_store_bytes: int = Field(1 << 30, ge=0)
    #: A stored tree not built, served or refit for this long expires (refit: 404).
    tree_ttl_seconds: float = Field(3600.0, gt=0)

    # Hostile clients (service/http/uploads.py, service/http/connections.py; the table of
    # limits and what a client sees at each is in docker/README.md).
    #: Bytes of request bodies in flight (declared or received, not yet parsed) the server
    #: admits at once; an upload beyond it is refused with 503 and ``Retry-After`` before
    #: its body is read. Memory for a body is mapped as its bytes arrive, never the whole
    #: declared length up front.
    body_budget_bytes: int = Field(1 << 30, ge=1)
    #: A connection whose request line and headers are not complete this many seconds
    #: after the connection (or the request's first byte) gets 408 and is closed.
    header_timeout_seconds: float = Field(10.0, gt=0)
    #: Largest request line + headers, in bytes (431 and closed beyond it).
    max_header_bytes: int = Field(64 << 10, ge=1024)
    #: A request body that sends nothing for this long gets 408 (connection closed).
    body_idle_timeout_seconds: float = Field(30.0, gt=0)
    #: A request body must average at least this many bytes a second once
    #: ``body_idle_timeout_seconds`` have passed (408 otherwise): a client sending one byte
    #: a second cannot hold a connection for as long as it likes. 0: no minimum.
    body_min_bytes_per_second: float = Field(16 << 10, ge=0)
    #: Open connections per server process; one more is answered 503 (``Retry-After``)
    #: and closed as soon as it is accepted.
    max_connections: int = Field(256, ge=1)
    #: An idle keep-alive connection is closed after this many seconds (uvicorn's).
    keep_alive_seconds: float = Field(5.0, gt=0)

    # -- shared state and processes (docker/README.md: "Shared state in Redis") --------
    #: ``redis://host:6379/0``: the response cache and the tree store live in this Redis,
    #: shared by every replica and worker (``service/http/redis_cache.py``,
    #: ``redis_store.py``). Empty: both stay in this process's memory.
    redis_url: str = ""
    #: Socket and connect timeout of every Redis call: a slow or dead Redis costs a build
    #: at most this (it goes on without the cache).
    redis_timeout_seconds: float = Field(0.5, gt=0, le=30)
    #: After a Redis failure, calls fail at once for this long, then one tries again.
    redis_retry_seconds: float = Field(1.0, ge=0, le=300)
    #: uvicorn worker processes (``clbvh serve --workers``); more than 1 needs
    #: ``redis_url``, since each worker's own cache and trees would not be shared.
    workers: int = Field(1, ge=1, le=64)

    @field_validator("log_level")
    @classmethod
    def _known_level(cls, value: str) -> str:
        level = value.strip().lower()
        if level not in ("critical", "error", "warning", "info", "debug", "trace"):
            raise ValueError(f"unknown log level {value!r}")
        return level

    @property
    def keys(self) -> list[str]:
        """The configured API keys (blank entries ignored)."""
        return [key.strip() for key in self.api_keys.split(",") if key.strip()]
