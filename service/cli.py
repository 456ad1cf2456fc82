"""The ``clbvh`` command: ``build``, ``devices`` and ``serve``.

Exit status: 0 on success, 2 for bad input (an unreadable mesh, a bad option or device
spec: the user can fix it), 1 for anything else (a device failure, an unreachable server).
Errors are one line on stderr, never a traceback for a user error.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

# One BLAS thread: the service's few matrix products are tiny, and OpenBLAS's spinning
# worker threads compete with the device's for the cores (set before numpy loads BLAS).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .engine.stats import plain_json

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2

#: Summary lines of ``clbvh build`` without ``--json`` (when the engine reports them).
_SUMMARY_KEYS = ("triangles", "dropped_triangles", "node_count", "leaf_count", "max_depth",
                 "sah_cost", "layout", "wide_node_count", "wide_sah_cost", "build_seconds",
                 "device", "devices_used")


class UserError(Exception):
    """A problem the user can fix (exit 2), with a one-line message."""


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``clbvh`` (``pyproject.toml`` [project.scripts])."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or EXIT_OK)
    except KeyboardInterrupt:
        print("clbvh: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # every error ends as one line, classified
        code, message = _classify(exc)
        print(f"clbvh: error: {message}", file=sys.stderr)
        return code


def _classify(exc: BaseException) -> tuple[int, str]:
    from .engine.errors import ClbvhError, DeviceError, MeshError, OptionError

    if isinstance(exc, UserError):
        return EXIT_BAD_INPUT, str(exc)
    if isinstance(exc, MeshError | OptionError):
        return EXIT_BAD_INPUT, f"{exc.message} [{exc.kind}]"
    if isinstance(exc, DeviceError | ClbvhError):
        return EXIT_FAILURE, f"{exc.message} [{exc.kind}]"
    try:
        from clbvh.client.errors import (
            ClbvhClientError,
            MeshInputError,
            MeshRejected,
            OptionRejected,
            PayloadTooLarge,
            ServiceError,
            Unauthorized,
        )
    except ImportError:  # pragma: no cover - client not installed
        pass
    else:
        if isinstance(exc, MeshInputError | MeshRejected | OptionRejected | PayloadTooLarge |
                      Unauthorized):
            return EXIT_BAD_INPUT, str(exc)
        if isinstance(exc, ServiceError | ClbvhClientError):
            return EXIT_FAILURE, str(exc)
    if isinstance(exc, OSError):
        return EXIT_FAILURE, f"{exc.strerror or exc}" + (
            f": {exc.filename}" if getattr(exc, "filename", None) else "")
    # A bug, not a user error: still one line, but say what it was.
    return EXIT_FAILURE, f"unexpected {type(exc).__name__}: {exc}"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="clbvh", description="SAH BVH builds over triangle meshes with OpenCL (PoCL).")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    build = commands.add_parser("build", help="build the BVH of a mesh file",
                                description="Build the BVH of MESH (PLY, OBJ, STL, OFF, "
                                "GLB/glTF, .npy (T,3,3) or .raw float32 triangles).")
    build.add_argument("mesh", metavar="MESH", help="the mesh file")
    build.add_argument("-o", "--output", metavar="OUT.npz",
                       help="write the node arrays and the statistics to an .npz (the seven "
                       "arrays of a bvh2 tree; a wide tree's six, children (N, W))")
    build.add_argument("--format", help="the mesh format (default: from the suffix/content)")
    build.add_argument("--bins", type=int, help="centroid bins per axis (2..256)")
    build.add_argument("--method", choices=("binned", "sweep"), help="split search")
    build.add_argument("--c-trav", type=float, dest="c_trav", help="SAH traversal cost")
    build.add_argument("--c-isect", type=float, dest="c_isect", help="SAH intersection cost")
    build.add_argument("--max-leaf-size", type=int, dest="max_leaf_size",
                       help="largest leaf (1..255)")
    build.add_argument("--drop-invalid", action="store_true", default=None,
                       help="drop triangles with non-finite/out-of-range coordinates")
    build.add_argument("--quality", choices=("fast", "balanced", "high", "max"),
                       help="preset of bins/method (max: the exact sweep, then the "
                       "optimiser; explicit options override it)")
    build.add_argument("--max-cost-overhead", type=float, dest="max_cost_overhead",
                       help="accepted SAH cost above the exact sweep (0.02 = 2%%): the "
                       "fastest preset within it")
    build.add_argument("--fixed-bins", action="store_false", default=None,
                       dest="adaptive_bins",
                       help="the same bin count for every node (default: adaptive)")
    build.add_argument("--subtree-threshold", type=int, dest="subtree_threshold",
                       help="finish nodes this small in one launch (0: level by level)")
    build.add_argument("--optimize", help="treelet restructuring after the greedy build: "
                       "0 (off), passes (1..16) or auto")
    build.add_argument("--layout", choices=("bvh2", "bvh4", "bvh8"),
                       help="bvh2 (binary, default) or the tree collapsed by SAH into a 4- or "
                       "8-wide tree")
    build.add_argument("--devices", help="device pool for a local build: all, N or i,j; "
                       "a mesh of at least 262,144 triangles is shared by every device of "
                       "the pool, a smaller one builds on the first")
    build.add_argument("--server", metavar="URL",
                       help="build on a clbvh service instead of locally")
    build.add_argument("--api-key", help="API key for --server (default: $CLBVH_API_KEY)")
    build.add_argument("--json", action="store_true",
                       help="print the statistics as one JSON object on stdout")
    build.set_defaults(run=_cmd_build)

    devices = commands.add_parser("devices", help="list the OpenCL devices")
    devices.add_argument("--devices", help="device spec: all, N or i,j")
    devices.add_argument("--json", action="store_true", help="print a JSON list")
    devices.set_defaults(run=_cmd_devices)

    serve = commands.add_parser("serve", help="run the HTTP service (uvicorn)",
                                description="Run the HTTP service. Flags override the "
                                "CLBVH_* environment (see service/settings.py).")
    serve.add_argument("--host", help="interface to bind (default $CLBVH_HOST or 127.0.0.1)")
    serve.add_argument("--port", type=int, help="TCP port (default $CLBVH_PORT or 8000)")
    serve.add_argument("--devices", help="device spec: all, N or i,j (default $CLBVH_DEVICES)")
    serve.add_argument("--log-level", dest="log_level", help="debug, info, warning, …")
    serve.add_argument("--redis-url", dest="redis_url", metavar="URL",
                       help="keep the response cache and the tree store in this Redis "
                       "(redis://host:6379/0), shared by replicas and workers "
                       "(default $CLBVH_REDIS_URL; none: in this process)")
    serve.add_argument("--workers", type=int,
                       help="uvicorn worker processes (default $CLBVH_WORKERS or 1); more "
                       "than one needs --redis-url")
    serve.set_defaults(run=_cmd_serve)
    return parser


# ------------------------------------------------------------------------------ build


def _options(args: argparse.Namespace) -> dict[str, Any]:
    names = ("bins", "method", "c_trav", "c_isect", "max_leaf_size", "drop_invalid",
             "adaptive_bins", "subtree_threshold", "quality", "max_cost_overhead", "optimize",
             "layout")
    from .engine.options import parse_optimize

    options = {name: getattr(args, name) for name in names if getattr(args, name) is not None}
    if "optimize" in options:
        options["optimize"] = parse_optimize(options["optimize"])
    return options


def _cmd_build(args: argparse.Namespace) -> int:
    path = Path(args.mesh)
    if not path.is_file():
        raise UserError(f"no such mesh file: {args.mesh}")
    options = _options(args)
    with _Progress(f"building {path.name}") as progress:
        if args.server:
            arrays, stats = _build_remote(args, path, options, progress)
        else:
            arrays, stats = _build_local(args, path, options, progress)
    if args.output:
        out = Path(args.output)
        np.savez(out, **arrays, stats=np.array(json.dumps(plain_json(stats))))
    if args.json:
        print(json.dumps(plain_json(stats), sort_keys=True))
    else:
        _print_summary(path, stats, args.output)
    return EXIT_OK


def _build_local(args: argparse.Namespace, path: Path, options: dict[str, Any],
                 progress: _Progress) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    from .engine.api import build
    from .engine.options import resolve_options
    from .input.meshio import load_triangles

    build_options = resolve_options(**options)  # bad options fail before the mesh is read
    _preflight()
    progress.update(f"reading {path.name}")
    triangles = load_triangles(path, args.format, drop_invalid=build_options.drop_invalid)
    devices = None
    if args.devices is not None:
        from .engine.device import select_devices

        devices = select_devices(args.devices)
    progress.update(f"building {triangles.count:,} triangles")
    result = build(triangles, build_options, devices=devices)
    arrays = result.wide.arrays() if result.wide is not None else result.arrays()
    return arrays, dict(result.stats)


def _build_remote(args: argparse.Namespace, path: Path, options: dict[str, Any],
                  progress: _Progress) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    import os

    from clbvh.client import Client

    if args.format:
        raise UserError("--format is not used with --server: the file suffix names it")
    progress.update(f"sending {path.name} to {args.server}")
    key = args.api_key or os.environ.get("CLBVH_API_KEY") or None
    with Client(args.server, api_key=key) as client:
        bvh = client.build(path, **options)
    return {name: np.asarray(array) for name, array in bvh.arrays().items()}, dict(bvh.stats)


def _print_summary(path: Path, stats: dict[str, Any], output: str | None) -> None:
    lines = [f"{path.name}:"]
    for key in _SUMMARY_KEYS:
        if key in stats:
            value = stats[key]
            text = f"{value:.6g}" if isinstance(value, float) else str(value)
            lines.append(f"  {key.replace('_', ' ')}: {text}")
    if output:
        lines.append(f"  written to {output}")
    print("\n".join(lines))




class _Progress:
    """A ``rich`` spinner on stderr, only when stderr is a terminal (never in pipes/CI)."""

    def __init__(self, text: str) -> None:
        self._text = text
        self._status: Any = None

    def __enter__(self) -> _Progress:
        if sys.stderr.isatty():
            try:
                from rich.console import Console

                self._status = Console(stderr=True).status(self._text)
                self._status.start()
            except Exception:  # no rich, odd terminal: no spinner, same output
                self._status = None
        return self

    def update(self, text: str) -> None:
        if self._status is not None:
            self._status.update(text)

    def __exit__(self, *exc_info: object) -> None:
        if self._status is not None:
            self._status.stop()


def _preflight() -> None:
    """Fail with the packages to install, before PoCL's first kernel link aborts."""
    from .engine.preflight import check_toolchain

    check_toolchain()


