"""Replicas and workers behind nginx, sharing one Redis: throughput, latency, lost requests,
and a cache hit through Redis against the in-process one.

Three deployments run side by side on loopback, each behind its own nginx rendered from
docker/nginx.conf (tests/local_servers.py), all on one ``redis-server``:

* ``1 replica x 1 worker``, ``2 replicas x 1 worker``, ``1 replica x 2 workers``.

Per round, each deployment in turn (interleaved, so the machine's slow periods fall on
all of them) gets ``--clients`` concurrent clients sending ``--builds`` distinct meshes
(random soups of ``--triangles``, fresh per round and deployment: every build is a cache
miss). Figures: builds/s (builds over the wall time of the burst), p50/p99 of the client's
latency, lost requests (an exception after the client's retries: must be 0). Medians over
rounds.

Cache hits: one more replica without Redis (the in-process cache) and the Redis-backed
replica of the first deployment answer the same mesh again and again (``stats_only`` off:
the whole blob); the server's own time (``X-Clbvh-Server-Seconds``) and the client's wall
time, medians of interleaved requests, for a small and a large mesh.

    python bench/bench_replicas.py [--rounds 3] [--clients 4] [--builds 24]
                                   [--triangles 20000] [--hit-triangles 10000,1000000]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

import httpx
import numpy as np
from clbvh.client import Client, RetryPolicy
from common import REPO, git_state, machine_load, markdown_table, write_json, write_report
from local_servers import free_port, running_nginx, running_redis

BVH = "application/x-clbvh-bvh"
RAW = "application/x-clbvh-triangles"
STARTUP_TIMEOUT = 240.0
POLICY = RetryPolicy(retries=6, backoff=0.2, max_backoff=2.0, total=60.0)


@dataclass
class Deployment:
    name: str
    replicas: int
    workers: int
    processes: list[subprocess.Popen] = field(default_factory=list)
    ports: list[int] = field(default_factory=list)
    url: str = ""


def soup(count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.random((count, 1, 3), dtype=np.float32)
    return (centres + 0.01 * rng.standard_normal((count, 3, 3))).astype(np.float32)


def start_serve(port: int, redis_url: str | None, workers: int, log: Path) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLBVH_")}
    env.update({"CLBVH_LOG_LEVEL": "warning", "CLBVH_RETRY_AFTER_SECONDS": "1"})
    command = [sys.executable, "-m", "clbvh.service.cli", "serve", "--host", "127.0.0.1",
               "--port", str(port), "--workers", str(workers)]
    if redis_url:
        command += ["--redis-url", redis_url]
    with open(log, "wb") as out:
        return subprocess.Popen(command, env=env, stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)


def wait_ready(port: int, process: subprocess.Popen, log: Path) -> None:
    deadline = time.monotonic() + STARTUP_TIMEOUT
    while True:
        if process.poll() is not None:
            raise RuntimeError(f"clbvh serve exited: {log.read_text()[-2000:]}")
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"http://127.0.0.1:{port}/ready", timeout=2.0).status_code == 200:
                return
        if time.monotonic() > deadline:
            raise RuntimeError(f"clbvh serve not ready: {log.read_text()[-2000:]}")
        time.sleep(0.3)


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=5)


def burst(url: str, meshes: list[np.ndarray], clients: int) -> dict[str, object]:
    """``meshes`` built by ``clients`` concurrent clients through ``url``."""
    latencies: list[float] = []
    lost: list[str] = []

    def one_client(share: list[np.ndarray]) -> None:
        with Client(url, retries=POLICY, timeout=120.0) as client:
            for mesh in share:
                started = time.perf_counter()
                try:
                    client.build(mesh)
                except Exception as exc:  # counted, reported: the figure that must be 0
                    lost.append(f"{type(exc).__name__}: {exc}"[:200])
                    continue
                latencies.append(time.perf_counter() - started)

    shares = [meshes[k::clients] for k in range(clients)]
    started = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(clients) as pool:
        list(pool.map(one_client, shares))
    wall = time.perf_counter() - started
    ordered = sorted(latencies)
    return {"builds_per_second": len(latencies) / wall, "wall_seconds": wall,
            "p50_seconds": ordered[len(ordered) // 2] if ordered else None,
            "p99_seconds": ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]
            if ordered else None,
            "lost": len(lost), "lost_examples": lost[:3]}


def hit_times(urls: dict[str, str], triangles: int, repeats: int) -> dict[str, dict]:
    """Server and client time of repeated requests for one mesh (the first one builds),
    interleaved between the servers."""
    body = soup(triangles, seed=triangles).tobytes()
    out: dict[str, dict[str, list[float]]] = {name: {"server": [], "client": []}
                                              for name in urls}
    size = 0
    with httpx.Client(timeout=300.0) as http:
        for url in urls.values():  # the miss that stores it
            first = http.post(f"{url}/v1/bvh", content=body,
                              headers={"Content-Type": RAW, "Accept": BVH})
            first.raise_for_status()
        for _ in range(repeats):
            for name, url in urls.items():
                started = time.perf_counter()
                answer = http.post(f"{url}/v1/bvh", content=body,
                                   headers={"Content-Type": RAW, "Accept": BVH})
                wall = time.perf_counter() - started
                answer.raise_for_status()
                assert answer.headers["X-Clbvh-Cache"] == "hit", name
                out[name]["server"].append(float(answer.headers["X-Clbvh-Server-Seconds"]))
                out[name]["client"].append(wall)
                size = len(answer.content)
    return {name: {"server_seconds": statistics.median(v["server"]),
                   "client_seconds": statistics.median(v["client"]),
                   "blob_bytes": size} for name, v in out.items()}


@contextlib.contextmanager
def deployments(redis_url: str, specs: Sequence[tuple[str, int, int]],
                folder: Path) -> Iterator[list[Deployment]]:
    made = [Deployment(name, replicas, workers) for name, replicas, workers in specs]
    logs = []
    with contextlib.ExitStack() as stack:
        try:
            for deployment in made:
                for index in range(deployment.replicas):
                    port = free_port()
                    log = folder / f"{deployment.name.replace(' ', '_')}-{index}.log"
                    deployment.ports.append(port)
                    deployment.processes.append(start_serve(port, redis_url,
                                                            deployment.workers, log))
                    logs.append((port, deployment.processes[-1], log))
            for port, process, log in logs:
                wait_ready(port, process, log)
            for deployment in made:
                deployment.url = stack.enter_context(
                    running_nginx([f"127.0.0.1:{port}" for port in deployment.ports]))
            yield made
        finally:
            for deployment in made:
                for process in deployment.processes:
                    stop(process)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--builds", type=int, default=24)
    parser.add_argument("--triangles", type=int, default=20_000)
    parser.add_argument("--hit-triangles", default="10000,1000000")
    parser.add_argument("--hit-repeats", type=int, default=7)
    parser.add_argument("--out", default=str(REPO / "bench" / "results"))
    args = parser.parse_args(argv)
    specs = [("1 replica x 1 worker", 1, 1), ("2 replicas x 1 worker", 2, 1),
             ("1 replica x 2 workers", 1, 2)]
    load_before = machine_load()
    folder = Path(tempfile.mkdtemp(prefix="clbvh-bench-replicas-"))
    rounds: dict[str, list[dict]] = {name: [] for name, _, _ in specs}
    hits: dict[int, dict] = {}
    with running_redis(maxmemory="2gb") as redis, \
            deployments(redis.url, specs, folder) as made:
        plain_port = free_port()
        plain_log = folder / "in-process.log"
        plain = start_serve(plain_port, None, 1, plain_log)
        try:
            wait_ready(plain_port, plain, plain_log)
            for round_index in range(args.rounds):
                for offset, deployment in enumerate(made):
                    seed = 10_000 * (round_index + 1) + 1000 * offset
                    meshes = [soup(args.triangles, seed + k) for k in range(args.builds)]
                    result = burst(deployment.url, meshes, args.clients)
                    rounds[deployment.name].append(result)
                    print(f"round {round_index + 1} {deployment.name}: "
                          f"{result['builds_per_second']:.2f} builds/s, "
                          f"p50 {result['p50_seconds']:.3f} s, lost {result['lost']}",
                          flush=True)
            redis_replica = f"http://127.0.0.1:{made[0].ports[0]}"
            for triangles in (int(t) for t in args.hit_triangles.split(",")):
                hits[triangles] = hit_times({"in-process": f"http://127.0.0.1:{plain_port}",
                                             "redis": redis_replica}, triangles,
                                            args.hit_repeats)
                print(f"hits, {triangles} triangles: {hits[triangles]}", flush=True)
        finally:
            stop(plain)

    def median(name: str, key: str) -> float:
        return statistics.median(float(r[key]) for r in rounds[name])

    base = median(specs[0][0], "builds_per_second")
    rows = [(name, f"{median(name, 'builds_per_second'):.2f}",
             f"{median(name, 'builds_per_second') / base:.2f}x",
             f"{1000 * median(name, 'p50_seconds'):.0f}",
             f"{1000 * median(name, 'p99_seconds'):.0f}",
             sum(int(r["lost"]) for r in rounds[name]))
            for name, _, _ in specs]
    throughput = markdown_table(["deployment", "builds/s", "vs 1x1", "p50 ms", "p99 ms",
                                 "lost"], rows)
    hit_rows = [(f"{triangles:,}", f"{h['redis']['blob_bytes'] / 1e6:.1f}",
                 f"{1000 * h['in-process']['server_seconds']:.2f}",
                 f"{1000 * h['redis']['server_seconds']:.2f}",
                 f"{1000 * h['in-process']['client_seconds']:.1f}",
                 f"{1000 * h['redis']['client_seconds']:.1f}")
                for triangles, h in hits.items()]
    hit_table = markdown_table(["triangles", "answer MB", "server ms, in-process",
                                "server ms, Redis", "client ms, in-process",
                                "client ms, Redis"], hit_rows)
    hit_table += ("\nServer time: `X-Clbvh-Server-Seconds`, from the whole request body to the "
                  "start of the answer (a hit of several Redis chunks then streams them). "
                  "Client time: the whole request, upload and download, through no proxy.\n")
    load_after = machine_load()
    preamble = (f"{args.rounds} interleaved rounds; {args.clients} clients x {args.builds} "
                f"distinct builds of {args.triangles:,}-triangle soups per deployment and "
                f"round, through nginx (docker/nginx.conf), one redis-server shared. "
                f"Machine: {os.cpu_count()} cores, load {load_before['load1']:.2f} before, "
                f"{load_after['load1']:.2f} after (shared with other work). "
                f"`python bench/bench_replicas.py` ({' '.join(argv or sys.argv[1:])}).")
    out = Path(args.out)
    write_report(out / "replicas.md", "Replicas and workers sharing Redis", [
        ("Throughput through nginx (medians over rounds)", throughput),
        ("A cache hit: in-process against Redis (medians, whole blob)", hit_table),
    ], preamble)
    recorded = {**vars(args), "out": os.path.relpath(out, REPO)}
    write_json(out / "replicas.json", {"rounds": rounds, "hits": hits, "args": recorded,
                                       "machine": [load_before, load_after],
                                       "git": git_state(["service", "client", "bench"])})
    print(throughput)
    print(hit_table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
