"""End-to-end service benchmark: latency of a build through ``clbvh serve`` against the same
build in-process, where the difference goes, and builds per second from concurrent clients.

A real ``clbvh serve`` subprocess runs on 127.0.0.1 (a free port, waited for on ``/ready``,
as in ``tests/test_service.py``) and is spoken to with the real ``clbvh.client.Client``. The
client's httpx transport is the ordinary ``httpx.HTTPTransport`` with a clock around it
(:class:`TimedTransport`), so each request is split into: client-side body preparation, the
round trip to the response headers, the body download and the client's decode; the service's
own ``X-Clbvh-Server-Seconds`` header (complete body → response) splits the round trip into
"upload + HTTP handling" and "server". The server time is split further by the server's
own phases (its ``Server-Timing`` header: read, parse, cache, build, device, encode, store,
answer), in-process measurements of the same steps (parse, host statistics, encode + tree
store; the estimates for code without the phases) and the build time the response's
statistics report.

Latency runs with the response cache disabled (``CLBVH_CACHE_BYTES=0``): every request is a
real build. Throughput runs with the cache disabled, then (labelled) with it enabled, where
the clients repeat identical requests and every answer after the first is a cache hit.

Run from the repository root (see ``bench/README.md``)::

    python bench/bench_service.py --code HEAD           # the committed results
    python bench/bench_service.py --quick               # development, output to $TMPDIR

Bounded: loopback only, a fixed number of requests per mesh, throughput windows of at most
``--duration`` seconds or ``--max-requests`` requests; the server is stopped whatever happens.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import math
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (
    REPO,
    code_snapshot,
    corpus_dir,
    git_state,
    machine_load,
    markdown_table,
    portable_path,
    resolve_meshes,
    write_json,
    write_report,
)

DEFAULT_MESHES = "suzanne,bunny,igea_loop1"
#: Meshes at least this large get ``--repeats-large`` samples instead of ``--repeats``.
LARGE_TRIANGLES = 500_000
STARTUP_TIMEOUT = 180.0  # PoCL compiles the kernels at warm-up; the machine is shared
OVERHEAD_TARGET = 0.25
THROUGHPUT_TARGET = 200.0
CACHE_ON_BYTES = 1 << 30


# --------------------------------------------------------------------------- CPU accounting


def _ticks_of(pid: int | None) -> float:
    """User + system CPU seconds of a process (all its threads), from /proc."""
    path = "/proc/self/stat" if pid is None else f"/proc/{pid}/stat"
    try:
        text = Path(path).read_text()
    except OSError:
        return math.nan
    fields = text[text.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _cpu_ns_of(pid: int) -> float:
    """CPU seconds of a process's live threads at nanosecond resolution (schedstat), where
    /proc/<pid>/stat counts 10 ms clock ticks; NaN if unavailable."""
    total = 0
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            with contextlib.suppress(OSError, ValueError, IndexError):
                total += int((task / "schedstat").read_text().split()[0])
    except OSError:
        return math.nan
    return total / 1e9


def _machine_ticks() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine since boot, from /proc/stat."""
    try:
        first = Path("/proc/stat").read_text().splitlines()[0].split()
    except OSError:
        return math.nan, math.nan
    values = [int(v) for v in first[1:9]]
    idle = values[3] + values[4]
    hz = os.sysconf("SC_CLK_TCK")
    return (sum(values) - idle) / hz, sum(values) / hz


@dataclass
class CpuWindow:
    """CPU used by this process (the clients), the server and everything else in a window."""

    server_pid: int | None
    start: dict[str, float] = field(default_factory=dict)
    result: dict[str, float] = field(default_factory=dict)

    def _now(self) -> dict[str, float]:
        busy, total = _machine_ticks()
        return {"wall": time.perf_counter(), "client": _ticks_of(None),
                "server": _ticks_of(self.server_pid) if self.server_pid else math.nan,
                "busy": busy, "total": total}

    def __enter__(self) -> CpuWindow:
        self.start = self._now()
        return self

    def __exit__(self, *exc: object) -> None:
        end = self._now()
        wall = end["wall"] - self.start["wall"]
        client = end["client"] - self.start["client"]
        server = end["server"] - self.start["server"]
        busy = end["busy"] - self.start["busy"]
        cpus = os.cpu_count() or 1
        self.result = {
            "wall_seconds": wall,
            "client_cores": client / wall, "server_cores": server / wall,
            "others_cores": max(0.0, busy / wall - client / wall - server / wall),
            "machine_busy_cores": busy / wall, "cpus": cpus,
            "client_share_of_busy": client / busy if busy > 0 else math.nan,
        }


# --------------------------------------------------------------------------- server


@dataclass
class Server:
    url: str
    process: subprocess.Popen
    log_path: Path
    label: str

    def log_tail(self, lines: int = 40) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


_RUNNING: list[subprocess.Popen] = []


def _stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=10)
    if process in _RUNNING:
        _RUNNING.remove(process)


def _stop_all() -> None:
    for process in list(_RUNNING):
        with contextlib.suppress(Exception):
            _stop(process)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextlib.contextmanager
def running_server(label: str, code_root: Path | None, log_dir: Path,
                   **env: str) -> Iterator[Server]:
    """``clbvh serve`` on 127.0.0.1 with ``CLBVH_<NAME>`` = value, ready on return; stopped
    on exit whatever happens."""
    port = _free_port()
    environment = {k: v for k, v in os.environ.items() if not k.startswith("CLBVH_")}
    environment.update({f"CLBVH_{k.upper()}": str(v) for k, v in env.items()})
    if code_root is not None:  # the snapshot first, before the editable install
        environment["PYTHONPATH"] = os.pathsep.join(
            [str(code_root), *filter(None, [environment.get("PYTHONPATH")])])
    log_path = log_dir / f"serve-{label}.log"
    with open(log_path, "wb") as log_file:
        process = subprocess.Popen(
            [sys.executable, "-m", "clbvh.service.cli", "serve", "--host", "127.0.0.1",
             "--port", str(port)],
            env=environment, stdout=log_file, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL, cwd=tempfile.gettempdir())
    _RUNNING.append(process)
    server = Server(f"http://127.0.0.1:{port}", process, log_path, label)
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT
        while True:
            if process.poll() is not None:
                raise RuntimeError(f"clbvh serve exited with {process.returncode}:\n"
                                   f"{server.log_tail()}")
            with contextlib.suppress(httpx.TransportError):
                if httpx.get(f"{server.url}/ready", timeout=2.0).status_code == 200:
                    break
            if time.monotonic() > deadline:
                raise RuntimeError(f"clbvh serve not ready within {STARTUP_TIMEOUT} s:\n"
                                   f"{server.log_tail()}")
            time.sleep(0.2)
        yield server
    finally:
        _stop(process)


# --------------------------------------------------------------------------- timed client


class _TimedStream(httpx.SyncByteStream):
    """The response body stream, noting when its last byte has been read."""

    def __init__(self, stream: Any, record: dict[str, Any]) -> None:
        self._stream = stream
        self._record = record

    def __iter__(self) -> Iterator[bytes]:
        received = 0
        for chunk in self._stream:
            received += len(chunk)
            yield chunk
        self._record["body_end"] = time.perf_counter()
        # Streamed answers (chunked, version 2) have no Content-Length: count the bytes.
        self._record["content_length"] = received

    def close(self) -> None:
        self._stream.close()


