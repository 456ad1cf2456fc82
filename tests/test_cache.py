"""The response cache (``service/cache.py``): a real ``clbvh serve`` and the real client.

A repeated request is answered from the cache (``X-Clbvh-Cache: hit``) with the very bytes
of the first answer, before parsing; the same mesh in another encoding hits through the
triangle key; other options miss; the byte bound evicts least recently used entries; a
disabled cache always misses; ``/metrics`` counts it all. The cache class itself is also
tested in-process (LRU order, aliases, byte accounting under threads).
"""

from __future__ import annotations

import concurrent.futures
import json
from collections.abc import Iterator

import httpx
import numpy as np
import pytest
from clbvh.client import Client, wire
from clbvh.client.wire import decode
from clbvh.service.engine.options import BuildOptions
from clbvh.service.http.cache import (
    CacheEntry,
    ResponseCache,
    body_key,
    digest,
    hasher,
    triangles_key,
)
from conftest import random_soup, sphere_triangles
from invariants import assert_same_arrays, check_tree
from test_service import Server, _local, _metrics, _ply_bytes, running_server

RAW = "application/x-clbvh-triangles"
HITS_BODY = ("clbvh_cache_hits_total", (("key", "body"),))
HITS_TRIANGLES = ("clbvh_cache_hits_total", (("key", "triangles"),))
MISSES = ("clbvh_cache_misses_total", ())
EVICTIONS = ("clbvh_cache_evictions_total", ())
CACHE_BYTES = ("clbvh_cache_bytes", ())
#: Device builds: the build-time histogram observes real builds only, never hits.
BUILDS = ("clbvh_build_seconds_count", ())


@pytest.fixture(scope="module")
def server() -> Iterator[Server]:
    with running_server() as srv:  # the default cache (1 GiB)
        yield srv


def _post(url: str, body: bytes, params: dict | None = None, content_type: str = RAW,
          accept: str = "application/x-clbvh-bvh") -> httpx.Response:
    response = httpx.post(f"{url}/v1/bvh", content=body, params=params or {},
                          headers={"Content-Type": content_type, "Accept": accept},
                          timeout=120)
    assert response.status_code == 200, response.text
    return response


def _server_seconds(response: httpx.Response) -> float:
    seconds = float(response.headers["X-Clbvh-Server-Seconds"])
    timing = response.headers["Server-Timing"]
    assert timing.startswith("clbvh;dur=")
    assert float(timing.split("dur=")[1].split(";")[0]) == pytest.approx(1000 * seconds,
                                                                           abs=1e-3)
    return seconds


def _delta(before: dict, after: dict, key: tuple) -> float:
    return after.get(key, 0.0) - before.get(key, 0.0)


# ------------------------------------------------------------------------------ hits


def test_a_repeated_build_is_a_hit_with_identical_bytes(server: Server) -> None:
    triangles = random_soup(20_000, seed=41)
    before = _metrics(server.url)
    first = _post(server.url, triangles.tobytes())
    second = _post(server.url, triangles.tobytes())
    after = _metrics(server.url)
    assert first.headers["X-Clbvh-Cache"] == "miss"
    assert second.headers["X-Clbvh-Cache"] == "hit"
    assert second.content == first.content  # byte for byte, checksum included
    assert second.headers["X-Clbvh-Tree-Id"] == first.headers["X-Clbvh-Tree-Id"]
    # ... and the bytes are the right tree, not just the same ones.
    arrays, stats = decode(second.content)
    assert_same_arrays(arrays, _local(triangles))
    check_tree({**arrays, "stats": stats}, triangles)
    # The hit skipped parsing and building: far less server time than the miss.
    assert _server_seconds(second) < _server_seconds(first) / 5
    assert _delta(before, after, MISSES) == 1
    assert _delta(before, after, HITS_BODY) == 1
    assert _delta(before, after, HITS_TRIANGLES) == 0
    assert _delta(before, after, BUILDS) == 1
    assert after[CACHE_BYTES] >= len(first.content)
    # A hit is a build answered ok.
    ok = ("clbvh_builds_total", (("outcome", "ok"),))
    assert _delta(before, after, ok) == 2


