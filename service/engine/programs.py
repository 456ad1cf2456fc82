"""The engine's OpenCL programs: compiled once, cached on disk, launched with arguments by name.

In the manner of pyopencl's algorithm modules: a program's source is templated by build
options (``-D``), built once per context (``Device.program`` keeps it) and its kernels are
called with ``queue``, a global size and ``wait_for``. The arguments are named after the
kernel's own parameters (read from the program, built with ``-cl-kernel-arg-info``), and
scalars are converted to the parameter's type, so a call site reads as what it passes.

Compiled binaries outlive the process: pyopencl's binary cache (which pyopencl skips for
PoCL on its own, trusting PoCL's source cache, which still runs the compiler's front end)
and PoCL's kernel cache, both under :func:`cache_dir`. A new process loads every build
kernel as one binary instead of compiling eight programs.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Sequence
from importlib import resources

import numpy as np

try:  # pragma: no cover - import guard (the CLI reports a missing pyopencl itself)
    import pyopencl as cl
except ImportError:  # pragma: no cover
    cl = None  # type: ignore[assignment]

log = logging.getLogger("clbvh.programs")

_KERNEL_PACKAGE = "clbvh.kernels"

#: The binned and sweep builds' kernel files, compiled together as one program.
BUILD_SOURCES = ("bounds.cl", "plan.cl", "binning.cl", "split.cl", "partition.cl",
                 "subtree.cl", "stats.cl", "sweep.cl", "sweep_subtree.cl", "download.cl")

#: Work-group size of every launch. PoCL compiles a kernel once per local size, so a fixed
#: size compiles each kernel once instead of once per level shape.
LOCAL_SIZE = 1

#: Scalar parameter types and their numpy types (pointers pass buffers through).
_SCALARS = {"int": np.int32, "uint": np.uint32, "float": np.float32, "double": np.float64,
            "long": np.int64, "ulong": np.uint64, "char": np.int8, "uchar": np.uint8,
            "short": np.int16, "ushort": np.uint16}


def kernel_dir() -> str:
    return str(resources.files(_KERNEL_PACKAGE))


def cache_dir() -> str | None:
    """Where compiled programs are kept: ``CLBVH_CACHE_DIR``, by default the user's cache
    directory (``~/.cache/clbvh`` on Linux); empty turns the disk caches off."""
    configured = os.environ.get("CLBVH_CACHE_DIR")
    if configured is not None:
        return configured or None
    import platformdirs  # pyopencl's own dependency

    return platformdirs.user_cache_dir("clbvh")


def configure_pocl_cache() -> None:
    """Point PoCL's kernel cache into :func:`cache_dir` (unless ``POCL_CACHE_DIR`` is set);
    PoCL reads it when the platform loads, so call this before ``cl.get_platforms``."""
    directory = cache_dir()
    if directory is None:
        os.environ.setdefault("POCL_KERNEL_CACHE", "0")
    else:
        os.environ.setdefault("POCL_CACHE_DIR", os.path.join(directory, "pocl"))


#: Programs this process compiled and loaded from the binary cache (for tests and logs).
compiled_programs = {"compiled": 0, "loaded": 0}


def compile_program(context: object, source: str, options: str) -> cl.Program:
    """``source`` built for ``context`` with ``options``, through the binary cache.

    A build error raises ``cl.RuntimeError`` with the compiler's log; a cache that cannot
    be read or written falls back to a plain build (logged)."""
    options = f"{options} -I {kernel_dir()} -cl-kernel-arg-info"
    directory = cache_dir()
    if directory is not None:
        from pyopencl.cache import create_built_program_from_source_cached

        try:
            program, loaded = create_built_program_from_source_cached(
                context, source, options.encode(), context.devices,
                cache_dir=os.path.join(directory, "pyopencl"), include_path=[kernel_dir()])
            compiled_programs["loaded" if loaded else "compiled"] += 1
            return cl.Program(program)
        except cl.RuntimeError as exc:
            if exc.code == cl.status_code.BUILD_PROGRAM_FAILURE:
                raise
            log.warning("program cache in %s not usable, building without it: %s",
                        directory, exc)
        except (OSError, KeyError, ValueError) as exc:
            log.warning("program cache in %s not usable, building without it: %s",
                        directory, exc)
    compiled_programs["compiled"] += 1
    return cl.Program(context, source).build(options=options)


def program_source(files: str | Sequence[str]) -> str:
    """The source of a program made of ``kernels/<files>`` (included, so that the binary
    cache follows every file and header it reads)."""
    names = (files,) if isinstance(files, str) else tuple(files)
    return "".join(f'#include "{name}"\n' for name in names)


class Kernel:
    """One kernel of a program, called with its parameters by name.

    ``kernel(queue, n, wait_for=None, **arguments)`` runs it over ``n`` work-items (one
    work-item: a serial launch) and returns the event. Kernel objects are made per thread:
    a launch sets the arguments, then enqueues, so two threads sharing one would swap each
    other's buffers."""

    def __init__(self, program: cl.Program, name: str) -> None:
        self.program, self.name = program, name
        probe = cl.Kernel(program, name)
        info = cl.kernel_arg_info
        self.parameters = tuple(probe.get_arg_info(i, info.NAME) for i in range(probe.num_args))
        types = [probe.get_arg_info(i, info.TYPE_NAME) for i in range(probe.num_args)]
        self._convert = tuple(_SCALARS.get(t) for t in types)
        self._local = threading.local()
        self._local.kernel = self._typed(probe)

    def _object(self) -> cl.Kernel:
        kernel = getattr(self._local, "kernel", None)
        if kernel is None:
            kernel = self._local.kernel = self._typed(cl.Kernel(self.program, self.name))
        return kernel

    def _typed(self, kernel: cl.Kernel) -> cl.Kernel:
        # With the scalar types known, pyopencl sets the arguments through a generated
        # setter: ~7 instead of ~200 us for 22 arguments.
        kernel.set_scalar_arg_dtypes(list(self._convert))
        return kernel

    def arguments(self, given: dict[str, object]) -> list[object]:
        """``given`` in parameter order; a missing or unknown name is a ``TypeError``
        naming it (scalars are converted to their parameter's type when set)."""
        try:
            if len(given) == len(self.parameters):
                return [given[p] for p in self.parameters]
        except KeyError:
            pass
        unknown = sorted(set(given) - set(self.parameters))
        missing = [p for p in self.parameters if p not in given]
        raise TypeError(f"{self.name}({', '.join(self.parameters)}): "
                        f"missing {missing}, unknown {unknown}")

    def __call__(self, queue: cl.CommandQueue, n: int, wait_for: Sequence[cl.Event] | None
                 = None, **arguments: object) -> cl.Event:
        kernel = self._object()
        kernel.set_args(*self.arguments(arguments))
        if n == 1:
            return cl.enqueue_nd_range_kernel(queue, kernel, (1,), (1,), wait_for=wait_for)
        rounded = (n + LOCAL_SIZE - 1) // LOCAL_SIZE * LOCAL_SIZE
        return cl.enqueue_nd_range_kernel(queue, kernel, (rounded,), (LOCAL_SIZE,),
                                          wait_for=wait_for)