def _make_transport() -> Any:
    # The client's own default transport (imported here: after --code's path is set).
    from clbvh.client.transport import LargeReadTransport

    class TimedTransport(LargeReadTransport):
        """The client's default transport with a clock: when the request was handed over,
        when its response headers arrived, when its body ended, and the timing headers."""

        def __init__(self) -> None:
            super().__init__()
            self.last: dict[str, Any] = {}

        def handle_request(self, request: httpx.Request) -> httpx.Response:
            record: dict[str, Any] = {"sent": time.perf_counter()}
            response = super().handle_request(request)
            record["headers"] = time.perf_counter()
            server = response.headers.get("x-clbvh-server-seconds")
            record["server_seconds"] = float(server) if server else None
            record["cache"] = response.headers.get("x-clbvh-cache")
            record["server_timing"] = response.headers.get("server-timing")
            length = response.headers.get("content-length")
            record["content_length"] = int(length) if length and length.isdigit() else -1
            # No length up front: an answer sent while the server computes its statistics.
            record["streamed"] = length is None
            self.last = record
            return httpx.Response(status_code=response.status_code, headers=response.headers,
                                  stream=_TimedStream(response.stream, record),
                                  extensions=response.extensions, request=request)

    return TimedTransport()


@dataclass
class Sample:
    """One request through the client, split where the clocks allow."""

    total: float
    prep: float  # Client.build called → request handed to the transport (body read/encode)
    to_headers: float  # handed over → response headers (upload + server + response start)
    server: float | None  # X-Clbvh-Server-Seconds: complete body → response
    download: float  # headers → last body byte
    decode: float  # last body byte → BVH returned (wire decode, checksum)
    build_seconds: float  # the response's stats["build_seconds"]
    cache: str | None
    response_bytes: int
    stats: dict[str, Any]
    #: Sent chunked, while the server computed the host statistics (format version 2).
    streamed: bool = False
    #: CPU seconds the server process (all threads) used during the request, and the
    #: client process (this one); NaN when no server pid is given.
    server_cpu: float = math.nan
    client_cpu: float = math.nan
    #: The server's own phases (``Server-Timing`` spans other than the total), in seconds;
    #: empty for code whose ``Server-Timing`` has the total only.
    phases: dict[str, float] = field(default_factory=dict)


#: The phases a build's ``Server-Timing`` names (service/app.py ``Timing``), in order.
PHASES = ("read", "parse", "cache", "build", "device", "encode", "store", "answer")


def server_phases(header: str | None) -> dict[str, float]:
    """``Server-Timing`` spans as {name: seconds}, without the total (``clbvh``)."""
    phases: dict[str, float] = {}
    for part in (header or "").split(","):
        name, _, rest = part.strip().partition(";")
        for field_ in rest.split(";"):
            if field_.startswith("dur=") and name != "clbvh":
                with contextlib.suppress(ValueError):
                    phases[name] = phases.get(name, 0.0) + float(field_[4:]) / 1000.0
    return phases


def timed_build(client: Any, transport: Any, mesh: object,
                server_pid: int | None = None) -> Sample:
    server0 = _cpu_ns_of(server_pid) if server_pid else math.nan
    client0 = time.process_time()
    start = time.perf_counter()
    bvh = client.build(mesh)
    end = time.perf_counter()
    client_cpu = time.process_time() - client0
    server_cpu = _cpu_ns_of(server_pid) - server0 if server_pid else math.nan
    rec = transport.last
    body_end = rec.get("body_end", end)
    return Sample(total=end - start, prep=rec["sent"] - start,
                  to_headers=rec["headers"] - rec["sent"], server=rec["server_seconds"],
                  download=body_end - rec["headers"], decode=end - body_end,
                  build_seconds=float(bvh.stats.get("build_seconds", math.nan)),
                  cache=rec["cache"], response_bytes=rec["content_length"],
                  streamed=rec.get("streamed", False),
                  stats=dict(bvh.stats), server_cpu=server_cpu, client_cpu=client_cpu,
                  phases=server_phases(rec.get("server_timing")))


# --------------------------------------------------------------------------- helpers


def _summary(values: list[float]) -> dict[str, float]:
    clean = [v for v in values if v is not None and math.isfinite(v)]
    if not clean:
        return {"median": math.nan, "best": math.nan, "n": 0}
    return {"median": float(np.median(clean)), "best": float(min(clean)), "n": len(clean)}


def _ms(seconds: float | None, digits: int = 3) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "n/a"
    value = 1000.0 * seconds
    return f"{value:.{digits}g}" if value < 10 ** digits else f"{value:.0f}"


def _pct(value: float | None) -> str:
    return "n/a" if value is None or not math.isfinite(value) else f"{100.0 * value:+.1f}%"


def _timed(run: Callable[[], Any]) -> tuple[float, Any]:
    start = time.perf_counter()
    value = run()
    return time.perf_counter() - start, value


def _busy_cores(seconds: float) -> float:
    """Cores the whole machine kept busy over the next ``seconds`` (from /proc/stat)."""
    busy0, _ = _machine_ticks()
    time.sleep(seconds)
    busy1, _ = _machine_ticks()
    return (busy1 - busy0) / seconds


def wait_for_quiet(max_wait: float, quiet_load: float, quiet_cores: float) -> dict[str, Any]:
    """Wait (up to ``max_wait`` s) for a quieter machine: the 1-minute load average below
    ``quiet_load``, or at most ``quiet_cores`` cores busy over a 10 s sample (the load
    average lags a minute behind a job that just ended). Nothing of ours runs meanwhile."""
    start = time.monotonic()
    first = os.getloadavg()[0]
    samples: list[dict[str, float]] = []
    while True:
        busy = _busy_cores(10.0 if max_wait > 0 else 1.0)
        load = os.getloadavg()[0]
        samples.append({"t": time.monotonic() - start, "load1": load, "busy_cores": busy})
        quiet = load < quiet_load or busy <= quiet_cores
        if quiet or time.monotonic() - start >= max_wait:
            break
        print(f"  load {load:.2f}, {busy:.2f} cores busy: waiting for a quieter moment "
              f"({time.monotonic() - start:.0f}/{max_wait:.0f} s)", flush=True)
        time.sleep(min(10.0, max(0.0, max_wait - (time.monotonic() - start))))
    return {"waited_seconds": time.monotonic() - start, "load_at_call": first,
            "load_at_start": load, "busy_cores_at_start": busy, "quiet": quiet,
            "threshold": quiet_load, "quiet_cores": quiet_cores, "samples": samples}


# --------------------------------------------------------------------------- latency


