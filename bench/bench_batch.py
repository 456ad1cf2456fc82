"""Batched builds: K small meshes as one forest build against K builds one by one.

In-process on the default device (the engine the service's scheduler calls): for each mesh
and batch size K, interleaved rounds of ``engine.build_batch([mesh] * K)`` and of K calls of
``engine.build(mesh)``; wall time and the calling thread's CPU time (the part that holds
the GIL in the service) per tree, medians of the rounds. Every round checks that the
batched trees equal the single build byte for byte (arrays, and statistics but the timings).

What it shows: how much of a small build is launch overhead that a batch shares, i.e. what
the scheduler gains when builds queue up (``service/batch.py``). The benchmark lifts
``engine.BATCH_MAX_TRIANGLES`` so that it also measures meshes above it: the rows of those
say why the engine does not batch them.

    python bench/bench_batch.py [--meshes suzanne.ply,spot.ply,teapot.ply,fandisk.ply]
                                [--sizes 1,2,4,8,16,32] [--repeats 15] [--code REV]
                                [--out bench/results]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
from common import (
    code_argument,
    code_snapshot,
    git_state,
    load_mesh,
    machine_load,
    markdown_table,
    resolve_meshes,
    write_json,
    write_report,
)

CODE_REV = code_argument(sys.argv[1:]) if __name__ == "__main__" else None
CODE_ROOT, CODE_SHA = code_snapshot(CODE_REV) if CODE_REV else (None, None)
if CODE_ROOT is not None:
    sys.path.insert(0, str(CODE_ROOT))

from clbvh.service import engine  # noqa: E402
from clbvh.service.engine.device import default_device  # noqa: E402
from clbvh.service.engine.options import BuildOptions  # noqa: E402
from clbvh.service.engine.result import ARRAY_NAMES  # noqa: E402

DEFAULT_MESHES = "suzanne.ply,spot.ply,teapot.ply,fandisk.ply"
DEFAULT_SIZES = "1,2,4,8,16,32"


def _timeless(stats: dict) -> dict:
    return {k: v for k, v in stats.items() if "seconds" not in k}


def _same(a: object, b: object) -> bool:
    return (all(getattr(a, n).tobytes() == getattr(b, n).tobytes() for n in ARRAY_NAMES)
            and _timeless(a.stats) == _timeless(b.stats))  # type: ignore[attr-defined]


def _timed(run: Callable[[], object]) -> tuple[float, float, object]:
    cpu, wall = time.thread_time(), time.perf_counter()
    value = run()
    return time.perf_counter() - wall, time.thread_time() - cpu, value


def measure(triangles: np.ndarray, sizes: Sequence[int], repeats: int) -> list[dict]:
    device, options = default_device(), BuildOptions()
    reference = engine.build(triangles, options, device)
    rows = []
    for k in sizes:
        meshes = [triangles] * k
        engine.build_batch(meshes, options, device)  # warm-up (buffers of this size)
        batch_wall, batch_cpu, one_wall, one_cpu = [], [], [], []
        identical = True
        for r in range(repeats):
            runs = [("batch", lambda m=meshes: engine.build_batch(m, options, device)),
                    ("one", lambda m=meshes: [engine.build(x, options, device) for x in m])]
            for name, run in runs if r % 2 == 0 else runs[::-1]:
                wall, cpu, trees = _timed(run)
                identical &= all(_same(t, reference) for t in trees)  # type: ignore[attr-defined]
                (batch_wall if name == "batch" else one_wall).append(wall / k)
                (batch_cpu if name == "batch" else one_cpu).append(cpu / k)
        rows.append({"k": k, "batch_wall": float(np.median(batch_wall)),
                     "batch_cpu": float(np.median(batch_cpu)),
                     "one_wall": float(np.median(one_wall)),
                     "one_cpu": float(np.median(one_cpu)), "identical": bool(identical)})
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", default=DEFAULT_MESHES)
    parser.add_argument("--sizes", default=DEFAULT_SIZES)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--code", default=None, help="benchmark git revision REV (git archive)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    load_start = machine_load()
    limit = engine.BATCH_MAX_TRIANGLES
    engine.BATCH_MAX_TRIANGLES = 1 << 30  # measure above the limit too (see the docstring)
    results = {}
    for path in resolve_meshes(args.meshes):
        mesh = load_mesh(path)
        results[mesh.name] = {"triangles": int(mesh.faces.shape[0]),
                              "rows": measure(mesh.triangles, sizes, args.repeats)}
        print(mesh.name, "done", flush=True)
    load_end = machine_load()

    table_rows = []
    for name, entry in results.items():
        for row in entry["rows"]:
            above = " (above the limit)" if entry["triangles"] > limit else ""
            table_rows.append([
                name + above, f"{entry['triangles']:,}", row["k"],
                f"{row['one_wall'] * 1e3:.2f}", f"{row['batch_wall'] * 1e3:.2f}",
                f"{row['one_wall'] / row['batch_wall']:.2f}x",
                f"{row['one_cpu'] * 1e3:.2f}", f"{row['batch_cpu'] * 1e3:.2f}",
                f"{row['one_cpu'] / row['batch_cpu']:.2f}x",
                "yes" if row["identical"] else "**NO**"])
    code = (f"commit `{CODE_SHA[:12]}` (`--code {CODE_REV}`)" if CODE_SHA
            else f"working tree at `{git_state()['commit'][:12]}`")
    preamble = (
        f"Generated by `python bench/bench_batch.py --meshes {args.meshes} --sizes "
        f"{args.sizes} --repeats {args.repeats}` on {load_end['time']}; {code}.\n\n"
        f"* load: `{load_start['uptime']}` at the start, `{load_end['uptime']}` at the end "
        "(2 cores, shared with other engineers: compare within a row)\n"
        "* per tree, medians of interleaved rounds: K builds one by one (`engine.build`) vs "
        "one `engine.build_batch` of the same K meshes, default options, default device; "
        "'CPU' is the calling thread's (`time.thread_time`), the part that holds the GIL in "
        "the service; both include the float64 host statistics\n"
        f"* `engine.BATCH_MAX_TRIANGLES` = {limit:,}: the service batches meshes up to it; "
        "the rows marked 'above the limit' were batched here only to show why\n"
        "* 'same bytes': every batched tree equals the single build (arrays, and statistics "
        "but the timings) in every round\n")
    table = markdown_table(
        ["mesh", "triangles", "K", "one by one ms/tree", "batched ms/tree", "speed-up",
         "one by one CPU ms/tree", "batched CPU ms/tree", "CPU saving", "same bytes"],
        table_rows)
    out = args.out
    write_report(out / "batch.md", "Batched builds", [("Results", table)], preamble)
    write_json(out / "batch.json", {"meshes": results, "load_start": load_start,
                                    "load_end": load_end, "code": CODE_SHA or
                                    git_state()["commit"], "repeats": args.repeats})
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6.5, 4))
        for name, entry in results.items():
            ks = [r["k"] for r in entry["rows"]]
            line, = ax.plot(ks, [r["batch_wall"] * 1e3 for r in entry["rows"]], "o-",
                            label=f"{name} batched")
            ax.plot(ks, [r["one_wall"] * 1e3 for r in entry["rows"]], "s--",
                    color=line.get_color(), alpha=0.6, label=f"{name} one by one")
        ax.set_xscale("log", base=2)
        ax.set_xlabel("meshes per batch (K)")
        ax.set_ylabel("wall ms per tree (median)")
        ax.set_title("Batched small builds")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "batch.png", dpi=120)
    except ImportError:  # pragma: no cover - matplotlib is in the bench extra
        pass
    print((out / "batch.md").read_text())
    return 0 if all(r["identical"] for e in results.values() for r in e["rows"]) else 1


if __name__ == "__main__":
    sys.exit(main())
