"""Cache benchmark: the server's time for a repeated build request against the first one.

A real ``clbvh serve`` (subprocess on a free loopback port, the default 1 GiB cache) is sent
the mesh file as the body (``?format=ply``: what a client sends for a file). Per round, with
a fresh key (``c_trav`` nudged by 2^-20 per round, the same work), the first request is a
miss (parse, build, encode) and the next ``--hits`` requests are hits. The figure is the
server's own clock, the ``X-Clbvh-Server-Seconds`` header: from the complete request body
to the response ready (the body key is hashed while the body streams in, so a hit skips
parsing and building and answers the stored blob). The client's wall time (upload of the
body, download of the blob) is reported next to it. Then the same mesh as raw triangles:
a hit through the triangle key (the body is validated and hashed first).

Target (issue "Skip what a scene doesn't need", item 5): for a repeated 1M-triangle request
(``igea_loop1.ply``), server time at least 20x shorter than the first build's.

    python bench/bench_cache.py [--mesh igea_loop1.ply] [--rounds 3] [--hits 5]
                                [--code REV] [--out bench/results]
    python bench/bench_cache.py --rerender bench/results/cache.json   # the .md only

``--code REV`` runs the server from a ``git archive`` of that revision (``PYTHONPATH``), so
edits in progress in the shared working tree do not change a run.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import httpx
import numpy as np
from common import (
    REPO,
    code_snapshot,
    git_state,
    load_mesh,
    machine_load,
    markdown_table,
    resolve_meshes,
    write_json,
    write_report,
)

TARGET = 20.0
RAW = "application/x-clbvh-triangles"
BVH = "application/x-clbvh-bvh"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextlib.contextmanager
def serve(code_root: Path | None, log_path: Path) -> Iterator[str]:
    """``clbvh serve`` on a free loopback port, ready on return; stopped on exit."""
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLBVH_")}
    env["CLBVH_LOG_LEVEL"] = "warning"
    if code_root is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(code_root), env.get("PYTHONPATH", "")])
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
            yield url
        finally:
            process.terminate()
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()


def post(client: httpx.Client, body: bytes, params: dict[str, str],
         content_type: str) -> dict[str, object]:
    started = time.perf_counter()
    response = client.post("/v1/bvh", content=body, params=params,
                           headers={"Content-Type": content_type, "Accept": BVH})
    wall = time.perf_counter() - started
    if response.status_code != 200:
        raise RuntimeError(f"{response.status_code}: {response.text[:300]}")
    return {"cache": response.headers["X-Clbvh-Cache"],
            "server_seconds": float(response.headers["X-Clbvh-Server-Seconds"]),
            "wall_seconds": wall, "bytes": len(response.content),
            "sha": hashlib.blake2b(response.content, digest_size=16).hexdigest(),
            "content": response.content}


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mesh", default="igea_loop1.ply")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--hits", type=int, default=5)
    parser.add_argument("--code", metavar="REV")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    parser.add_argument("--rerender", type=Path, metavar="JSON",
                        help="only rewrite the .md next to this cache.json (no measurement)")
    return parser.parse_args(argv)


def measure_round(client: httpx.Client, index: int, body: bytes, raw: bytes, hits: int,
                  hash_seconds: float, decode: Any) -> dict[str, Any]:
    """One round under a fresh key: a miss, ``hits`` hits, then a hit by the triangle key."""
    params = {"format": "ply", "c_trav": repr(0.5 + index * 2.0**-20)}
    miss = post(client, body, params, "application/octet-stream")
    stats = decode(miss.pop("content"))[1]
    hit_records = []
    for _ in range(hits):
        hit = post(client, body, params, "application/octet-stream")
        hit.pop("content")
        hit_records.append(hit)
    tri = post(client, raw, {"c_trav": params["c_trav"]}, RAW)
    tri.pop("content")
    ok = (miss["cache"] == "miss" and all(h["cache"] == "hit" for h in hit_records)
          and all(h["sha"] == miss["sha"] for h in hit_records)
          and tri["cache"] == "hit" and tri["sha"] == miss["sha"])
    hit_server = statistics.median(h["server_seconds"] for h in hit_records)
    record = {"params": params, "miss": miss, "hits": hit_records, "triangle_key_hit": tri,
              "build_seconds": stats["build_seconds"], "consistent": ok,
              "hit_server_median": hit_server,
              "speedup": miss["server_seconds"] / hit_server,
              "speedup_hashed_after": miss["server_seconds"] / (hit_server + hash_seconds)}
    print(f"round {index}: miss {miss['server_seconds']:.3f} s (build "
          f"{stats['build_seconds']:.3f} s), hit median {hit_server * 1e3:.2f} ms, "
          f"x{record['speedup']:.0f}, triangle-key hit "
          f"{tri['server_seconds'] * 1e3:.1f} ms, consistent={ok}", flush=True)
    return record


def target(meta: dict[str, Any], rounds: list[dict[str, Any]]) -> tuple[bool, str]:
    """(passed, the PASS / FAIL line): the worst round's speedup against the target."""
    speedups = [r["speedup"] for r in rounds]
    worst = min(speedups)
    consistent = all(r["consistent"] for r in rounds)
    passed = worst >= TARGET and consistent
    return passed, (f"{'PASS' if passed else 'FAIL'}  {meta['mesh']} repeated request: server "
                    f"time >= {TARGET:g}x shorter than the first build's: worst round "
                    f"x{worst:.0f} (median x{statistics.median(speedups):.0f}); identical "
                    f"bytes on every hit: {consistent}")


