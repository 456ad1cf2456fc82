"""The documented deployment, for real on loopback: one ``redis-server``, ``clbvh serve``
replicas sharing it (``--redis-url``), and ``nginx`` rendered from docker/nginx.conf with
the replicas as upstreams (``least_conn``, ``proxy_request_buffering off``, as shipped).

* a build on one replica is a cache hit on the other;
* a tree built on one refits on the other, and on a replica started after the first was
  killed with SIGKILL;
* 4 clients x 24 distinct builds through nginx while a replica is SIGKILLed midway: every
  build comes back whole and equal to a local build (the client re-sends what nginx could
  not: it does not resend a POST whose body it streamed);
* Redis stopped mid-load: builds go on (uncached, counted), ``/ready`` says degraded,
  refits answer 503 with ``Retry-After``; once Redis is back the cache works again.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
from clbvh.client import Client, RetryPolicy
from clbvh.service.engine.result import ARRAY_NAMES
from conftest import random_soup
from local_servers import free_port, needs_nginx, needs_redis, running_nginx, running_redis
from prometheus_client.parser import text_string_to_metric_families

pytestmark = [pytest.mark.slow, needs_redis, needs_nginx]
STARTUP_TIMEOUT = 120.0
#: A client that survives a replica's death: retries spread over a few seconds.
POLICY = RetryPolicy(retries=6, backoff=0.2, max_backoff=2.0, total=30.0)


@dataclass
class Replica:
    port: int
    process: subprocess.Popen
    log: Path

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def kill(self) -> None:
        self.process.kill()  # SIGKILL: no shutdown, no goodbye
        self.process.wait(timeout=10)


def start_replica(redis_url: str, port: int | None = None, **env: str) -> Replica:
    port = port or free_port()
    environment = {k: v for k, v in os.environ.items() if not k.startswith("CLBVH_")}
    environment.update({"CLBVH_REDIS_URL": redis_url, "CLBVH_REDIS_TIMEOUT_SECONDS": "0.3",
                        "CLBVH_REDIS_RETRY_SECONDS": "0.5", "CLBVH_RETRY_AFTER_SECONDS": "1",
                        "CLBVH_LOG_LEVEL": "warning"})
    environment.update({f"CLBVH_{k.upper()}": v for k, v in env.items()})
    log = Path(tempfile.mkdtemp(prefix="clbvh-replica-")) / "serve.log"
    with open(log, "wb") as out:
        process = subprocess.Popen([sys.executable, "-m", "clbvh.service.cli", "serve",
                                    "--host", "127.0.0.1", "--port", str(port)],
                                   env=environment, stdout=out, stderr=subprocess.STDOUT,
                                   stdin=subprocess.DEVNULL)
    return Replica(port, process, log)


def wait_ready(*replicas: Replica) -> None:
    deadline = time.monotonic() + STARTUP_TIMEOUT
    for replica in replicas:
        while True:
            assert replica.process.poll() is None, replica.log.read_text()[-3000:]
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{replica.url}/ready", timeout=2.0).status_code == 200:
                    break
            assert time.monotonic() < deadline, replica.log.read_text()[-3000:]
            time.sleep(0.2)


def stop(replica: Replica) -> None:
    if replica.process.poll() is None:
        replica.process.terminate()
        try:
            replica.process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            replica.kill()


@contextlib.contextmanager
def replicas(redis_url: str, count: int) -> Iterator[list[Replica]]:
    started = [start_replica(redis_url) for _ in range(count)]  # warm up side by side
    try:
        wait_ready(*started)
        yield started
    finally:
        for replica in started:
            stop(replica)


def local_build(triangles: np.ndarray) -> object:
    from clbvh.service.engine import build
    from clbvh.service.engine.options import BuildOptions
    from clbvh.service.input.meshio import load_triangles

    return build(load_triangles(triangles), BuildOptions())


def assert_same_tree(bvh: object, reference: object) -> None:
    for name in ARRAY_NAMES:
        got, want = np.asarray(getattr(bvh, name)), getattr(reference, name)
        assert got.dtype == want.dtype and got.shape == want.shape, name
        assert got.tobytes() == want.tobytes(), f"{name} differs"


def metric(url: str, name: str) -> float:
    text = httpx.get(f"{url}/metrics", timeout=5.0).text
    return sum(sample.value for family in text_string_to_metric_families(text)
               for sample in family.samples if sample.name in (name, name + "_total"))


@contextlib.contextmanager
def redis_client(server: object) -> Iterator[object]:
    import redis as redis_py

    client = redis_py.Redis.from_url(server.url, socket_timeout=5.0)
    try:
        yield client
    finally:
        client.close()


@pytest.fixture(scope="module")
def redis() -> Iterator[object]:
    with running_redis() as server:
        yield server


def test_replicas_share_answers_and_trees_across_a_sigkill(redis) -> None:
    soup = random_soup(500, seed=11)
    with replicas(redis.url, 2) as (first, second):
        with Client(first.url) as one, Client(second.url) as two:
            assert one.stats(soup)["cache"] == "miss"
            assert two.stats(soup)["cache"] == "hit"  # built once, for both
            assert_same_tree(two.build(soup), local_build(soup))
            # An answer of two Redis chunks (~4.4 MB) streams to the client as they come.
            # (Below STREAM_TRIANGLES: a fresh build that large is cached only after its
            # streamed answer's last byte, which the next request may overtake.)
            big = random_soup(62_000, seed=13)
            built = one.build(big)
            assert len(built.prim_index) == 62_000
            assert two.stats(big)["cache"] == "hit"
            with redis_client(redis) as client:
                assert client.keys("clbvh:cache:e:*:c:1")  # a second chunk exists
            assert_same_tree(two.build(big), built)
            bvh = one.build(random_soup(300, seed=12))
            assert bvh.tree_id
            moved = random_soup(300, seed=12) + np.float32(0.25)
            on_first = one.refit(bvh.tree_id, moved)
            on_second = two.refit(bvh.tree_id, moved)
            for name in ARRAY_NAMES:
                assert np.asarray(getattr(on_second, name)).tobytes() == \
                    np.asarray(getattr(on_first, name)).tobytes(), name
        assert httpx.get(f"{second.url}/ready").json()["store"] == "redis"
        first.kill()
        later = start_replica(redis.url)
        try:
            wait_ready(later)
            with Client(later.url) as three:
                refit = three.refit(bvh.tree_id, moved)
                assert np.asarray(refit.node_min).tobytes() == \
                    np.asarray(on_first.node_min).tobytes()
                assert three.stats(soup)["cache"] == "hit"
        finally:
            stop(later)


def test_builds_through_nginx_survive_a_replica_killed_midway(redis) -> None:
    meshes = [random_soup(200 + 13 * index, seed=100 + index) for index in range(24)]
    expected = [local_build(mesh) for mesh in meshes]
    with replicas(redis.url, 2) as pool, running_nginx([r.address for r in pool]) as url:
        done = threading.Semaphore(0)
        killed = threading.Event()

        def client_builds(which: int) -> list[tuple[int, object]]:
            out = []
            with Client(url, retries=POLICY, timeout=60.0) as client:
                for index in range(which, len(meshes), 4):
                    out.append((index, client.build(meshes[index])))
                    done.release()
            return out

        with concurrent.futures.ThreadPoolExecutor(4) as executor:
            futures = [executor.submit(client_builds, which) for which in range(4)]
            for _ in range(8):  # a third of the builds are back: kill one replica
                assert done.acquire(timeout=60)
            pool[0].kill()
            killed.set()
            results = [item for future in futures for item in future.result(timeout=120)]
        assert sorted(index for index, _ in results) == list(range(24))  # none lost
        for index, bvh in results:
            assert_same_tree(bvh, expected[index])
        assert killed.is_set() and pool[0].process.poll() is not None


def test_builds_go_on_while_redis_is_down_and_the_cache_returns(redis) -> None:
    meshes = [random_soup(250 + index, seed=200 + index) for index in range(10)]
    expected = [local_build(mesh) for mesh in meshes]
    with replicas(redis.url, 1) as (replica,), Client(replica.url, timeout=60.0) as client:
        kept = random_soup(256, seed=1)
        before = client.build(kept)
        assert before.tree_id

        def load() -> list[object]:
            with Client(replica.url, timeout=60.0) as loader:
                return [loader.build(mesh) for mesh in meshes]

        with concurrent.futures.ThreadPoolExecutor(1) as executor:
            running = executor.submit(load)
            time.sleep(0.3)
            redis.stop()  # mid-load
            answers = running.result(timeout=120)
        for bvh, reference in zip(answers, expected, strict=True):
            assert_same_tree(bvh, reference)  # uncached or not, every answer whole
        assert client.stats(meshes[-1])["cache"] == "miss"  # no cache while it is down
        ready = httpx.get(f"{replica.url}/ready", timeout=5.0)
        assert ready.status_code == 200 and ready.json()["store"] == "degraded"
        refit = httpx.post(f"{replica.url}/v1/bvh/{before.tree_id}/refit",
                           content=kept.tobytes(), timeout=10.0)
        assert refit.status_code == 503 and refit.headers["Retry-After"] == "1"
        assert refit.json()["error"] == "store_unavailable"
        assert metric(replica.url, "clbvh_redis_errors") >= 1
        assert metric(replica.url, "clbvh_cache_bypassed") >= 1
        assert metric(replica.url, "clbvh_redis_degraded") == 1
        redis.start()  # an empty Redis on the same port (no persistence)
        time.sleep(0.6)  # past CLBVH_REDIS_RETRY_SECONDS
        again = random_soup(300, seed=7)
        assert client.stats(again)["cache"] == "miss"
        assert client.stats(again)["cache"] == "hit"
        assert_same_tree(client.build(again), local_build(again))
        assert httpx.get(f"{replica.url}/ready").json()["store"] == "redis"
        assert metric(replica.url, "clbvh_redis_degraded") == 0


def test_workers_share_the_redis_state(redis) -> None:
    replica = start_replica(redis.url, workers="2")
    try:
        wait_ready(replica)
        meshes = [random_soup(400 + index, seed=300 + index) for index in range(4)]
        trees = []
        for mesh in meshes:  # a fresh connection each: uvicorn's workers share the socket
            with Client(replica.url) as client:
                trees.append(client.build(mesh))
        for mesh, tree in zip(meshes, trees, strict=True):
            with Client(replica.url) as client:
                refit = client.refit(tree.tree_id, mesh)
                assert np.asarray(refit.prim_index).tobytes() == \
                    np.asarray(tree.prim_index).tobytes()
                assert client.stats(mesh)["cache"] == "hit"
    finally:
        stop(replica)

