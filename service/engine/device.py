"""OpenCL devices: discovery, the ``--devices`` selection, and per-device program caches.

A :class:`Device` owns one context and one in-order queue on one OpenCL device (or
sub-device). Programs are built once per device and cached by (source file, options),
the way pyopencl's own algorithm module caches its kernels per context.

PoCL note: all pthread devices of one process share one scheduler, so several
``POCL_DEVICES="pthread pthread"`` devices compete for the same cores. Sub-devices made with
``clCreateSubDevices`` report their share of the compute units, but PoCL runs their commands
on the same worker threads too (one per core: a 1-compute-unit sub-device's build keeps both
workers of this 2-core host busy, ``bench/results/multidevice.md``); a second device adds a
second command stream, not cores. Either way, CPU devices of one host share the host's
cores: :attr:`Device.host_cores` says so, and a sub-device keeps a :class:`Device` for its
parent (:attr:`Device.parent`, with all its compute units), which ``multidevice.pool_build``
hands a large build of a pool of sub-devices.
"""

from __future__ import annotations

import logging
import os
import threading
from dataclasses import dataclass, field
from importlib import resources

from .errors import DeviceError, OptionError
from .programs import compile_program, configure_pocl_cache, program_source

# pyopencl is imported lazily so that the CLI can print a clear error without it.
try:  # pragma: no cover - import guard
    import pyopencl as cl
except ImportError:  # pragma: no cover
    cl = None  # type: ignore[assignment]

_KERNEL_PACKAGE = "clbvh.kernels"

log = logging.getLogger("clbvh.device")

#: ``Device.index`` of a sub-device's parent: it is not one of the selected devices.
PARENT_INDEX = -1


def kernel_source(name: str) -> str:
    """The text of ``kernels/<name>`` (package data)."""
    return resources.files(_KERNEL_PACKAGE).joinpath(name).read_text(encoding="utf-8")


@dataclass
class Device:
    """One OpenCL device with its own context, queue and compiled programs."""

    cl_device: object
    index: int
    is_sub_device: bool = False
    context: object = field(init=False)
    queue: object = field(init=False)
    _programs: dict[tuple[object, str], object] = field(init=False, default_factory=dict)
    #: Named kernel sets of its programs (``programs.kernels_of``).
    kernels: dict[tuple[object, str], object] = field(init=False, default_factory=dict,
                                                      repr=False)
    _lock: threading.Lock = field(init=False, default_factory=threading.Lock)
    #: A sub-device's parent (the device it was split from, with all the compute units of
    #: its siblings), shared by the siblings; ``None`` for a device that was not split.
    parent: Device | None = field(init=False, default=None, repr=False)

    def __post_init__(self) -> None:
        self.context = cl.Context([self.cl_device])
        self.queue = cl.CommandQueue(self.context)

    @property
    def name(self) -> str:
        return str(self.cl_device.name)

    @property
    def compute_units(self) -> int:
        return int(self.cl_device.max_compute_units)

    @property
    def host_cores(self) -> bool:
        """Whether the device computes on the host's CPU cores (an OpenCL CPU device or a
        sub-device of one), which every other CPU device of the host shares."""
        return bool(int(self.cl_device.type) & int(cl.device_type.CPU))

    def describe(self) -> dict[str, object]:
        return {
            "index": self.index,
            "name": self.name,
            "compute_units": self.compute_units,
            "sub_device": self.is_sub_device,
        }

    def program(self, source_name: str | tuple[str, ...], options: str = "") -> object:
        """The program built from ``kernels/<source_name>`` (a file, or several compiled as
        one program) with ``options``, cached here and on disk (``programs.py``).

        A sub-device builds it for its parent too (once per program, the first sibling to
        need it), so the parent is as warm as its sub-devices when a pool of them hands it
        a large build; a parent that cannot build it is logged (a pool build that picks it
        then fails over and reports it), the sub-device keeps its program."""
        key = (source_name, options)
        with self._lock:
            program = self._programs.get(key)
            if program is None:
                try:
                    program = compile_program(self.context, program_source(source_name),
                                              options)
                except cl.Error as exc:  # build log is in the message
                    raise DeviceError(f"OpenCL program {source_name} failed to build: {exc}",
                                      device=self.name) from exc
                self._programs[key] = program
                warm_parent = self.parent is not None
            else:
                warm_parent = False
        if warm_parent:
            assert self.parent is not None
            try:
                self.parent.program(source_name, options)
            except DeviceError as exc:
                log.error("the parent of sub-device %s could not build %s: %s", self.index,
                          source_name, exc.message)
        return program