def rounds_table(rounds: list[dict[str, Any]]) -> str:
    """Server (and client) time of the miss and the hits, per round."""
    rows = []
    for i, r in enumerate(rounds):
        hits = r["hits"]
        rows.append([i, f"{r['miss']['server_seconds']:.3f}", f"{r['build_seconds']:.3f}",
                     f"{r['hit_server_median'] * 1e3:.2f}",
                     f"{min(h['server_seconds'] for h in hits) * 1e3:.2f} – "
                     f"{max(h['server_seconds'] for h in hits) * 1e3:.2f}",
                     f"**{r['speedup']:.0f}×**",
                     f"{r['speedup_hashed_after']:.0f}×",
                     f"{r['triangle_key_hit']['server_seconds'] * 1e3:.1f}",
                     f"{r['miss']['wall_seconds']:.3f}",
                     f"{statistics.median(h['wall_seconds'] for h in hits):.3f}"])
    return markdown_table(
        ["round", "miss: server s", "of which build_seconds", "hit: server ms (median)",
         "hit: server ms (range)", "speedup", "speedup if the body were hashed after it "
         "arrived", "triangle-key hit: server ms",
         "miss: client wall s", "hit: client wall s (median)"], rows)


def preamble(meta: dict[str, Any], rounds: list[dict[str, Any]]) -> str:
    """The command, the code, the mesh, the method and the load."""
    load = meta["load_start"], meta["load_end"]
    code = "the working tree" if meta["code"] == "working tree" else meta["code"]
    return (
        f"Generated by `{meta.get('command', 'python bench/bench_cache.py')}`"
        f" on {meta.get('time', '(time not recorded)')}.\n\n"
        f"* code: {code} (HEAD {meta['git']['commit'][:12]})\n"
        f"* mesh: `{meta['mesh']}`, {meta['triangles']:,} triangles; body: the PLY file, "
        f"{meta['body_bytes']:,} bytes (`?format=ply`); answer: the wire blob, "
        f"{rounds[0]['miss']['bytes']:,} bytes\n"
        f"* {meta['rounds']} rounds; in each a fresh cache key (`c_trav` + r·2⁻²⁰), one miss, "
        f"then {meta['hits']} hits, then the same mesh as raw triangles "
        f"({meta['raw_bytes']:,} bytes)\n"
        f"* server time = `X-Clbvh-Server-Seconds`: complete body → response ready "
        f"(the upload and the download of the blob are outside it; they are in the client "
        f"wall times)\n"
        f"* load: start `{load[0]['uptime']}`, end `{load[1]['uptime']}` (2 CPUs, shared)\n")


