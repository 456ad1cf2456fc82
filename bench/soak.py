"""Soak: a real ``clbvh serve`` under mixed, partly hostile load from many clients.

    python bench/soak.py [--minutes 3] [--clients 16] [--out bench/results]

A bounded loopback run (minutes; not part of CI). One server with small, explicit limits
(:data:`LIMITS`); ``--clients`` threads, each in a loop until the time is up, pick:

* a build of one of :data:`MESH_SIZES` random meshes (raw or .npy body; repeated meshes
  are cache hits, or misses again once the small cache evicted them), checked array for
  array against a local ``engine.build`` of the same triangles;
* a refit of a tree this client built, to moved vertices, checked against the refit's
  bit-exact twin ``refit_numpy`` (a 404 for a tree the small store evicted is expected);
* a bad body (garbage, NaN, a torn raw body, float16 with an infinity), expected to be a 4xx;
* a dropped upload (a raw socket that declares 1 MB, sends 10 KB and closes).

Meanwhile the server's RSS is sampled from ``/proc/<pid>/status``. The run passes when no
answer is a 5xx, every good answer equals its local reference, bad bodies got 4xx, the log
has no traceback, and the RSS stays under its ready-time baseline plus the sum of the
configured limits and levels off (the last third's peak within 5% of that sum above the
middle third's). Writes ``soak.md``, ``soak.json`` and ``soak.png`` (RSS and latency over
time) to ``--out``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import random
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from common import git_state, machine_load, markdown_table, write_json, write_report

MiB = 1 << 20
#: The server's memory limits for the run (env ``CLBVH_*``): their sum, over the RSS at
#: ready, is the bound the RSS must stay under.
LIMITS = {
    "CLBVH_CACHE_BYTES": 8 * MiB,  # smaller than the answers of all meshes: evictions
    "CLBVH_TREE_STORE_BYTES": 4 * MiB,  # likewise: some refits find their tree gone
    "CLBVH_BODY_BUDGET_BYTES": 128 * MiB,
    "CLBVH_HOST_POOL_BYTES": 128 * MiB,
    "CLBVH_BUFFER_POOL_BYTES": 256 * MiB,
}
#: Other settings: a queue as deep as the clients (a full queue's 503 is not what this run
#: is about), the usual timeouts.
SETTINGS = {"CLBVH_QUEUE_SIZE": "32", "CLBVH_RETRY_AFTER_SECONDS": "1",
            "CLBVH_LOG_LEVEL": "warning", "CLBVH_MAX_TRIANGLES": "200000"}
#: The meshes clients build (random soups; 70,000 is answered streamed).
MESH_SIZES = (600, 1500, 3000, 6000, 9000, 12000, 20000, 30000, 48000, 70000)
#: Each operation's share of a client's picks.
MIX = {"build": 0.55, "refit": 0.2, "bad_body": 0.15, "dropped_upload": 0.1}
BVH = "application/x-clbvh-bvh"
TRIANGLES = "application/x-clbvh-triangles"


@dataclass
class Reference:
    triangles: np.ndarray
    arrays: dict[str, np.ndarray]
    moved: np.ndarray
    refit_min: np.ndarray
    refit_max: np.ndarray
    npy: bytes


@dataclass
class Record:
    started: float
    seconds: float
    op: str
    status: int | None
    outcome: str  # ok, hit, miss, evicted, refused (4xx as expected), dropped, MISMATCH, ERROR


@dataclass
class Run:
    records: list[Record] = field(default_factory=list)
    rss: list[tuple[float, int]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, record: Record) -> None:
        with self.lock:
            self.records.append(record)


def references() -> list[Reference]:
    """Every mesh, its local build and its refit twin."""
    from clbvh.service.engine import build
    from clbvh.service.engine.refit import Topology, refit_numpy

    out = []
    for k, count in enumerate(MESH_SIZES):
        rng = np.random.default_rng(100 + k)
        tri = (rng.random((count, 1, 3)) + 0.02 * rng.standard_normal((count, 3, 3))).astype(
            np.float32)
        result = build(tri)
        arrays = {name: np.asarray(getattr(result, name)) for name in
                  ("node_min", "node_max", "left", "right", "first", "count", "prim_index")}
        moved = (tri * np.float32(1.01) + np.float32(0.1)).astype(np.float32)
        lo, hi = refit_numpy(Topology.of(result, count), moved)
        buffer = io.BytesIO()
        np.save(buffer, tri)
        out.append(Reference(tri, arrays, moved, lo, hi, buffer.getvalue()))
    return out


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextlib.contextmanager
def serve(log_path: Path) -> Iterator[tuple[str, subprocess.Popen]]:
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLBVH_")}
    env.update({k: str(v) for k, v in {**LIMITS, **SETTINGS}.items()})
    with open(log_path, "wb") as log_file:
        process = subprocess.Popen(
            [sys.executable, "-m", "clbvh.service.cli", "serve", "--host", "127.0.0.1",
             "--port", str(port)], env=env, stdout=log_file, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL, cwd=tempfile.gettempdir())
        url = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + 180
            while True:
                if process.poll() is not None:
                    raise RuntimeError(f"clbvh serve exited:\n{log_path.read_text()}")
                with contextlib.suppress(httpx.TransportError):
                    if httpx.get(f"{url}/ready", timeout=2).status_code == 200:
                        break
                if time.monotonic() > deadline:
                    raise RuntimeError(f"clbvh serve not ready:\n{log_path.read_text()}")
                time.sleep(0.2)
            yield url, process
        finally:
            process.terminate()
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()


def rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def _same(arrays: dict[str, np.ndarray], reference: dict[str, np.ndarray]) -> bool:
    return all(np.ascontiguousarray(arrays[name]).tobytes()
               == np.ascontiguousarray(want).tobytes() for name, want in reference.items())


class Client:
    """One soak client: its own connection pool, random generator and built trees."""

    def __init__(self, url: str, refs: list[Reference], seed: int, run: Run,
                 t0: float) -> None:
        self.url, self.refs, self.run, self.t0 = url, refs, run, t0
        self.rng = random.Random(seed)
        self.http = httpx.Client(base_url=url, timeout=120)
        self.trees: dict[int, str] = {}

    def loop(self, deadline: float) -> None:
        ops, weights = list(MIX), list(MIX.values())
        while time.monotonic() < deadline:
            op = self.rng.choices(ops, weights)[0]
            started = time.monotonic()
            try:
                status, outcome = getattr(self, op)()
            except Exception as exc:  # a transport failure is a failed run, not a crash
                status, outcome = None, f"ERROR {type(exc).__name__}: {exc}"
            self.run.add(Record(started - self.t0, time.monotonic() - started, op, status,
                                outcome))
        self.http.close()

    def build(self) -> tuple[int, str]:
        from clbvh.client.wire import decode

        k = self.rng.randrange(len(self.refs))
        ref = self.refs[k]
        if self.rng.random() < 0.5:
            body, params, kind = ref.triangles.tobytes(), {"format": "raw"}, TRIANGLES
        else:
            body, params, kind = ref.npy, {"format": "npy"}, "application/octet-stream"
        answer = self.http.post("/v1/bvh", content=body, params=params,
                                headers={"Content-Type": kind, "Accept": BVH})
        if answer.status_code != 200:
            return answer.status_code, f"ERROR {answer.text[:200]}"
        arrays, _ = decode(answer.content)
        if not _same(arrays, ref.arrays):
            return 200, "MISMATCH"
        tree_id = answer.headers.get("x-clbvh-tree-id")
        if tree_id:
            self.trees[k] = tree_id
        return 200, answer.headers.get("x-clbvh-cache", "?")

    def refit(self) -> tuple[int, str]:
        from clbvh.client.wire import decode

        if not self.trees:
            return self.build()
        k = self.rng.choice(list(self.trees))
        ref = self.refs[k]
        answer = self.http.post(f"/v1/bvh/{self.trees[k]}/refit", content=ref.moved.tobytes(),
                                headers={"Content-Type": TRIANGLES, "Accept": BVH})
        if answer.status_code == 404:
            del self.trees[k]
            return 404, "evicted"
        if answer.status_code != 200:
            return answer.status_code, f"ERROR {answer.text[:200]}"
        arrays, _ = decode(answer.content)
        same = (np.ascontiguousarray(arrays["node_min"]).tobytes() == ref.refit_min.tobytes()
                and np.ascontiguousarray(arrays["node_max"]).tobytes()
                == ref.refit_max.tobytes())
        return 200, "ok" if same else "MISMATCH"

    def bad_body(self) -> tuple[int, str]:
        ref = self.refs[self.rng.randrange(4)]
        kind = self.rng.randrange(4)
        if kind == 0:
            body, params = self.rng.randbytes(5000), {"format": "ply"}
        elif kind == 1:
            tri = ref.triangles.copy()
            tri[len(tri) // 2, 1, 1] = np.nan
            body, params = tri.tobytes(), {"format": "raw"}
        elif kind == 2:
            body, params = ref.triangles.tobytes()[:-7], {"format": "raw"}
        else:
            tri = ref.triangles.astype(np.float16)
            tri[0, 0, 0] = np.inf
            buffer = io.BytesIO()
            np.save(buffer, tri)
            body, params = buffer.getvalue(), {"format": "npy"}
        answer = self.http.post("/v1/bvh", content=body, params=params)
        ok = 400 <= answer.status_code < 500 and "error" in answer.json()
        return answer.status_code, "refused" if ok else f"ERROR {answer.text[:200]}"

    def dropped_upload(self) -> tuple[None, str]:
        host, port = self.url.removeprefix("http://").split(":")
        with socket.create_connection((host, int(port)), timeout=10) as sock:
            sock.sendall(b"POST /v1/bvh?format=raw HTTP/1.1\r\nHost: soak\r\n"
                         b"Content-Type: application/x-clbvh-triangles\r\n"
                         b"Content-Length: 1000008\r\n\r\n" + bytes(10_008))
            time.sleep(0.05)
        return None, "dropped"


def sample_rss(pid: int, run: Run, t0: float, stop: threading.Event) -> None:
    while not stop.wait(0.5):
        with contextlib.suppress(OSError):
            run.rss.append((time.monotonic() - t0, rss_bytes(pid)))


def summarize(run: Run, baseline: int, minutes: float, clients: int,
              log: str) -> dict[str, Any]:
    records = run.records
    statuses = [r.status for r in records if r.status is not None]
    outcomes: dict[str, int] = {}
    for r in records:
        key = r.outcome if not r.outcome.startswith("ERROR") else "ERROR"
        outcomes[f"{r.op}:{key}"] = outcomes.get(f"{r.op}:{key}", 0) + 1
    limit_sum = sum(LIMITS.values())
    bound = baseline + limit_sum
    times = [t for t, _ in run.rss]
    end = times[-1] if times else 0.0
    middle = [v for t, v in run.rss if end / 3 <= t < 2 * end / 3]
    last = [v for t, v in run.rss if t >= 2 * end / 3]
    peak = max(v for _, v in run.rss)
    levels_off = bool(middle and last and max(last) - max(middle) <= 0.05 * limit_sum)
    latency = {}
    for op in MIX:
        values = sorted(r.seconds for r in records if r.op == op)
        if values:
            latency[op] = {"count": len(values), "median": statistics.median(values),
                           "p95": values[int(0.95 * (len(values) - 1))], "max": values[-1]}
    errors = [r for r in records if r.outcome.startswith("ERROR") or r.outcome == "MISMATCH"]
    checks = {
        "no 5xx": not any(s >= 500 for s in statuses),
        "every good answer equals its local reference": not any(
            r.outcome == "MISMATCH" for r in records),
        "no request failed otherwise": not errors,
        "no traceback in the server log": "Traceback" not in log,
        "RSS under baseline + sum of limits": peak <= bound,
        "RSS levels off": levels_off,
    }
    return {
        "minutes": minutes, "clients": clients, "requests": len(records),
        "statuses": {str(s): statuses.count(s) for s in sorted(set(statuses))},
        "outcomes": dict(sorted(outcomes.items())), "latency": latency,
        "limits": LIMITS, "settings": SETTINGS, "rss_baseline": baseline,
        "rss_bound": bound, "rss_peak": peak,
        "rss_peak_middle_third": max(middle) if middle else None,
        "rss_peak_last_third": max(last) if last else None,
        "checks": checks, "passed": all(checks.values()),
        "first_errors": [r.__dict__ for r in errors[:10]],
        "rss": run.rss, "records": [r.__dict__ for r in records],
    }


def plot(summary: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    times = [t for t, _ in summary["rss"]]
    top.plot(times, [v / MiB for _, v in summary["rss"]], label="server RSS")
    top.axhline(summary["rss_bound"] / MiB, color="red", linestyle="--",
                label="baseline at ready + sum of limits")
    top.axhline(summary["rss_baseline"] / MiB, color="gray", linestyle=":",
                label="baseline at ready")
    top.set_ylabel("MiB")
    top.legend(loc="lower right")
    top.set_title(f"soak: {summary['clients']} clients, {summary['minutes']:g} min, "
                  f"{summary['requests']} requests")
    for op in MIX:
        points = [(r["started"], r["seconds"]) for r in summary["records"] if r["op"] == op]
        if points:
            bottom.scatter(*zip(*points, strict=True), s=4, label=op)
    bottom.set_yscale("log")
    bottom.set_ylabel("latency (s)")
    bottom.set_xlabel("time since start (s)")
    bottom.legend(loc="upper right", markerscale=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def report(summary: dict[str, Any], out: Path) -> None:
    gib = float(MiB)
    checks = markdown_table(["check", "result"], [
        (name, "PASS" if ok else "FAIL") for name, ok in summary["checks"].items()])
    memory = markdown_table(["figure", "MiB"], [
        ("RSS at ready (baseline)", f"{summary['rss_baseline'] / gib:.0f}"),
        ("sum of the limits", f"{sum(LIMITS.values()) / gib:.0f}"),
        ("bound (baseline + limits)", f"{summary['rss_bound'] / gib:.0f}"),
        ("peak RSS", f"{summary['rss_peak'] / gib:.0f}"),
        ("peak RSS, middle third of the run",
         f"{(summary['rss_peak_middle_third'] or 0) / gib:.0f}"),
        ("peak RSS, last third of the run",
         f"{(summary['rss_peak_last_third'] or 0) / gib:.0f}"),
    ])
    limits = markdown_table(["setting", "value"], [
        *((k, f"{v // MiB} MiB") for k, v in LIMITS.items()),
        *SETTINGS.items()])
    latency = markdown_table(["operation", "count", "median (s)", "p95 (s)", "max (s)"], [
        (op, v["count"], f"{v['median']:.3f}", f"{v['p95']:.3f}", f"{v['max']:.3f}")
        for op, v in summary["latency"].items()])
    outcomes = markdown_table(["operation:outcome", "count"], summary["outcomes"].items())
    machine, code = summary["machine"], summary["git"]
    statuses = markdown_table(["status", "count"], summary["statuses"].items())
    write_report(out / "soak.md", "Soak", [
        ("Result", f"**{'PASS' if summary['passed'] else 'FAIL'}**\n\n{checks}"),
        ("Memory", memory + "\n\n![RSS and latency over time](soak.png)"),
        ("Latency", latency),
        ("Outcomes", outcomes + "\n\nhit/miss: the build's `X-Clbvh-Cache`; evicted: a "
         "refit's 404 for a tree the small store let go; refused: a bad body's 4xx; "
         "dropped: an upload cut off by its client (the server answers 499); "
         "refit:hit/miss: a client with no tree yet builds one first."),
        ("Statuses", statuses),
        ("Settings", limits),
    ], preamble=(
        f"`python bench/soak.py --minutes {summary['minutes']:g} --clients "
        f"{summary['clients']}`: one `clbvh serve` on loopback, {summary['clients']} client "
        f"threads for {summary['minutes']:g} minutes, {summary['requests']} requests "
        "(builds checked against local builds, refits against the bit-exact twin, bad "
        "bodies, dropped uploads); the server's RSS sampled every 0.5 s. "
        f"Machine: {machine['cpus']} CPUs, load average {machine['load1']:.1f} at the end "
        f"({machine['time']}), shared with other work. Code: {code['commit'][:10]}"
        f"{' + uncommitted changes' if code['changed'] else ''}."))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=3.0)
    parser.add_argument("--clients", type=int, default=16)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    print("local references ...", flush=True)
    refs = references()
    run = Run()
    with tempfile.TemporaryDirectory(prefix="clbvh-soak-") as folder:
        log_path = Path(folder) / "serve.log"
        with serve(log_path) as (url, process):
            baseline = rss_bytes(process.pid)
            print(f"server ready, RSS {baseline / MiB:.0f} MiB; {args.clients} clients for "
                  f"{args.minutes:g} min", flush=True)
            t0 = time.monotonic()
            stop = threading.Event()
            sampler = threading.Thread(target=sample_rss, args=(process.pid, run, t0, stop),
                                       daemon=True)
            sampler.start()
            deadline = t0 + 60 * args.minutes
            clients = [Client(url, refs, seed, run, t0) for seed in range(args.clients)]
            threads = [threading.Thread(target=c.loop, args=(deadline,)) for c in clients]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join(timeout=60 * args.minutes + 300)
            stop.set()
            sampler.join(timeout=5)
        log = log_path.read_text(errors="replace")
    summary = summarize(run, baseline, args.minutes, args.clients, log)
    summary["machine"] = machine_load()
    summary["git"] = git_state(["service", "client", "kernels"])
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "soak.json", {k: v for k, v in summary.items() if k != "records"})
    plot(summary, args.out / "soak.png")
    report(summary, args.out)
    for name, ok in summary["checks"].items():
        print(f"{'PASS' if ok else 'FAIL'}  {name}")
    print(f"requests {summary['requests']}, statuses {summary['statuses']}, RSS peak "
          f"{summary['rss_peak'] / MiB:.0f} MiB of bound {summary['rss_bound'] / MiB:.0f}")
    return 0 if summary["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