def _require_opencl() -> None:
    if cl is None:
        raise DeviceError("pyopencl is not installed: pip install 'clbvh[service]'")


def cpu_devices() -> list[object]:
    """Every OpenCL CPU device on the machine, platform by platform."""
    _require_opencl()
    found: list[object] = []
    configure_pocl_cache()
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:
        raise DeviceError(f"no OpenCL platform: {exc}") from exc
    for platform in platforms:
        try:
            found.extend(platform.get_devices(device_type=cl.device_type.CPU))
        except cl.Error:
            continue
    if not found:
        raise DeviceError("no OpenCL CPU device found (is pocl-binary-distribution installed?)")
    return found


def parse_spec(spec: str | int | None) -> tuple[str, object]:
    """Parse a ``--devices`` value: ``all``, a count ``N`` or a list ``0,2``."""
    if spec is None or spec == "" or spec == "all":
        return ("all", None)
    if isinstance(spec, int):
        spec = str(spec)
    text = str(spec).strip()
    if "," in text or text.startswith("["):
        try:
            indices = [int(part) for part in text.strip("[]").split(",") if part.strip()]
        except ValueError as exc:
            raise OptionError(f"device list must be integers: {spec!r}", option="devices") from exc
        if not indices or any(i < 0 for i in indices) or len(set(indices)) != len(indices):
            raise OptionError(f"bad device list {spec!r}", option="devices")
        return ("list", indices)
    try:
        count = int(text)
    except ValueError as exc:
        raise OptionError(f"devices must be 'all', a count or a list like '0,1': {spec!r}",
                          option="devices") from exc
    if count < 1:
        raise OptionError("device count must be at least 1", option="devices")
    return ("count", count)


def select_devices(spec: str | int | None = None) -> list[Device]:
    """The devices a ``--devices`` spec names (see README, "Devices").

    ``all``: every CPU device. ``N``: the first N devices, or, when there is only one,
    that device split into N sub-devices of equal compute units. ``i,j``: those indices.
    """
    kind, value = parse_spec(spec)
    physical = cpu_devices()
    if kind == "all":
        return [Device(d, i) for i, d in enumerate(physical)]
    if kind == "list":
        missing = [i for i in value if i >= len(physical)]
        if missing:
            raise OptionError(f"no device with index {missing[0]} (there are {len(physical)})",
                              option="devices")
        return [Device(physical[i], n) for n, i in enumerate(value)]
    count = int(value)
    if count <= len(physical):
        return [Device(d, i) for i, d in enumerate(physical[:count])]
    if len(physical) == 1:
        return _split(physical[0], count)
    raise OptionError(f"asked for {count} devices, the machine has {len(physical)}",
                      option="devices")


def _split(device: object, count: int) -> list[Device]:
    units = int(device.max_compute_units)
    if count > units:
        raise OptionError(f"cannot split {device.name} ({units} compute units) into {count}",
                          option="devices")
    per = units // count
    try:
        subs = device.create_sub_devices(
            [cl.device_partition_property.BY_COUNTS, *([per] * count),
             cl.device_partition_property.BY_COUNTS_LIST_END])
    except cl.Error as exc:
        raise DeviceError(f"could not split {device.name} into {count} sub-devices: {exc}") from exc
    parent = Device(device, PARENT_INDEX)
    devices = [Device(d, i, is_sub_device=True) for i, d in enumerate(subs)]
    for sub in devices:
        sub.parent = parent
    return devices


_default_lock = threading.Lock()
_default: Device | None = None


def default_device() -> Device:
    """The process-wide default device (the first CPU device, or ``CLBVH_DEVICE_INDEX``)."""
    global _default
    with _default_lock:
        if _default is None:
            index = int(os.environ.get("CLBVH_DEVICE_INDEX", "0"))
            _default = Device(cpu_devices()[index], index)
        return _default
