"""Memory and scaling benchmark: peak RSS per triangle above the loaded input, and the
build time of an 8x larger mesh against the 1x one, for the code under test and a base
revision, measured in the same run.

Each measurement runs in a child process of its own (``ru_maxrss`` is a process's high-water
mark): it loads ``igea_loop1.ply`` (1.07M triangles), puts ``copies`` of it side by side
(each shifted by the mesh's width on x), builds 20,000 of them (programs loaded), notes its
RSS, builds once (the figure of the peak: ``ru_maxrss`` minus that RSS, per triangle), then
builds ``--repeats`` more times (the median ``build_seconds``: a warm build; and
``ru_maxrss`` again: the peak in steady state). Children of the two code versions
alternate, round by round, so the machine's load hits both alike.

    python bench/bench_memory.py [--base REV] [--rounds 2] [--repeats 3] [--out bench/results]

``--base REV`` (default ``main``) is extracted with ``git archive`` (``common.code_snapshot``);
the code under test is the working tree (its installed, editable package).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (  # bench/ is on sys.path (above)
    code_snapshot,
    corpus_dir,
    git_state,
    machine_load,
    markdown_table,
    write_json,
    write_report,
)

MESH = "igea_loop1.ply"
MEMORY_COPIES = 4  # the 4.3M-triangle build
MEMORY_TARGET = 250.0  # bytes per triangle above the loaded input
SCALE_COPIES = 8  # 8.6M triangles ...
SCALE_TARGET = 8.5  # ... at most 8.5x the 1.07M build's time

_CHILD = r"""
import json, resource, statistics, sys
root = sys.argv[1]
if root != "-":
    sys.path.insert(0, root)
import numpy as np
from clbvh.service.engine import build
from clbvh.service.meshio import load_triangles

def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize()

path, copies, repeats = sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
one = load_triangles(path).array
width = float(one[..., 0].max() - one[..., 0].min())
if copies == 1:
    triangles = one
else:
    triangles = np.empty((copies * one.shape[0], 3, 3), np.float32)
    for k in range(copies):
        part = triangles[k * one.shape[0]:(k + 1) * one.shape[0]]
        part[:] = one
        part[..., 0] += np.float32(1.25 * width * k)
del one
build(triangles[:20000])  # programs loaded and specialised; buffers this small are not pooled
loaded = rss()
first = build(triangles)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
stats = first.stats
del first
warm = [build(triangles).stats for _ in range(repeats)]
times = [s["build_seconds"] for s in warm]
# The subtrees and the download (the compaction moved from one to the other).
tail = [s["phase_seconds"]["subtrees"] + s["phase_seconds"]["download"] for s in warm]
warm_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"triangles": int(triangles.shape[0]), "loaded": loaded, "peak": peak,
                  "warm_peak": warm_peak,
                  "cold_seconds": stats["build_seconds"], "seconds": statistics.median(times),
                  "tail_seconds": statistics.median(tail),
                  "peak_device_bytes": stats.get("peak_device_bytes"),
                  "peak_host_bytes": stats.get("peak_host_bytes")}))