def test_a_streamed_answer_is_cached_once_it_is_complete(server: Server) -> None:
    """Large answers are sent while they are written (service/app.py ``_streamed_answer``);
    the cache keeps the whole blob, so the repeat is a hit with the same bytes."""
    import time

    from clbvh.service.http.streaming import STREAM_TRIANGLES

    triangles = random_soup(STREAM_TRIANGLES + 500, seed=43)
    first = _post(server.url, triangles.tobytes())
    assert first.headers["X-Clbvh-Cache"] == "miss"
    # Sent before its statistics existed: no length up front, the arrays first.
    assert "Content-Length" not in first.headers
    assert first.headers["Transfer-Encoding"] == "chunked"
    assert wire.read_header(first.content).version == 2
    assert_same_arrays(decode(first.content)[0], _local(triangles))
    deadline = time.monotonic() + 10  # the cache takes the blob when its writer is done
    while (again := _post(server.url, triangles.tobytes())).headers["X-Clbvh-Cache"] != "hit":
        assert time.monotonic() < deadline, "the streamed answer never reached the cache"
        time.sleep(0.1)
    assert again.content == first.content
    assert int(again.headers["Content-Length"]) == len(again.content)  # a whole blob now
    assert again.headers["X-Clbvh-Tree-Id"] == first.headers["X-Clbvh-Tree-Id"]


def test_the_client_gets_the_cached_tree(server: Server) -> None:
    triangles = sphere_triangles(3)
    with Client(server.url, timeout=120.0) as client:
        first = client.build(triangles, max_leaf_size=4)
        again = client.build(triangles, max_leaf_size=4)
    assert again.to_bytes() == first.to_bytes()
    assert again.tree_id == first.tree_id is not None
    assert_same_arrays(again, _local(triangles, max_leaf_size=4))


def test_stats_only_answers_say_hit_or_miss(server: Server) -> None:
    triangles = random_soup(3000, seed=42)
    json_accept = "application/json"
    first = _post(server.url, triangles.tobytes(), {"stats_only": "true"}, accept=json_accept)
    second = _post(server.url, triangles.tobytes(), accept=json_accept)  # Accept: JSON
    assert first.json()["cache"] == "miss" and second.json()["cache"] == "hit"
    assert first.headers["X-Clbvh-Cache"] == "miss"
    assert second.headers["X-Clbvh-Cache"] == "hit"
    a, b = first.json(), second.json()
    assert a.pop("cache") == "miss" and b.pop("cache") == "hit"
    assert a == b  # the same statistics, timings included: nothing was rebuilt
    assert a["tree_id"] == first.headers["X-Clbvh-Tree-Id"]
    # The blob of a build first asked as statistics comes from the cache too.
    blob = _post(server.url, triangles.tobytes())
    assert blob.headers["X-Clbvh-Cache"] == "hit"
    arrays, stats = decode(blob.content)
    assert_same_arrays(arrays, _local(triangles))
    assert stats["sah_cost"] == a["sah_cost"]


def test_the_same_mesh_in_another_encoding_hits_the_triangle_key(server: Server) -> None:
    triangles = random_soup(2500, seed=43)
    before = _metrics(server.url)
    raw = _post(server.url, triangles.tobytes())
    ply = _post(server.url, _ply_bytes(triangles), {"format": "ply"},
                content_type="application/octet-stream")
    ply_again = _post(server.url, _ply_bytes(triangles), {"format": "ply"},
                      content_type="application/octet-stream")
    after = _metrics(server.url)
    assert raw.headers["X-Clbvh-Cache"] == "miss"
    assert ply.headers["X-Clbvh-Cache"] == "hit"
    assert ply_again.headers["X-Clbvh-Cache"] == "hit"
    assert ply.content == raw.content == ply_again.content
    assert _delta(before, after, MISSES) == 1
    assert _delta(before, after, HITS_TRIANGLES) == 1  # the PLY's first time
    assert _delta(before, after, HITS_BODY) == 1  # then its body key is an alias