@dataclass
class MeshRun:
    name: str
    path: Path
    triangles: int
    ply_bytes: int
    raw_bytes: int
    inproc: dict[str, list[float]] = field(default_factory=dict)
    service: dict[str, list[Sample]] = field(default_factory=dict)
    cached: dict[str, list[Sample]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    #: Whether the server's builds of this mesh took the shared path (``shared_tasks``).
    server_shared: bool = False


def measure_inprocess(run: MeshRun, ply: bytes, raw: bytes, triangles: Any,
                      options: Any, device: Any) -> Callable[[], None]:
    """The in-process steps, one sample each per call of the returned function."""
    from clbvh.client.bvh import BVH
    from clbvh.service import engine
    from clbvh.service.input.meshio import load_triangles

    encode: Callable[[Any, int], bytes] | None
    topology: Callable[[Any, int], Any] | None
    try:
        from clbvh.service.http.answers import encode_result as encode
    except ImportError:
        encode = None
    try:
        from clbvh.service.engine.refit import Topology

        topology = Topology.of
    except ImportError:
        topology = None
    shared_min: int | None
    try:
        from clbvh.service.engine.multidevice import SHARED_MIN_TRIANGLES as shared_min
    except ImportError:
        shared_min = None

    keys = ["parse_ply", "parse_raw", "build", "build_seconds", "host_stats", "encode",
            "tree_store", "decode", "shared_build", "shared_build_seconds",
            "shared_host_stats", "build_cpu"]
    for key in keys:
        run.inproc.setdefault(key, [])

    def once() -> None:
        seconds, parsed = _timed(lambda: load_triangles(ply, "ply"))
        run.inproc["parse_ply"].append(seconds)
        seconds, parsed_raw = _timed(lambda: load_triangles(raw, "raw"))
        run.inproc["parse_raw"].append(seconds)
        del parsed, parsed_raw
        cpu0 = time.process_time()
        seconds, result = _timed(lambda: engine.build(triangles, options, device))
        run.inproc["build_cpu"].append(time.process_time() - cpu0)
        run.inproc["build"].append(seconds)
        run.inproc["build_seconds"].append(float(result.stats["build_seconds"]))
        run.inproc["host_stats"].append(seconds - float(result.stats["build_seconds"]))
        if encode is not None:
            seconds, blob = _timed(lambda: encode(result, triangles.count))
            run.inproc["encode"].append(seconds)
            seconds, _ = _timed(lambda: BVH.from_bytes(blob))
            run.inproc["decode"].append(seconds)
        if topology is not None:
            seconds, _ = _timed(lambda: topology(result, triangles.count))
            run.inproc["tree_store"].append(seconds)
        # The server's build was shared (its stats carry ``shared_tasks``; the warm-up tells):
        # time that path in-process too, to split the server's time on the same path.
        if run.server_shared and shared_min is not None and run.triangles >= shared_min:
            seconds, result = _timed(lambda: engine.build(triangles, options, device,
                                                          devices=[device]))
            run.inproc["shared_build"].append(seconds)
            run.inproc["shared_build_seconds"].append(float(result.stats["build_seconds"]))
            run.inproc["shared_host_stats"].append(seconds - float(result.stats["build_seconds"]))

    return once


def measure_latency(server: Server, paths: list[Path], repeats: int, repeats_large: int,
                    options: Any, device: Any) -> tuple[list[MeshRun], dict[str, Any]]:
    """Per mesh: one untimed warm-up of everything, then interleaved rounds (in-process,
    service with the PLY body, service with raw triangles; the order rotated each round)."""
    from clbvh.client import Client
    from clbvh.client.wire import triangles_to_bytes
    from clbvh.service.input.meshio import load_triangles

    transport = _make_transport()
    pid = server.process.pid
    runs: list[MeshRun] = []
    cpu: dict[str, Any] = {}
    with Client(server.url, timeout=600.0, transport=transport, retries=0) as client:
        for path in paths:
            ply = path.read_bytes()
            triangles = load_triangles(ply, "ply")
            array = np.ascontiguousarray(triangles.array, dtype="<f4")
            raw = triangles_to_bytes(array)
            run = MeshRun(path.name, path, triangles.count, len(ply), len(raw))
            inproc = measure_inprocess(run, ply, raw, triangles, options, device)
            n = repeats_large if run.triangles >= LARGE_TRIANGLES else repeats
            steps: list[tuple[str, Callable[[], None]]] = [
                ("inproc", inproc),
                ("ply", lambda p=path, r=run: r.service["ply"].append(
                    timed_build(client, transport, p, pid))),
                ("raw", lambda a=array, r=run: r.service["raw"].append(
                    timed_build(client, transport, a, pid))),
            ]
            run.service = {"ply": [], "raw": []}
            load_before = os.getloadavg()[0]
            print(f"{run.name}: {run.triangles:,} triangles, warm-up + {n} rounds", flush=True)
            # Warm-up, discarded: the service first, so the in-process warm-up knows whether
            # the server's build was shared.
            for name, step in steps[1:] + steps[:1]:
                step()
                if name == "ply":
                    run.server_shared = "shared_tasks" in run.service["ply"][-1].stats
            if run.server_shared:
                run.notes.append(
                    f"{run.name}: the server's build took the shared path (its statistics "
                    "carry shared_tasks): the scheduler called engine.build(..., devices=[...]); "
                    "the in-process reference is the plain engine.build(...) on one device, "
                    "and the shared call is timed in-process too")
            run.inproc = {k: [] for k in run.inproc}
            run.service = {"ply": [], "raw": []}
            with CpuWindow(server.process.pid) as window:
                for r in range(n):
                    for k in range(len(steps)):
                        steps[(r + k) % len(steps)][1]()
            cpu[run.name] = {**window.result, "load1_before": load_before,
                             "load1_after": os.getloadavg()[0]}
            reference = _summary(run.inproc["build"])["median"]
            for key, samples in run.service.items():
                median = _summary([s.total for s in samples])["median"]
                print(f"  service {key}: median {_ms(median)} ms, in-process build median "
                      f"{_ms(reference)} ms", flush=True)
            _check_same_build(run, triangles, options)
            runs.append(run)
    return runs, cpu


def _check_same_build(run: MeshRun, triangles: Any, options: Any) -> None:
    """The service built what the in-process reference built (same options, same count)."""
    wanted = asdict(options)
    for key, samples in run.service.items():
        stats = samples[-1].stats
        served = stats.get("options")
        if isinstance(served, dict):
            differing = sorted(k for k in wanted if k in served and served[k] != wanted[k])
            if differing:
                run.notes.append(f"{run.name} {key}: the service's options differ in "
                                 f"{differing}")
        if int(stats.get("triangles", -1)) != triangles.count:
            run.notes.append(f"{run.name} {key}: the service built {stats.get('triangles')} "
                             f"triangles, not {triangles.count}")


def measure_cached_latency(server: Server, runs: list[MeshRun], repeats: int) -> None:
    """Cache enabled: the same requests repeated (every answer after the first is a hit)."""
    from clbvh.client import Client
    from clbvh.service.input.meshio import load_triangles

    transport = _make_transport()
    with Client(server.url, timeout=600.0, transport=transport, retries=0) as client:
        for run in runs:
            array = np.ascontiguousarray(load_triangles(run.path).array, dtype="<f4")
            run.cached = {"ply": [], "raw": []}
            for key, mesh in (("ply", run.path), ("raw", array)):
                timed_build(client, transport, mesh)  # the miss that fills the cache
                for _ in range(repeats):
                    run.cached[key].append(timed_build(client, transport, mesh))


# --------------------------------------------------------------------------- throughput


def measure_throughput(server: Server, mesh: object, clients: int, duration: float,
                       max_requests: int, label: str) -> dict[str, Any]:
    """``clients`` threads, each with its own Client, building ``mesh`` until ``duration``
    seconds have passed or ``max_requests`` requests were started. No retries: a 503 counts
    as an error."""
    from clbvh.client import Client

    lock = threading.Lock()
    started = [0]
    latencies: list[float] = []
    caches: dict[str, int] = {}
    errors: list[str] = []
    barrier = threading.Barrier(clients + 1)
    go = threading.Event()
    deadline = [math.inf]

    def worker() -> None:
        transport = _make_transport()
        with Client(server.url, timeout=120.0, retries=0, transport=transport) as client:
            client.health()  # connect before the clock starts
            barrier.wait()
            go.wait()
            while time.perf_counter() < deadline[0]:
                with lock:
                    if started[0] >= max_requests:
                        return
                    started[0] += 1
                t0 = time.perf_counter()
                try:
                    client.build(mesh)
                except Exception as exc:  # counted, reported, never retried
                    with lock:
                        errors.append(f"{type(exc).__name__}: {exc}"[:200])
                    continue
                elapsed = time.perf_counter() - t0
                cache = transport.last.get("cache") or "none"
                with lock:
                    latencies.append(elapsed)
                    caches[cache] = caches.get(cache, 0) + 1

    threads = [threading.Thread(target=worker, daemon=True) for _ in range(clients)]
    for thread in threads:
        thread.start()
    load_before = os.getloadavg()[0]
    barrier.wait(timeout=60.0)  # every client connected
    with CpuWindow(server.process.pid) as window:
        begin = time.perf_counter()
        deadline[0] = begin + duration
        go.set()
        for thread in threads:
            thread.join(duration + 150.0)
        wall = time.perf_counter() - begin
    done = len(latencies)
    lat = np.array(latencies) if latencies else np.array([math.nan])
    result = {
        "label": label, "clients": clients, "requests": done, "errors": len(errors),
        "error_samples": errors[:5], "wall_seconds": wall,
        "builds_per_second": done / wall if wall > 0 else math.nan,
        "latency_median": float(np.median(lat)), "latency_p90": float(np.percentile(lat, 90)),
        "latency_p99": float(np.percentile(lat, 99)), "cache": caches, "cpu": window.result,
        "load1_before": load_before, "load1_after": os.getloadavg()[0],
        "bounded_by": "requests" if started[0] >= max_requests else "time",
    }
    print(f"  {label}: {result['builds_per_second']:.1f} builds/s ({done} in {wall:.1f} s, "
          f"{len(errors)} errors), client {window.result['client_cores']:.2f} cores, server "
          f"{window.result['server_cores']:.2f}, others {window.result['others_cores']:.2f}",
          flush=True)
    return result


# --------------------------------------------------------------------------- report


def _sample_summary(samples: list[Sample]) -> dict[str, Any]:
    def pick(fn: Callable[[Sample], float | None]) -> dict[str, float]:
        return _summary([fn(s) for s in samples])

    return {
        "total": pick(lambda s: s.total), "prep": pick(lambda s: s.prep),
        "to_headers": pick(lambda s: s.to_headers), "server": pick(lambda s: s.server),
        "upload_http": pick(lambda s: s.to_headers - s.server if s.server is not None
                            else None),
        "download": pick(lambda s: s.download), "decode": pick(lambda s: s.decode),
        "build_seconds": pick(lambda s: s.build_seconds),
        "server_cpu": pick(lambda s: s.server_cpu), "client_cpu": pick(lambda s: s.client_cpu),
        "phases": {name: pick(lambda s, n=name: s.phases.get(n))
                   for name in sorted({n for s in samples for n in s.phases})},
        "cache": sorted({s.cache or "none" for s in samples}),
        "response_bytes": samples[-1].response_bytes if samples else 0,
        "streamed": bool(samples) and samples[-1].streamed,
        "samples": [{k: v for k, v in s.__dict__.items() if k != "stats"} for s in samples],
    }


def target_lines(data: dict[str, Any]) -> list[str]:
    """One PASS / FAIL / N/A line per target: the overhead on the large meshes, the
    8-client throughput."""
    meta, meshes = data["meta"], data["meshes"]
    targets: list[str] = []
    large = [m for m in meshes if m["triangles"] >= LARGE_TRIANGLES]
    for mesh in large:
        for body in ("ply", "raw"):
            overhead = mesh["overhead"][body]["median"]
            verdict = "PASS" if overhead <= OVERHEAD_TARGET else "FAIL"
            label = "PLY file body" if body == "ply" else "raw float32 body"
            svc = mesh["service"][body]["total"]["median"]
            ref = mesh["inproc"]["build"]["median"]
            targets.append(
                f"{verdict}  {mesh['name']} service overhead <= {OVERHEAD_TARGET:.0%} of the "
                f"in-process build ({label}, cache off, medians): {_ms(svc)} ms vs "
                f"{_ms(ref)} ms = {_pct(overhead)}")
    if not large:
        targets.append(f"N/A   service overhead on a 1M-triangle mesh: no mesh of at least "
                       f"{LARGE_TRIANGLES:,} triangles in this run")
    tp = [t for t in data["throughput"] if t["cache_enabled"] is False and t["clients"] == 8
          and t["body"] == "ply" and t["devices"] == meta["devices_spec"]]
    for t in tp:
        verdict = "PASS" if t["builds_per_second"] >= THROUGHPUT_TARGET else "FAIL"
        targets.append(
            f"{verdict}  >= {THROUGHPUT_TARGET:.0f} builds/s of {t['mesh']} from 8 concurrent "
            f"clients (PLY body, cache off): {t['builds_per_second']:.1f} builds/s, "
            f"{t['errors']} errors; load generator in the same 2 cores "
            f"({t['cpu']['client_cores']:.2f} cores), server {t['cpu']['server_cores']:.2f}")
    if not tp:
        targets.append("N/A   throughput target: no 8-client cache-off run of the PLY body")
    return targets


def machine_section(data: dict[str, Any]) -> str:
    """The load at the start and end, the quiet wait, and the CPU of each phase."""
    meta, meshes = data["meta"], data["meshes"]
    quiet = meta["quiet_wait"]
    lines = [
        f"* start: `{meta['load_start']['uptime']}`",
        f"* end:   `{meta['load_end']['uptime']}`",
        f"* waited {quiet['waited_seconds']:.0f} s for a quieter machine (1-minute load "
        f"below {quiet['threshold']:g}, or at most {quiet['quiet_cores']:g} cores busy over "
        f"10 s): load {quiet['load_at_call']:.2f} when called; at the start load "
        f"{quiet['load_at_start']:.2f}, {quiet['busy_cores_at_start']:.2f} cores busy: "
        + ("quiet" if quiet["quiet"] else "**not quiet: ran anyway after the wait**"),
        f"* {meta['cpus']} CPUs shared by the server, the load generator (this process: its "
        "client threads, and the in-process builds) and the other engineers' jobs. The CPU "
        "columns below are measured from /proc: cores = CPU seconds per wall second "
        f"(at most {meta['cpus']}); 'others' = the machine's busy time minus ours.",
    ]
    rows = []
    for mesh in meshes:
        c = mesh["cpu"]
        rows.append([mesh["name"], f"{c['load1_before']:.2f} → {c['load1_after']:.2f}",
                     f"{c['client_cores']:.2f}", f"{c['server_cores']:.2f}",
                     f"{c['others_cores']:.2f}"])
    for t in data["throughput"]:
        c = t["cpu"]
        rows.append([f"throughput: {t['label']}", f"{t['load1_before']:.2f} → "
                     f"{t['load1_after']:.2f}", f"{c['client_cores']:.2f}",
                     f"{c['server_cores']:.2f}", f"{c['others_cores']:.2f}"])
    return "\n".join(lines) + "\n\n" + markdown_table(
        ["phase", "1-min load", "bench process (clients + in-process) cores",
         "server cores", "others cores"], rows)


def latency_section(meshes: list[dict[str, Any]]) -> str:
    """Service against in-process, median / best, and the sizes on the wire."""
    rows = []
    for mesh in meshes:
        ip = mesh["inproc"]
        s_ply, s_raw = mesh["service"]["ply"]["total"], mesh["service"]["raw"]["total"]
        rows.append([
            mesh["name"], f"{mesh['triangles']:,}", str(s_ply["n"]),
            f"{_ms(ip['parse_ply']['median'])} / {_ms(ip['parse_ply']['best'])}",
            f"{_ms(ip['build']['median'])} / {_ms(ip['build']['best'])}",
            f"{_ms(s_ply['median'])} / {_ms(s_ply['best'])}",
            f"{_pct(mesh['overhead']['ply']['median'])} / {_pct(mesh['overhead']['ply']['best'])}",
            f"{_ms(s_raw['median'])} / {_ms(s_raw['best'])}",
            f"{_pct(mesh['overhead']['raw']['median'])} / {_pct(mesh['overhead']['raw']['best'])}",
        ])
    body = (
        "Milliseconds, **median / best** of N rounds after one untimed warm-up of each; the "
        "rounds interleave the in-process build and the two service requests (order rotated), "
        "so a burst of load hits all three alike. Response cache **disabled** "
        "(`CLBVH_CACHE_BYTES=0`): every request is a real build.\n\n"
        "* in-process parse: `meshio.load_triangles(ply_bytes, 'ply')` (the server's parse "
        "of the same bytes; not part of the in-process build).\n"
        "* in-process build: wall time of `engine.build(triangles, BuildOptions(), device)` "
        "(device build + the float64 host statistics), same default options as the service.\n"
        "* service: wall time of `Client.build(...)`: the PLY path (file read + upload of its "
        "bytes, `?format=ply`) or the (T,3,3) float32 array (`application/x-clbvh-triangles`, "
        "36 bytes per triangle), through decode of the returned BVH (checksum verified).\n"
        "* overhead = (service − in-process build) / in-process build, median against median "
        "and best against best.\n\n"
        + markdown_table(["mesh", "triangles", "N", "in-process parse PLY",
                          "in-process build", "service, PLY body", "overhead (PLY)",
                          "service, raw body", "overhead (raw)"], rows))
    sizes = markdown_table(
        ["mesh", "PLY body", "raw body", "response (wire blob)"],
        [[m["name"], f"{m['ply_bytes'] / 1e6:.2f} MB", f"{m['raw_bytes'] / 1e6:.2f} MB",
          f"{m['service']['ply']['response_bytes'] / 1e6:.2f} MB"]
         for m in meshes])
    return body + "\nSizes on the wire:\n\n" + sizes


def server_split(mesh: dict[str, Any], key: str) -> dict[str, float]:
    """The server time of one request kind split into parse, build, host statistics,
    encode + tree store and the rest (medians, seconds)."""
    ip = mesh["inproc"]
    s = mesh["service"][key]
    phases = s.get("phases", {})
    measured = all(n in phases for n in ("parse", "encode", "store"))
    # The server's own phases where it reports them, else in-process estimates.
    parse = (phases["parse"]["median"] if measured
             else ip["parse_ply" if key == "ply" else "parse_raw"]["median"])
    build = s["build_seconds"]["median"]
    # The host statistics after the path the server takes (shared for large meshes);
    # a streamed answer computes them during its download, outside the server time.
    host = (0.0 if s.get("streamed") else
            ip["shared_host_stats" if ip["shared_build"]["n"] else "host_stats"]["median"])
    enc = (phases["encode"]["median"] + phases["store"]["median"] if measured
           else ip["encode"]["median"] + ip["tree_store"]["median"])
    server = s["server"]["median"]
    return {"parse": parse, "build": build, "host": host, "encode": enc, "server": server,
            "other": server - parse - build - host - enc}


def breakdown_table(meshes: list[dict[str, Any]]) -> str:
    """Where each request's time goes, client and server side (medians, ms)."""
    rows = []
    for mesh in meshes:
        ip = mesh["inproc"]
        for key in ("ply", "raw"):
            s = mesh["service"][key]
            split = server_split(mesh, key)
            rows.append([
                f"{mesh['name']} ({key})", _ms(s["total"]["median"]), _ms(s["prep"]["median"]),
                _ms(s["upload_http"]["median"]), _ms(split["server"]), _ms(split["parse"]),
                _ms(split["build"]), _ms(split["host"]), _ms(split["encode"]),
                _ms(split["other"]), _ms(s["download"]["median"]),
                _ms(s["decode"]["median"]), _ms(ip["build"]["median"]),
                _ms(ip["build_seconds"]["median"]),
            ])
    return (
        "Medians in ms of the same requests as above. Measured on each request: client prep "
        "(`Client.build` called → request handed to httpx's transport: the file read or the "
        "array → bytes), **upload + HTTP** (handed over → response headers, minus the "
        "server's `X-Clbvh-Server-Seconds`: sending the body over loopback, uvicorn/h11 "
        "receiving it, routing, starting the response), **server** (`X-Clbvh-Server-Seconds`, "
        "complete body → response object), download (headers → last body byte; the "
        "client's copy into its buffer and, since the client reads answers into one buffer, "
        "the CRC-32 computed on the way), decode (the rest of `Client.build`: `BVH.from_bytes`"
        " and whatever checks the client runs). The server time is split with: "
        "build = the response's own `stats['build_seconds']` (device wall time, upload → "
        "download); parse and encode + tree store are the server's own phases "
        "(`Server-Timing`, below) when it reports them, else (marked *) in-process timings "
        "of the same steps (`meshio.load_triangles`; `wire.encode` of the result as the "
        "app does it and `refit.Topology.of`); host statistics* (`engine.build` wall − "
        "`build_seconds`) is always such an in-process estimate (*: not measured inside the "
        "server). Answers of builds of at least 65,536 triangles are sent while the server "
        "writes them and computes their host statistics (format version 2 puts the "
        "statistics last), so their encode phase is the checks only, and the writing of "
        "the blob and the host statistics (shown as 0) overlap the download; "
        "**queue + other** = "
        "server − those (the thread-pool and scheduler hand-offs, the shared-path "
        "difference on large meshes, the access log; negative = the estimates ran slower "
        "in-process than in the server).\n\n"
        + markdown_table(["request", "total", "client prep", "upload + HTTP", "server",
                          "parse", "build (server)", "host stats*", "encode + tree store",
                          "queue + other", "download", "decode", "in-process build",
                          "in-process build_seconds"], rows))


def added_steps_table(meshes: list[dict[str, Any]]) -> str:
    """The steps a request adds to the build, whatever the load, against the build."""
    step_rows: list[list[str]] = []
    for mesh in meshes:
        ip = mesh["inproc"]
        for key in ("ply", "raw"):
            s = mesh["service"][key]
            split = server_split(mesh, key)
            steps = (s["prep"]["median"] + s["upload_http"]["median"] + split["parse"]
                     + split["encode"] + s["download"]["median"] + s["decode"]["median"])
            step_rows.append([
                f"{mesh['name']} ({key})", _ms(ip["build"]["median"]), _ms(steps),
                _pct(steps / ip["build"]["median"]),
                _ms(s["total"]["median"] - ip["build"]["median"] - steps),
            ])
    return (
        "\nThe steps a request adds whatever the load (client prep + upload + HTTP + parse* + "
        "encode + tree store* + download + decode), against the in-process build; the rest "
        "of the overhead is the server's build, host statistics and hand-offs running "
        "slower than in-process (contention on the 2 shared cores, queueing):\n\n"
        + markdown_table(["request", "in-process build", "added steps", "added / build",
                          "rest of the overhead"], step_rows))


def cpu_table(meshes: list[dict[str, Any]]) -> str:
    """CPU per request: the server's, the client's and the in-process build's."""
    cpu_rows = []
    for mesh in meshes:
        ip = mesh["inproc"]
        for key in ("ply", "raw"):
            s = mesh["service"][key]
            cpu_rows.append([
                f"{mesh['name']} ({key})", _ms(s["total"]["median"]),
                _ms(s["server_cpu"]["median"]), _ms(s["client_cpu"]["median"]),
                _ms(ip["build"]["median"]), _ms(ip["build_cpu"]["median"]),
                _ms(s["server_cpu"]["median"] - ip["build_cpu"]["median"]),
            ])
    return (
        "\nCPU per request (medians, ms; the server's threads from /proc/<pid>/task/*/schedstat, "
        "PoCL's included; this process from `time.process_time()`): the "
        "server process during the request, this process (the client) during it, and the "
        "in-process build's own CPU. A latency well above CPU / 2 cores means waiting (for "
        "the device's launches, or for a core the other jobs hold).\n\n" + markdown_table(
            ["request", "service latency", "server CPU", "client CPU", "in-process build",
             "in-process build CPU", "server CPU − build CPU"], cpu_rows))


def phase_table(meshes: list[dict[str, Any]]) -> str:
    """The server's own phases from ``Server-Timing``; empty if it reports none."""
    phase_rows = []
    for mesh in meshes:
        for key in ("ply", "raw"):
            s = mesh["service"][key]
            phases = s.get("phases", {})
            if phases:
                phase_rows.append([f"{mesh['name']} ({key})", _ms(s["server"]["median"]),
                                   *(_ms(phases[n]["median"]) if n in phases else "-"
                                     for n in PHASES)])
    if not phase_rows:
        return ""
    return (
        "\nThe server's own phases (medians, ms), from its `Server-Timing` header: "
        "**read** = the route's wait for the body (the upload; before the server time), "
        "**parse** (+ validate), **cache** (keys and lookup; cache on only), **build** "
        "(submit → result: queue wait + device build + float64 host statistics), of which "
        "**device** = `build_seconds`, **encode** (statistics JSON + wire blob), "
        "**store** (tree store), **answer** (the response object). The phases after read "
        "add up to the server time.\n\n" + markdown_table(
            ["request", "server", *PHASES], phase_rows))


def shared_path_table(meshes: list[dict[str, Any]]) -> str:
    """In-process timings of the scheduler's shared path; empty if no mesh took it."""
    shared_rows = [[m["name"], _ms(m["inproc"]["build"]["median"]),
                    _ms(m["inproc"]["build_seconds"]["median"]),
                    _ms(m["inproc"]["shared_build"]["median"]),
                    _ms(m["inproc"]["shared_build_seconds"]["median"])]
                   for m in meshes if m["inproc"]["shared_build"]["n"]]
    if not shared_rows:
        return ""
    return ("\nLarge meshes take the scheduler's shared path in the service "
            "(`engine.build(..., devices=[device])`, a pool of one); the same two calls "
            "in-process (medians, ms):\n\n" + markdown_table(
                ["mesh", "engine.build wall", "its build_seconds",
                 "engine.build(devices=[d]) wall", "its build_seconds"], shared_rows))


def overhead_section(meshes: list[dict[str, Any]]) -> str:
    """Where the overhead goes: the breakdown and the tables that explain it."""
    return (breakdown_table(meshes) + added_steps_table(meshes) + cpu_table(meshes)
            + phase_table(meshes) + shared_path_table(meshes))


def throughput_section(data: dict[str, Any]) -> str:
    """Builds per second from concurrent clients, cache off and (labelled) on."""
    meta = data["meta"]
    rows = []
    for t in data["throughput"]:
        cache = ", ".join(f"{k}: {v}" for k, v in sorted(t["cache"].items()))
        rows.append([
            t["label"], "enabled" if t["cache_enabled"] else "disabled", t["devices"],
            str(t["clients"]),
            f"{t['builds_per_second']:.1f}", f"{t['requests']} in {t['wall_seconds']:.1f} s "
            f"({t['bounded_by']})", str(t["errors"]),
            f"{_ms(t['latency_median'])} / {_ms(t['latency_p90'])} / {_ms(t['latency_p99'])}",
            f"{t['cpu']['client_cores']:.2f}", f"{t['cpu']['server_cores']:.2f}",
            f"{t['cpu']['others_cores']:.2f}", cache or "-",
        ])
    return (
        f"Each client is a thread with its own `Client` (no retries: a 503 would count as an "
        f"error), building the same mesh back to back, for at most {meta['duration']:g} s or "
        f"{meta['max_requests']} requests. **The load generator runs on the same "
        f"{meta['cpus']} cores as the server**: its CPU is the 'client cores' column (this "
        "process, all its threads; the Python client threads share one GIL), the server's "
        "(uvicorn, parsing, PoCL's threads) the next one. Cache disabled: every request is a "
        "real build. **Cache enabled: repeated identical requests**, so after the first "
        "every answer is a cache hit (X-Clbvh-Cache: hit): it measures the HTTP path, not "
        "builds. A row with another `devices` value is an extra run (not the target): the "
        "server started with `CLBVH_DEVICES=<that>` (e.g. 2: the one PoCL device split into "
        "two sub-devices of one compute unit, two scheduler workers, so two small builds "
        "run at once).\n\n" + markdown_table(
            ["run", "cache", "devices", "clients", "builds/s", "requests", "errors",
             "latency ms median / p90 / p99", "client cores", "server cores", "others cores",
             "X-Clbvh-Cache"], rows))


def cached_section(meshes: list[dict[str, Any]]) -> str | None:
    """Latency of repeated identical requests with the cache on; None without such runs."""
    if not any(m.get("cached") for m in meshes):
        return None
    rows = []
    for m in meshes:
        for key in ("ply", "raw"):
            c = m["cached"].get(key)
            if not c:
                continue
            rows.append([f"{m['name']} ({key})", str(c["total"]["n"]),
                         f"{_ms(c['total']['median'])} / {_ms(c['total']['best'])}",
                         _ms(c["server"]["median"]), _ms(c["upload_http"]["median"]),
                         _ms(c["download"]["median"]), _ms(c["decode"]["median"]),
                         ", ".join(c["cache"])])
    return (
        "Labelled separately: with the response cache on (`CLBVH_CACHE_BYTES="
        f"{CACHE_ON_BYTES}`), the same request repeated after the miss that filled it. "
        "No build runs; these are not build latencies. Medians in ms.\n\n"
        + markdown_table(["request", "N", "total median / best", "server",
                          "upload + HTTP", "download", "decode", "X-Clbvh-Cache"], rows))


def notes_text(meta: dict[str, Any]) -> str:
    notes = list(meta["notes"])
    return "\n".join(f"* {n}" for n in notes) if notes else "none"


def preamble(meta: dict[str, Any], meshes: list[dict[str, Any]]) -> str:
    """The command, the code, the server, its timing headers and the corpus."""
    preamble_lines = [
        f"Generated by `{meta['command']}` on {meta['time']}"
        + (" — **QUICK RUN** (development settings, not the committed results)"
           if meta["quick"] else "") + ".",
        "",
        f"* clbvh code: {meta['code_description']}",
        f"* server: `python -m clbvh.service.cli serve --host 127.0.0.1 --port <free>`, "
        f"devices `{meta['devices_spec']}` ({meta['device']}), log level info (one access "
        "log line per request, as deployed), uvicorn "
        f"{meta['versions'].get('uvicorn')} on {meta['versions'].get('http')} and "
        f"{meta['versions'].get('loop')}; client httpx "
        f"{meta['versions'].get('httpx')}; Python {meta['versions'].get('python')}",
        "* server timing headers: `X-Clbvh-Server-Seconds`, `Server-Timing` ("
        + ("the 'body to answer' total and the phases: " + ", ".join(PHASES)
           if any(m["service"][k].get("phases") for m in meshes for k in ("ply", "raw"))
           else "one 'body to answer' span; this code has no per-phase server timing")
        + "), `X-Clbvh-Cache`",
        f"* corpus: `{meta['corpus']}`",
    ]
    return "\n".join(preamble_lines)


def render(data: dict[str, Any]) -> tuple[str, list[tuple[str, str]], list[str]]:
    """The report of a run (the saved JSON): (preamble, sections, target lines)."""
    meta, meshes = data["meta"], data["meshes"]
    targets = target_lines(data)
    sections = [
        ("Targets", "```\n" + "\n".join(targets) + "\n```"),
        ("Machine load", machine_section(data)),
        ("Latency: service vs in-process", latency_section(meshes)),
        ("Where the overhead goes", overhead_section(meshes)),
        ("Throughput", throughput_section(data)),
    ]
    cached = cached_section(meshes)
    if cached is not None:
        sections.append(("Cache enabled: latency of repeated identical requests", cached))
    sections.append(("Notes", notes_text(meta)))
    return preamble(meta, meshes), sections, targets


# --------------------------------------------------------------------------- main


def _versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in ("httpx", "uvicorn", "fastapi", "pyopencl", "numpy", "trimesh"):
        try:
            from importlib.metadata import version

            versions[name] = version(name)
        except Exception:
            versions[name] = "?"
    try:
        import httptools  # noqa: F401

        versions["http"] = "httptools"
    except ImportError:
        versions["http"] = "h11 (pure Python; httptools not installed)"
    try:
        import uvloop  # noqa: F401

        versions["loop"] = "uvloop"
    except ImportError:
        versions["loop"] = "asyncio (uvloop not installed)"
    return versions


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--meshes", default=DEFAULT_MESHES,
                        help=f"comma-separated corpus names or paths (default {DEFAULT_MESHES})")
    parser.add_argument("--repeats", type=int, default=7, help="rounds per mesh (>= 5)")
    parser.add_argument("--repeats-large", type=int, default=3,
                        help=f"rounds for meshes of >= {LARGE_TRIANGLES:,} triangles")
    parser.add_argument("--throughput-mesh", default="suzanne")
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per window")
    parser.add_argument("--max-requests", type=int, default=2000, help="requests per window")
    parser.add_argument("--devices", default="all", help="CLBVH_DEVICES of the server")
    parser.add_argument("--code", metavar="REV",
                        help="benchmark the code of git revision REV (e.g. HEAD), extracted "
                             "with git archive, in this process and in the server")
    parser.add_argument("--out", type=Path, help="output folder (default bench/results)")
    parser.add_argument("--wait-quiet", type=float, default=600.0,
                        help="seconds to wait at most for a quieter machine (default 600)")
    parser.add_argument("--quiet-load", type=float, default=1.0,
                        help="1-minute load average counted as quiet (default 1.0)")
    parser.add_argument("--quiet-cores", type=float, default=0.5,
                        help="or: at most this many cores busy over 10 s (default 0.5)")
    parser.add_argument("--also-devices", default="2",
                        help="an extra, labelled cache-off throughput run with this "
                             "CLBVH_DEVICES (default 2: two sub-devices); '' to skip")
    parser.add_argument("--no-cache-run", action="store_true",
                        help="skip the labelled cache-enabled runs")
    parser.add_argument("--quick", action="store_true",
                        help="development: suzanne+bunny, 2 rounds, 3 s windows, no quiet "
                             "wait, output to $TMPDIR/clbvh-bench-quick")
    parser.add_argument("--rerender", type=Path, metavar="JSON",
                        help="only rewrite the .md next to JSON from it (no measurement)")
    args = parser.parse_args(argv)
    if args.quick:
        if args.meshes == DEFAULT_MESHES:
            args.meshes = "suzanne,bunny"
        args.repeats, args.repeats_large = 2, 1
        args.duration, args.wait_quiet = 3.0, 0.0
    return args