def notes(hash_seconds: float) -> str:
    return (
        f"* A hit costs the last chunk's hash update, one dictionary look-up and the response "
        f"object: the body key is hashed while the body streams in (blake2b of this body "
        f"takes {hash_seconds * 1e3:.0f} ms on one core here, spread over the upload). The "
        "column \"if the body were hashed after it arrived\" adds that time to the hit: the "
        "target holds without the overlap too.\n"
        "* The triangle-key hit (another encoding of the same mesh) parses and validates the "
        "raw body and reuses its digest (a raw body's bytes are the triangles), so it costs "
        "validation, not a build.\n"
        "* A miss is parse (trimesh PLY) + build + the float64 statistics + encoding the blob "
        "(encoded even for statistics-only answers while the cache is on, so that a later "
        "blob request is a hit).\n"
        "* Every hit returned the miss's bytes (compared by blake2b of the whole blob).\n")


def write_outputs(out: Path, meta: dict[str, Any], rounds: list[dict[str, Any]]) -> bool:
    """Write cache.md from a run's record; True if the target passed."""
    passed, target_line = target(meta, rounds)
    print(target_line)
    write_report(out / "cache.md", "clbvh response cache benchmark",
                 [("Target", f"```\n{target_line}\n```"),
                  ("Server time per request", rounds_table(rounds)),
                  ("Notes", notes(meta["blake2b_body_seconds"])),
                  ("Cache metrics after the run", "```\n" + "\n".join(meta["metrics"]) +
                   "\n```")], preamble(meta, rounds))
    print(f"wrote {out / 'cache.md'}")
    return passed


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.rerender:
        saved = json.loads(args.rerender.read_text(encoding="utf-8"))
        return 0 if write_outputs(args.rerender.parent, saved["meta"], saved["rounds"]) else 1
    code_root, code_sha = code_snapshot(args.code) if args.code else (None, None)
    if code_root is not None:
        sys.path.insert(0, str(code_root))
    from clbvh.client.wire import decode

    path = resolve_meshes(args.mesh)[0]
    body = path.read_bytes()
    mesh = load_mesh(path)
    raw = mesh.triangles.astype("<f4").tobytes()
    started = time.perf_counter()
    hashlib.blake2b(body, digest_size=32).digest()
    hash_seconds = time.perf_counter() - started
    meta = {"mesh": path.name, "triangles": mesh.triangle_count, "body_bytes": len(body),
            "raw_bytes": len(raw), "rounds": args.rounds, "hits": args.hits,
            "git": git_state(["service", "kernels", "client"]), "code": code_sha or "working tree",
            "command": "python bench/bench_cache.py" + (f" --code {args.code}" if args.code
                                                        else ""),
            "load_start": machine_load(), "blake2b_body_seconds": hash_seconds}
    print(f"bench_cache: {path.name}, {mesh.triangle_count:,} triangles, body {len(body):,} B;"
          f" load {meta['load_start']['uptime']}", flush=True)

    with tempfile.TemporaryDirectory() as folder, serve(code_root, Path(folder) / "serve.log") \
            as url, httpx.Client(base_url=url, timeout=600) as client:
        rounds = [measure_round(client, r, body, raw, args.hits, hash_seconds, decode)
                  for r in range(args.rounds)]
        metrics = client.get("/metrics").text
    meta["load_end"] = machine_load()
    meta["time"] = time.strftime("%Y-%m-%d %H:%M %Z")
    meta["metrics"] = [line for line in metrics.splitlines()
                       if line.startswith("clbvh_cache") and not line.startswith("#")]
    write_json(args.out / "cache.json", {"meta": meta, "rounds": rounds})
    return 0 if write_outputs(args.out, meta, rounds) else 1


if __name__ == "__main__":
    np.seterr(all="ignore")
    raise SystemExit(main())