def test_the_same_kept_triangles_dropped_elsewhere_are_another_tree(server: Server) -> None:
    # prim_index names source triangles, so where the dropped ones were is part of the key.
    good = random_soup(300, seed=44)
    nan = np.full((1, 3, 3), np.nan, np.float32)
    first = np.concatenate([nan, good])
    last = np.concatenate([good, nan])
    params = {"drop_invalid": "true"}
    a = _post(server.url, first.tobytes(), params)
    b = _post(server.url, last.tobytes(), params)
    assert a.headers["X-Clbvh-Cache"] == b.headers["X-Clbvh-Cache"] == "miss"
    (arrays_a, _), (arrays_b, _) = decode(a.content), decode(b.content)
    assert np.array_equal(arrays_a["prim_index"], arrays_b["prim_index"] + 1)
    assert wire.decode_triangle_count(a.content) == 301


def test_different_options_miss_and_equal_validated_options_hit(server: Server) -> None:
    triangles = random_soup(2000, seed=44)
    body = triangles.tobytes()
    default = _post(server.url, body)
    assert default.headers["X-Clbvh-Cache"] == "miss"
    answers = {}
    variants = [({"bins": "8"}, {"bins": 8}), ({"max_leaf_size": "4"}, {"max_leaf_size": 4}),
                ({"c_trav": "0.75"}, {"c_trav": 0.75}), ({"method": "sweep"}, {"method": "sweep"}),
                ({"adaptive_bins": "false"}, {"adaptive_bins": False})]
    for params, options in variants:
        response = _post(server.url, body, params)
        assert response.headers["X-Clbvh-Cache"] == "miss", params
        assert_same_arrays(decode(response.content)[0], _local(triangles, **options))
        answers[json.dumps(params)] = response.content
    # The key holds the *validated* options: spelling out the defaults is the same request.
    explicit = _post(server.url, body, {"bins": "16", "max_leaf_size": "8", "c_trav": "0.5"})
    assert explicit.headers["X-Clbvh-Cache"] == "hit"
    assert explicit.content == default.content
    again = _post(server.url, body, {"bins": "8"})
    assert again.headers["X-Clbvh-Cache"] == "hit"
    assert again.content == answers[json.dumps({"bins": "8"})]


def test_errors_are_not_cached(server: Server) -> None:
    bad = random_soup(20, seed=45)
    bad[3, 0, 0] = np.nan
    for _ in range(2):
        response = httpx.post(f"{server.url}/v1/bvh", content=bad.tobytes(),
                              headers={"Content-Type": RAW}, timeout=60)
        assert response.status_code == 400
        assert response.json()["error"] == "non_finite_coordinates"


# ------------------------------------------------------------------------------ bounds


def _entry_bytes(triangles: np.ndarray) -> int:
    """What an answer for ``triangles`` takes in the cache (two keys), from a local build."""
    from clbvh.client.wire import encode

    result = _local(triangles)
    blob = encode(result.arrays(), json.loads(json.dumps(result.stats, default=float)),
                  triangle_count=len(triangles))
    return CacheEntry(blob, {}, len(triangles), keys={"a" * 64, "b" * 64}).nbytes


def test_the_byte_bound_evicts_the_least_recently_used_entry() -> None:
    meshes = [random_soup(1500, seed=50 + i) for i in range(3)]
    sizes = [_entry_bytes(m) for m in meshes]
    # Room for two answers, not three (statistics lengths vary by a few bytes per run).
    capacity = int(max(sizes) * 2.5)
    assert capacity < sum(sizes)
    with running_server(cache_bytes=str(capacity)) as srv:
        a, b, c = (m.tobytes() for m in meshes)
        status = [_post(srv.url, body).headers["X-Clbvh-Cache"] for body in (a, b, a)]
        assert status == ["miss", "miss", "hit"]  # a is now more recent than b
        assert _post(srv.url, c).headers["X-Clbvh-Cache"] == "miss"  # evicts b, not a
        metrics = _metrics(srv.url)
        assert metrics[EVICTIONS] == 1
        assert metrics[("clbvh_cache_entries", ())] == 2
        assert metrics[CACHE_BYTES] <= capacity
        assert metrics[("clbvh_cache_capacity_bytes", ())] == capacity
        assert _post(srv.url, a).headers["X-Clbvh-Cache"] == "hit"
        assert _post(srv.url, c).headers["X-Clbvh-Cache"] == "hit"
        assert _post(srv.url, b).headers["X-Clbvh-Cache"] == "miss"  # it was evicted
        # An answer larger than the whole cache is served but not kept.
        big = random_soup(6000, seed=59).tobytes()
        assert [_post(srv.url, big).headers["X-Clbvh-Cache"] for _ in range(2)] == [
            "miss", "miss"]
        assert _metrics(srv.url)[CACHE_BYTES] <= capacity