class Kernels:
    """Every kernel of one program, as attributes (``kernels.plan_level(queue, 1, ...)``)."""

    def __init__(self, program: cl.Program) -> None:
        names = [n for n in str(program.kernel_names).split(";") if n]
        self._kernels = {name: Kernel(program, name) for name in names}

    def __getattr__(self, name: str) -> Kernel:
        try:
            return self.__dict__["_kernels"][name]
        except KeyError as exc:
            raise AttributeError(name) from exc

    def __contains__(self, name: str) -> bool:
        return name in self._kernels


def rounded_count(n: int) -> int:
    """``n`` work-items rounded up to whole work-groups (the size of per-item buffers)."""
    return (n + LOCAL_SIZE - 1) // LOCAL_SIZE * LOCAL_SIZE


_kernels_lock = threading.Lock()


def kernels_of(device: object, files: str | Sequence[str], options: str) -> Kernels:
    """The kernels of ``kernels/<files>`` built with ``options`` on ``device`` (a
    ``device.Device``), made once per (device, files, options)."""
    key = (files if isinstance(files, str) else tuple(files), options)
    cache = device.kernels  # type: ignore[attr-defined]
    with _kernels_lock:
        kernels = cache.get(key)
    if kernels is None:
        built = Kernels(device.program(key[0], options))  # type: ignore[attr-defined]
        with _kernels_lock:
            kernels = cache.setdefault(key, built)
    return kernels