"""


def child(root: str, path: Path, copies: int, repeats: int) -> dict[str, Any]:
    done = subprocess.run([sys.executable, "-c", _CHILD, root, str(path), str(copies),
                           str(repeats)], capture_output=True, text=True, timeout=1800,
                          check=False, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    if done.returncode != 0:
        raise RuntimeError(f"child ({root}, {copies} copies) failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", default="main", help="git revision to compare against")
    parser.add_argument("--rounds", type=int, default=2, help="children per configuration")
    parser.add_argument("--repeats", type=int, default=3, help="warm builds per child")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    path = corpus_dir() / MESH
    base_root, base_sha = code_snapshot(args.base)
    versions = {"base": str(base_root), "new": "-"}
    load_before = machine_load()
    runs: dict[str, dict[int, list[dict[str, Any]]]] = {v: {} for v in versions}
    for r in range(args.rounds):
        for copies in (1, MEMORY_COPIES, SCALE_COPIES):
            order = list(versions) if r % 2 == 0 else list(reversed(versions))
            for version in order:
                result = child(versions[version], path, copies, args.repeats)
                runs[version].setdefault(copies, []).append(result)
                print(f"round {r} {version} x{copies}: {result}", flush=True)
    load_after = machine_load()

    def summary(version: str, copies: int) -> dict[str, float]:
        items = runs[version][copies]
        per_tri = [(x["peak"] - x["loaded"]) / x["triangles"] for x in items]
        warm_per_tri = [(x["warm_peak"] - x["loaded"]) / x["triangles"] for x in items]
        return {"triangles": items[0]["triangles"], "bytes_per_triangle": min(per_tri),
                "warm_bytes_per_triangle": min(warm_per_tri),
                "seconds": statistics.median(x["seconds"] for x in items),
                "tail_seconds": statistics.median(x["tail_seconds"] for x in items),
                "peak_device_bytes": items[0]["peak_device_bytes"],
                "peak_host_bytes": items[0]["peak_host_bytes"]}

    table = {v: {c: summary(v, c) for c in runs[v]} for v in versions}
    rows = []
    for version in versions:
        for s in table[version].values():
            rows.append([version, f"{s['triangles']:,}", f"{s['bytes_per_triangle']:.0f}",
                         f"{s['warm_bytes_per_triangle']:.0f}",
                         f"{s['seconds'] * 1e3:.0f}",
                         f"{s['seconds'] / table[version][1]['seconds']:.2f}x",
                         f"{s['tail_seconds'] * 1e3:.0f}",
                         _mib(s["peak_device_bytes"]), _mib(s["peak_host_bytes"])])
    new = table["new"]
    mem = new[MEMORY_COPIES]["bytes_per_triangle"]
    scale = new[SCALE_COPIES]["seconds"] / new[1]["seconds"]
    old = table["base"]
    old_mem = old[MEMORY_COPIES]["bytes_per_triangle"]
    old_scale = old[SCALE_COPIES]["seconds"] / old[1]["seconds"]
    checks = [
        f"{'PASS' if mem <= MEMORY_TARGET else 'FAIL'}  peak RSS of the "
        f"{new[MEMORY_COPIES]['triangles']:,}-triangle build <= {MEMORY_TARGET:.0f} B/triangle "
        f"above the loaded input: {mem:.0f} (base: {old_mem:.0f})",
        f"{'PASS' if scale <= SCALE_TARGET else 'FAIL'}  {new[SCALE_COPIES]['triangles']:,}-"
        f"triangle build <= {SCALE_TARGET}x the {new[1]['triangles']:,}-triangle build's time: "
        f"{scale:.2f}x (base: {old_scale:.2f}x)",
    ]
    git = git_state(("service", "kernels", "client"))
    preamble = (
        f"Generated by `python bench/bench_memory.py --base {args.base}` "
        f"({args.rounds} rounds, {args.repeats} warm builds per child).\n\n"
        f"* base: commit `{base_sha[:12]}` (`--base {args.base}`, git archive); new: the "
        f"working tree at `{str(git['commit'])[:12]}`"
        f"{' with uncommitted changes' if git['changed'] else ''}\n"
        f"* mesh: {MESH} (copies side by side, shifted on x); a child process per "
        "measurement; bytes per triangle = (`ru_maxrss` after the first build - RSS once the "
        "triangles are loaded) / triangles, the smallest of the rounds; after warm builds: "
        "the same with `ru_maxrss` after the warm builds too (pooled buffers that change "
        "roles from build to build show here); time = median warm "
        "`build_seconds`; subtrees + download = median warm `phase_seconds` of the two (the "
        "nodes' compaction is in one or the other); peak device/host bytes: the build's own "
        "statistics\n"
        f"* load: start `{load_before['uptime']}`, end `{load_after['uptime']}`\n")
    body = "\n".join(f"    {c}" for c in checks)
    report = markdown_table(["code", "triangles", "peak RSS B/triangle",
                             "after warm builds B/triangle", "warm build ms",
                             "time / 1x", "subtrees + download ms", "peak_device_bytes MiB",
                             "peak_host_bytes MiB"], rows)
    args.out.mkdir(parents=True, exist_ok=True)
    write_report(args.out / "memory.md", "clbvh memory and scaling benchmark",
                 [("Targets", body), ("Results", report)], preamble)
    write_json(args.out / "memory.json", {"base": base_sha, "runs": runs, "summary": table,
                                          "load": [load_before, load_after]})
    print("\n".join(checks))
    return 0


def _mib(value: float | None) -> str:
    return "n/a" if value is None else f"{value / 2**20:,.0f}"


if __name__ == "__main__":
    raise SystemExit(main())