def rerender(source: Path) -> int:
    """Rewrite the report next to a saved ``service.json``, measuring nothing."""
    import json

    data = json.loads(source.read_text(encoding="utf-8"))
    preamble_text, sections, targets = render(data)
    report = write_report(source.with_suffix(".md"), "clbvh service benchmark",
                          sections, preamble_text + "\n\n(Report re-rendered from "
                          f"`{source.name}` on {time.strftime('%Y-%m-%d %H:%M %Z')}.)")
    print("\n".join(targets))
    print(f"wrote {report}")
    return 0


def stop_servers_on_exit() -> None:
    """Stop every server this process started, on exit, SIGTERM or SIGHUP."""
    atexit.register(_stop_all)

    def on_signal(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGHUP, on_signal)


def code_under_test(code: str | None) -> tuple[Path | None, str]:
    """(the snapshot folder to import clbvh from, or None for the working tree; how the
    report names the code)."""
    if code:
        code_root, sha = code_snapshot(code)
        sys.path.insert(0, str(code_root))
        return code_root, (f"commit `{sha[:12]}` (`--code {code}`, extracted with git "
                           "archive, in this process and the server; the working tree's "
                           "uncommitted edits are not in it)")
    state = git_state(["service", "client", "kernels"])
    return None, (f"working tree at `{state['commit'][:12]}`"
                  + (f" with {len(state['changed'])} uncommitted changes in "
                     "service/ client/ kernels/" if state["changed"] else ""))