def test_a_disabled_cache_always_misses() -> None:
    triangles = random_soup(1000, seed=60)
    with running_server(cache_bytes="0") as srv:
        answers = [_post(srv.url, triangles.tobytes()) for _ in range(3)]
        assert [r.headers["X-Clbvh-Cache"] for r in answers] == ["miss"] * 3
        for response in answers:
            assert_same_arrays(decode(response.content)[0], _local(triangles))
        # Every answer is a new build, so a new tree in the store.
        assert len({r.headers["X-Clbvh-Tree-Id"] for r in answers}) == 3
        stats = _post(srv.url, triangles.tobytes(), {"stats_only": "true"},
                      accept="application/json").json()
        assert stats["cache"] == "miss"
        metrics = _metrics(srv.url)
        assert metrics[MISSES] == 4
        assert metrics[BUILDS] == 4  # every request was built on the device
        assert metrics[HITS_BODY] == 0 and metrics[HITS_TRIANGLES] == 0
        assert metrics[CACHE_BYTES] == 0 and metrics[("clbvh_cache_entries", ())] == 0


# ------------------------------------------------------------------------------ in-process


def _entry(size: int) -> CacheEntry:
    return CacheEntry(b"x" * size, {}, 1)


def test_cache_keys_cover_body_format_and_validated_options() -> None:
    d1, d2 = digest(b"mesh one"), digest(b"mesh two")
    o = BuildOptions()
    assert body_key(d1, "ply", o) == body_key(d1, "ply", BuildOptions(bins=16))
    keys = {body_key(d1, "ply", o), body_key(d2, "ply", o), body_key(d1, "obj", o),
            body_key(d1, None, o), body_key(d1, "ply", BuildOptions(bins=8)),
            triangles_key(d1, 0, o), triangles_key(d1, 1, o),
            triangles_key(d1, 0, BuildOptions(max_leaf_size=2))}
    assert len(keys) == 8
    streamed = hasher()
    for chunk in (b"mesh", b" ", b"one"):
        streamed.update(chunk)
    assert streamed.digest() == d1
    array = random_soup(10)
    assert digest(array) == digest(array.tobytes())


def test_cache_lru_order_aliases_and_byte_accounting() -> None:
    cache = ResponseCache(max_bytes=10_000)
    a, b, c = _entry(3000), _entry(3000), _entry(3000)
    assert cache.put(["ka", "ta"], a) and cache.put(["kb", None], b)
    assert cache.get("ka", "body") is a  # a becomes the most recent
    cache.alias("kb2", b)
    assert cache.get("kb2", "triangles") is b  # and now b
    assert cache.bytes == a.nbytes + b.nbytes
    assert cache.put(["kc"], c)  # evicts a (least recent), with both of its keys
    assert cache.get("ka", "body") is None and cache.get("ta", "triangles") is None
    assert cache.get("kb", "body") is b and cache.get("kc", "body") is c
    assert cache.evictions == 1 and len(cache) == 2
    assert cache.bytes == b.nbytes + c.nbytes <= cache.max_bytes
    assert cache.hits == {"body": 3, "triangles": 1}
    assert not cache.put(["huge"], _entry(20_000)) and cache.too_large == 1
    assert not ResponseCache(0).put(["k"], _entry(1)) and ResponseCache(0).get("k", "body") is None


def test_cache_stays_within_its_bound_under_threads() -> None:
    cache = ResponseCache(max_bytes=50_000)
    rng = np.random.default_rng(3)
    sizes = rng.integers(500, 4000, size=400)

    def work(i: int) -> None:
        key = f"k{i % 60}"
        if cache.get(key, "body") is None:
            cache.miss()
            cache.put([key, f"t{i % 60}"], _entry(int(sizes[i])))
        assert cache.bytes <= cache.max_bytes

    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        list(pool.map(work, range(400)))
    total = sum(e.nbytes for e in cache._entries.values())
    assert cache.bytes == total <= cache.max_bytes
    assert set(cache._index) == {k for e in cache._entries.values() for k in e.keys}
    assert sum(cache.hits.values()) + cache.misses == 400
