"""Prometheus metrics of the service, on a dedicated registry.

A registry per :class:`Metrics` instance (not the process-global default) lets tests
create several apps in one process without "duplicated timeseries" errors, and keeps
``/metrics`` free of whatever else the process registers.
"""

from __future__ import annotations

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)

#: Build durations from a tiny mesh (ms) to a very large one (minutes).
BUILD_SECONDS_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120,
                         300)
#: Mesh sizes by decade, 10 to 100 M triangles.
TRIANGLE_BUCKETS = tuple(10.0**k for k in range(1, 9))


class Metrics:
    """Every metric the service exports."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.builds = Counter("clbvh_builds", "Builds requested, by outcome "
                              "(ok, or the error kind).", ["outcome"], registry=r)
        self.build_seconds = Histogram("clbvh_build_seconds", "Wall time of successful "
                                       "device builds.", buckets=BUILD_SECONDS_BUCKETS,
                                       registry=r)
        self.triangles = Histogram("clbvh_build_triangles", "Triangles per successful "
                                   "build.", buckets=TRIANGLE_BUCKETS, registry=r)
        self.errors = Counter("clbvh_errors", "Requests answered with an error, by kind.",
                              ["kind"], registry=r)
        self.queue_depth = Gauge("clbvh_queue_depth", "Jobs (builds, refits) admitted and "
                                 "not yet started.", registry=r)
        self.in_flight = Gauge("clbvh_device_in_flight", "Jobs (builds, refits) running on "
                               "each device.", ["device"], registry=r)
        self.device_failures = Counter("clbvh_device_failures", "Device errors; a failing "
                                       "device is taken out of rotation.", ["device"],
                                       registry=r)
        self.retries = Counter("clbvh_build_retries", "Work redone on another device after a "
                               "device failure: a whole build (kind=build) or a failed "
                               "device's share of a shared build (kind=shared).", ["kind"],
                               registry=r)
        self.shared_builds = Counter("clbvh_shared_builds", "Builds of large meshes through "
                                     "the device pool, which holds every healthy device "
                                     "(shared by them or built on the one with the most "
                                     "compute: stats pool_policy).", registry=r)
        self.device_healthy = Gauge("clbvh_device_healthy", "1 while the device is in "
                                    "rotation.", ["device"], registry=r)
        self.body_bytes_in_flight = Gauge("clbvh_body_bytes_in_flight", "Bytes of request "
                                          "bodies admitted and not yet answered (declared "
                                          "or received), of CLBVH_BODY_BUDGET_BYTES.",
                                          registry=r)
        self.requests = Counter("clbvh_http_requests", "HTTP requests by route and status.",
                                ["method", "route", "status"], registry=r)

    def render(self) -> bytes:
        """The Prometheus text exposition of this registry."""
        return generate_latest(self.registry)