def import_clbvh(code_root: Path | None) -> None:
    """Import clbvh now (after ``--code``'s path is set) and check it came from there."""
    import clbvh.service

    if code_root is not None and not str(Path(clbvh.service.__file__)).startswith(str(code_root)):
        raise RuntimeError(f"clbvh imported from {clbvh.service.__file__}, not the snapshot")
    from clbvh.client.wire import triangles_to_bytes  # noqa: F401


@dataclass
class Measured:
    """What the servers measured: per-mesh latency runs, their CPU, the throughput runs."""

    runs: list[MeshRun]
    cpu: dict[str, dict[str, float]]
    throughput: list[dict[str, Any]]


def measure_servers(args: argparse.Namespace, code_root: Path | None, paths: list[Path],
                    throughput_path: Path, options: Any, device: Any,
                    log_dir: Path) -> Measured:
    """Latency and throughput with the cache off, then (labelled) with it on, then the
    extra device configuration; each server is stopped before the next starts."""
    from clbvh.service.input.meshio import load_triangles

    throughput: list[dict[str, Any]] = []
    tp_triangles = np.ascontiguousarray(load_triangles(throughput_path).array, dtype="<f4")

    def tp_runs(server: Server, cache_enabled: bool, devices: str,
                plan: list[tuple[str, object, int]] | None = None) -> None:
        if plan is None:
            plan = [("ply", throughput_path, args.clients),
                    ("raw", tp_triangles, args.clients)]
            if not cache_enabled:
                plan.append(("ply", throughput_path, 1))
        for body, mesh, clients in plan:
            label = (f"{throughput_path.name} {body}, {clients} client"
                     f"{'s' if clients > 1 else ''}, cache "
                     + ("on (repeated identical requests)" if cache_enabled else "off")
                     + ("" if devices == args.devices else f", devices={devices}"))
            result = measure_throughput(server, mesh, clients, args.duration,
                                        args.max_requests, label)
            result.update({"cache_enabled": cache_enabled, "body": body,
                           "mesh": throughput_path.name, "devices": devices})
            throughput.append(result)

    try:
        with running_server("cache-off", code_root, log_dir, devices=args.devices,
                            cache_bytes="0") as server:
            print(f"server (cache off) ready at {server.url}", flush=True)
            runs, cpu = measure_latency(server, paths, args.repeats, args.repeats_large,
                                        options, device)
            print("throughput, cache off", flush=True)
            tp_runs(server, False, args.devices)
        if not args.no_cache_run:
            with running_server("cache-on", code_root, log_dir, devices=args.devices,
                                cache_bytes=str(CACHE_ON_BYTES)) as server:
                print(f"server (cache on) ready at {server.url}", flush=True)
                measure_cached_latency(server, runs, max(3, args.repeats if not args.quick
                                                         else 2))
                print("throughput, cache on (repeated identical requests)", flush=True)
                tp_runs(server, True, args.devices)
        if args.also_devices and args.also_devices != args.devices:
            with running_server("cache-off-devices", code_root, log_dir,
                                devices=args.also_devices, cache_bytes="0") as server:
                print(f"server (cache off, devices={args.also_devices}) ready", flush=True)
                tp_runs(server, False, args.also_devices,
                        [("ply", throughput_path, args.clients)])
    finally:
        _stop_all()
    return Measured(runs, cpu, throughput)