# ------------------------------------------------------------------------------ devices


def _cmd_devices(args: argparse.Namespace) -> int:
    from .engine.device import select_devices

    _preflight()
    devices = [d.describe() for d in select_devices(args.devices)]
    rows = [{k: d[k] for k in ("index", "name", "compute_units", "sub_device")}
            for d in devices]
    if args.json:
        print(json.dumps(rows))
    else:
        for row in rows:
            kind = "sub-device" if row["sub_device"] else "device"
            print(f"{row['index']}: {row['name']} ({row['compute_units']} compute units, "
                  f"{kind})")
    return EXIT_OK


# ------------------------------------------------------------------------------ serve


def _cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn
    from pydantic import ValidationError

    from .engine.device import select_devices
    from .http.app import create_app
    from .http.connections import guarded_protocol
    from .http.settings import Settings

    names = ("host", "port", "devices", "log_level", "redis_url", "workers")
    overrides = {k: getattr(args, k) for k in names if getattr(args, k) is not None}
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or "settings"
        raise UserError(f"bad setting {where}: {first.get('msg')}") from None
    if settings.workers > 1 and not settings.redis_url:
        raise UserError(f"--workers {settings.workers} needs --redis-url (or "
                        "CLBVH_REDIS_URL): each worker process would have a cache and a "
                        "tree store of its own, so a refit would miss the tree of a build "
                        "another worker answered")
    # Open the devices before binding the port: a bad spec or a machine without OpenCL
    # is a one-line error and a non-zero exit, not a server that never becomes ready.
    _preflight()
    devices = select_devices(settings.devices)
    run = {"host": settings.host, "port": settings.port, "log_level": settings.log_level,
           "access_log": False, "lifespan": "on",
           "timeout_keep_alive": settings.keep_alive_seconds}
    if settings.workers == 1:
        app = create_app(settings, devices=devices)
        # The connection guards (header timeout, header size, connection limit) live in the
        # protocol: the app only sees a request once its headers are complete.
        protocol = guarded_protocol(settings, app.state.service.metrics)
        uvicorn.run(app, http=protocol, **run)
        return EXIT_OK
    # Each worker process builds its own app (and opens its own devices), and imports its
    # guarded protocol by name, both from the environment.
    del devices
    for name, value in overrides.items():
        os.environ[f"CLBVH_{name.upper()}"] = str(value)
    uvicorn.run("clbvh.service.http.app:create_app", factory=True, workers=settings.workers,
                http="clbvh.service.http.worker_protocol:GuardedProtocol", **run)
    return EXIT_OK


if __name__ == "__main__":  # ``python -m clbvh.service.cli``
    sys.exit(main())
