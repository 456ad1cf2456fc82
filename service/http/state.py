"""What the routes share (``ServiceState``: settings, metrics, devices, scheduler, cache,
tree store) and the warm-up that compiles each device's programs before ``/ready``."""

from __future__ import annotations

import logging
from typing import Annotated

import numpy as np
from fastapi import Depends, Request

from ..engine.device import Device
from ..engine.errors import ClbvhError, DeviceError
from ..engine.options import BuildOptions
from .metrics import Metrics
from .reuse import reuse_for
from .scheduler import Scheduler
from .settings import Settings

log = logging.getLogger("clbvh.service")


class ServiceState:
    """What the routes share: settings, metrics, devices and the scheduler."""

    def __init__(self, settings: Settings, devices: list[Device] | None) -> None:
        self.settings = settings
        self.metrics = Metrics()
        self.devices: list[Device] = list(devices or [])
        self.scheduler: Scheduler | None = None
        #: Why the service cannot build (device discovery failed), if it cannot.
        self.startup_error: ClbvhError | None = None
        #: Answers by content (cache.py) and trees by id for refits (store.py), in this
        #: process or in the shared Redis (reuse.py).
        self.reuse = reuse_for(settings)
        self.cache, self.trees = self.reuse.cache, self.reuse.trees
        self.reuse.register(self.metrics.registry)

    def start(self) -> None:
        """Open the devices and start the scheduler (its workers warm up in the background:
        ``/ready`` turns 200 once every device has compiled its programs)."""
        try:
            if not self.devices:
                from ..engine.device import select_devices

                self.devices = select_devices(self.settings.devices)
            self.scheduler = Scheduler(self.devices, self.settings.queue_size,
                                       retry_after=self.settings.retry_after_seconds,
                                       metrics=self.metrics)
            self.scheduler.start(warmup=warm_up)
        except ClbvhError as exc:
            log.error("no devices: %s", exc.message)
            self.startup_error = exc if isinstance(exc, DeviceError) else DeviceError(
                exc.message, **exc.details)

    def stop(self) -> None:
        if self.scheduler is not None:
            self.scheduler.close()
        self.reuse.close()

    def running_scheduler(self) -> Scheduler:
        """The scheduler, or the reason there is none (a ``DeviceError``, 503)."""
        if self.scheduler is None:
            raise self.startup_error or DeviceError("no device is available")
        return self.scheduler


def service_state(request: Request) -> ServiceState:
    """The app's ``ServiceState`` (a route dependency)."""
    state: ServiceState = request.app.state.service
    return state


#: A route parameter of this type receives the app's ``ServiceState``.
State = Annotated[ServiceState, Depends(service_state)]


def warm_up(device: Device) -> None:
    """Build a tiny mesh on ``device`` so its programs are compiled before ``/ready``.

    The default options must succeed (else the device is not ready); the sweep method is
    warmed up too, but its failure only logs: binned builds can still be served.
    """
    from ..engine.api import build  # lazily: the engine pulls in OpenCL and the kernels

    rng = np.random.default_rng(0)
    soup = (rng.random((300, 1, 3)) + 0.05 * rng.standard_normal((300, 3, 3)))
    soup = soup.astype(np.float32)
    build(soup, BuildOptions(), device)
    try:
        build(soup, BuildOptions(method="sweep"), device)
    except Exception as exc:
        log.warning("warm-up of method=sweep on device %s failed: %s", device.index, exc)