def summarise_meshes(measured: Measured, notes: list[str]) -> list[dict[str, Any]]:
    """Each mesh's summaries (in-process, service, cached) and overheads; the runs' notes
    are added to ``notes``."""
    meshes: list[dict[str, Any]] = []
    for run in measured.runs:
        notes.extend(run.notes)
        inproc = {k: _summary(v) for k, v in run.inproc.items()}
        service = {k: _sample_summary(v) for k, v in run.service.items()}
        overhead = {}
        for key, s in service.items():
            ref = inproc["build"]
            overhead[key] = {
                "median": (s["total"]["median"] - ref["median"]) / ref["median"],
                "best": (s["total"]["best"] - ref["best"]) / ref["best"],
            }
        meshes.append({
            "name": run.name, "path": portable_path(run.path), "triangles": run.triangles,
            "ply_bytes": run.ply_bytes, "raw_bytes": run.raw_bytes,
            "inproc": inproc, "inproc_samples": run.inproc, "service": service,
            "overhead": overhead, "cpu": measured.cpu[run.name],
            "cached": {k: _sample_summary(v) for k, v in run.cached.items()},
        })
    return meshes


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.rerender:
        return rerender(args.rerender)
    out = args.out or (Path(tempfile.gettempdir()) / "clbvh-bench-quick" if args.quick
                       else REPO / "bench" / "results")
    stop_servers_on_exit()
    code_root, code_description = code_under_test(args.code)
    paths = resolve_meshes(args.meshes)
    throughput_path = resolve_meshes(args.throughput_mesh)[0]

    versions = _versions()  # before the servers start: what they run on
    print(f"uptime: {machine_load()['uptime']}", flush=True)
    quiet = wait_for_quiet(args.wait_quiet, args.quiet_load, args.quiet_cores)
    load_start = machine_load()
    print(f"start: {load_start['uptime']}", flush=True)

    import_clbvh(code_root)
    from clbvh.service.engine.device import select_devices
    from clbvh.service.engine.options import BuildOptions

    options = BuildOptions()
    device = select_devices(args.devices)[0]
    log_dir = Path(tempfile.mkdtemp(prefix="clbvh-bench-service-"))
    measured = measure_servers(args, code_root, paths, throughput_path, options, device,
                               log_dir)
    notes: list[str] = []
    meshes = summarise_meshes(measured, notes)
    load_end = machine_load()
    command = "python bench/bench_service.py" + ("" if not argv and len(sys.argv) < 2
                                                 else " " + " ".join(argv or sys.argv[1:]))
    meta = {
        "command": command, "time": time.strftime("%Y-%m-%d %H:%M %Z"), "quick": args.quick,
        "code_description": code_description, "git": git_state(["service", "client",
                                                                 "kernels", "bench"]),
        "devices_spec": args.devices, "device": device.name, "versions": versions,
        "corpus": portable_path(corpus_dir()), "cpus": os.cpu_count(),
        "duration": args.duration, "max_requests": args.max_requests,
        "options": asdict(options), "quiet_wait": quiet, "load_start": load_start,
        "load_end": load_end, "notes": notes,
    }
    data = {"meta": meta, "meshes": meshes, "throughput": measured.throughput}
    preamble_text, sections, targets = render(data)
    data["targets"] = targets
    write_json(out / "service.json", data)
    report = write_report(out / "service.md", "clbvh service benchmark", sections,
                          preamble_text)
    print("\n".join(targets))
    print(f"wrote {report} and {out / 'service.json'}")
    import shutil

    shutil.rmtree(log_dir, ignore_errors=True)  # the servers' logs, kept only on failure
    return 0


if __name__ == "__main__":
    sys.exit(main())
