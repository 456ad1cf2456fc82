"""The optimiser: SAH cost of ``quality=max`` against the exact greedy sweep, its time
against the default build, and whether the measured traversal falls with the SAH cost.

With C_trav = C_isect = 1, for every corpus mesh: the exact sweep (``method="sweep"``), the
default build and ``quality=max`` (the sweep, then ``optimize="auto"``); the SAH cost of
each (float64 statistics), the optimiser's passes and seconds; the device ray query
(``clbvh.service.engine.raycast.closest_hit_device``) over one fixed ray set per mesh
(``accuracy.sphere_rays``: from a sphere around the mesh toward random points of its box),
node visits and triangle tests per ray, on the sweep's and the optimised tree (which must
report the same closest hits). The time target is measured on ``--time-mesh``
(igea_loop1) in interleaved rounds of the default build and ``quality=max``, whole
``engine.build`` calls (statistics included), medians.

Targets: SAH cost <= 0.92x the sweep's on sponza_dabrovic, <= 0.97x on bunny and
dragon_res2; ``quality=max`` <= 8x the default build's time on igea_loop1.

Output: ``bench/results/optimize.md``, ``.json`` and ``.png`` (build time against SAH cost
relative to the sweep, per mesh; SAH change against measured work change).

    python bench/bench_optimize.py [--meshes bunny,spot] [--rays 20000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from accuracy import sphere_rays  # bench/ is on sys.path
from common import (
    REPO,
    git_state,
    load_mesh,
    machine_load,
    markdown_table,
    resolve_meshes,
    write_json,
    write_report,
)

RESULTS = REPO / "bench" / "results"
SAH_TARGETS = {"sponza_dabrovic": 0.92, "bunny": 0.97, "dragon_res2": 0.97}
TIME_TARGET = 8.0


def _configs() -> dict[str, Any]:
    from clbvh.service.engine.options import BuildOptions, resolve_options

    unit = {"c_trav": 1.0, "c_isect": 1.0}
    return {"default": BuildOptions(**unit), "sweep": BuildOptions(method="sweep", **unit),
            "max": resolve_options("max", **unit)}


def measure_mesh(path: Path, rays: int, device: Any) -> dict[str, Any]:
    from clbvh.service.engine import build
    from clbvh.service.engine.raycast import closest_hit_device

    tri = load_mesh(path).triangles
    origins, directions = sphere_rays(tri, rays)
    row: dict[str, Any] = {"mesh": path.stem, "triangles": int(tri.shape[0])}
    hits = {}
    for name, options in _configs().items():
        result = build(tri, options, device)
        stats = result.stats
        seconds = float(stats["build_seconds"]) + float(stats.get("optimize_seconds", 0.0))
        traced = closest_hit_device(result, tri, origins, directions, device=device)
        hits[name] = traced
        row[name] = {
            "sah_cost": float(stats["sah_cost"]), "seconds": seconds,
            "nodes": int(stats["node_count"]), "max_depth": int(stats["max_depth"]),
            "visits": float(traced["node_visits"].mean()),
            "tests": float(traced["tri_tests"].mean()),
            "passes": stats.get("optimize_passes"), "treelets": stats.get("optimize_treelets"),
            "optimize_seconds": stats.get("optimize_seconds"),
            "cost_error": float(stats["sah_cost_relative_error"]),
        }
    # The preset's own costs (c_trav 0.5): what QUALITY_WORST_OVERHEAD["max"] is taken from.
    from clbvh.service.engine.options import BuildOptions, resolve_options

    costs = [float(build(tri, options, device).stats["sah_cost"])
             for options in (BuildOptions(method="sweep"), resolve_options("max"))]
    row["sah_ratio_default_costs"] = costs[1] / costs[0]
    same_t = np.array_equal(hits["max"]["t"], hits["sweep"]["t"])
    row["same_hits"] = bool(same_t)
    base, best = row["sweep"], row["max"]
    row["sah_ratio"] = best["sah_cost"] / base["sah_cost"]
    row["visits_ratio"] = best["visits"] / base["visits"]
    row["tests_ratio"] = best["tests"] / base["tests"]
    row["work_ratio"] = (best["visits"] + best["tests"]) / (base["visits"] + base["tests"])
    return row


def time_rounds(path: Path, rounds: int, device: Any) -> dict[str, Any]:
    """Interleaved rounds of the default build and quality=max (after one untimed each)."""
    from clbvh.service.engine import build
    from clbvh.service.engine.options import BuildOptions, resolve_options

    tri = load_mesh(path).triangles
    configs = {"default": BuildOptions(), "max": resolve_options("max")}
    samples: dict[str, list[float]] = {name: [] for name in configs}
    for options in configs.values():
        build(tri, options, device)
    for _ in range(rounds):
        for name, options in configs.items():
            start = time.perf_counter()
            build(tri, options, device)
            samples[name].append(time.perf_counter() - start)
    medians = {name: statistics.median(values) for name, values in samples.items()}
    return {"mesh": path.stem, "triangles": int(tri.shape[0]), "samples": samples,
            "medians": medians, "ratio": medians["max"] / medians["default"]}


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 5.5))
    colours = plt.get_cmap("tab20")(np.linspace(0, 1, max(len(rows), 2)))
    for row, colour in zip(rows, colours, strict=False):
        names = ("default", "sweep", "max")
        x = [row[n]["seconds"] * 1e3 for n in names]
        y = [(row[n]["sah_cost"] / row["sweep"]["sah_cost"] - 1) * 100 for n in names]
        left.plot(x, y, "-", color=colour, lw=1, label=f"{row['mesh']} ({row['triangles']:,})")
        for xi, yi, marker in zip(x, y, ("*", "s", "D"), strict=True):
            left.plot(xi, yi, marker, color=colour, ms=7)
        right.plot((row["sah_ratio"] - 1) * 100, (row["work_ratio"] - 1) * 100, "o",
                   color=colour, label=row["mesh"])
    left.plot([], [], "k*", label="default build")
    left.plot([], [], "ks", label="exact sweep")
    left.plot([], [], "kD", label="quality=max (sweep + optimiser)")
    left.set_xscale("log")
    left.set_xlabel("time, ms (build_seconds + optimize_seconds, one run)")
    left.set_ylabel("SAH cost against the exact sweep, % (C_trav = C_isect = 1)")
    left.set_title("Run time against SAH cost: the optimiser's points")
    left.grid(True, which="both", alpha=0.3)
    left.legend(fontsize=7, ncol=2)
    lim = min((r["sah_ratio"] - 1) * 100 for r in rows) * 1.1
    right.plot([lim, 0], [lim, 0], "k--", lw=0.8, label="measured = predicted")
    right.set_xlabel("SAH cost change, quality=max against the sweep, % (predicted)")
    right.set_ylabel("traversal work change, % (visits + tests per ray, measured)")
    right.set_title("Does the measured traversal fall with the SAH cost?")
    right.grid(True, alpha=0.3)
    right.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(rows: list[dict[str, Any]], timing: dict[str, Any], args: argparse.Namespace,
           elapsed: float, load: dict[str, Any], state: dict[str, Any]) -> str:
    def x(value: float) -> str:
        return f"{value:.4f}×"

    lines = []
    by_mesh = {row["mesh"]: row for row in rows}
    for mesh, target in SAH_TARGETS.items():
        if mesh in by_mesh:
            ratio = by_mesh[mesh]["sah_ratio"]
            lines.append(f"{'PASS' if ratio <= target else 'FAIL'}  {mesh}: quality=max SAH "
                         f"cost {x(ratio)} the sweep's (target <= {target}×)")
    ratio = timing["ratio"]
    lines.append(f"{'PASS' if ratio <= TIME_TARGET else 'FAIL'}  {timing['mesh']}: "
                 f"quality=max {ratio:.2f}× the default build's time, medians of "
                 f"{args.rounds} interleaved rounds "
                 f"({timing['medians']['max']:.2f} s vs {timing['medians']['default']:.2f} s; "
                 f"target <= {TIME_TARGET:g}×)")
    lines.append(f"{'PASS' if all(r['same_hits'] for r in rows) else 'FAIL'}  the optimised "
                 "trees report the same closest hits as the sweep's on every mesh")
    xs = np.array([r["sah_ratio"] - 1 for r in rows])
    ys = np.array([r["work_ratio"] - 1 for r in rows])
    vs = np.array([r["visits_ratio"] - 1 for r in rows])
    corr = float(np.corrcoef(xs, ys)[0, 1]) if len(rows) > 2 else float("nan")
    corr_visits = float(np.corrcoef(xs, vs)[0, 1]) if len(rows) > 2 else float("nan")
    slope = float(np.polyfit(xs, ys, 1)[0]) if len(rows) > 2 else float("nan")
    # Sponza's large change dominates r; the small changes of the others alone:
    small = [i for i, r in enumerate(rows) if r["mesh"] != "sponza_dabrovic"]
    corr_small = (float(np.corrcoef(xs[small], ys[small])[0, 1]) if len(small) > 2
                  else float("nan"))
    worse = sum(r["work_ratio"] > 1 for r in rows)

    table = []
    for r in rows:
        s, m = r["sweep"], r["max"]
        table.append([r["mesh"], f"{r['triangles']:,}", f"{s['sah_cost']:.4f}",
                      f"{m['sah_cost']:.4f}", f"**{r['sah_ratio']:.4f}**",
                      f"{m['passes']}", ", ".join(map(str, m["treelets"])),
                      f"{s['seconds'] * 1e3:.0f}", f"{m['optimize_seconds'] * 1e3:.0f}",
                      f"{s['visits']:.1f}", f"{m['visits']:.1f}", f"{s['tests']:.1f}",
                      f"{m['tests']:.1f}", f"{r['work_ratio']:.4f}", f"{s['max_depth']}",
                      f"{m['max_depth']}", f"{m['cost_error']:.1e}",
                      "yes" if r["same_hits"] else "NO"])
    body_sah = markdown_table(
        ["mesh", "triangles", "SAH sweep", "SAH max", "max / sweep", "passes",
         "treelets rewritten per pass", "sweep ms", "optimise ms", "visits/ray sweep",
         "visits/ray max", "tests/ray sweep", "tests/ray max", "work max / sweep",
         "depth sweep", "depth max", "float32 cost error", "same hits"], table)
    default_rows = [[r["mesh"], f"{r['default']['sah_cost'] / r['sweep']['sah_cost']:.4f}",
                     f"{r['default']['seconds'] * 1e3:.0f}", f"{r['sweep']['seconds'] * 1e3:.0f}",
                     f"{r['max']['seconds'] * 1e3:.0f}"] for r in rows]
    timing_rows = [[name, f"{timing['medians'][name]:.3f}",
                    ", ".join(f"{v:.3f}" for v in timing["samples"][name])]
                   for name in ("default", "max")]
    ratios = [r["sah_ratio"] for r in rows]
    preset = [r["sah_ratio_default_costs"] for r in rows]
    preamble = (
        f"Generated by `python bench/bench_optimize.py` on {str(load['time'])[:16]} in "
        f"{elapsed:.0f} s; code {state['commit'][:12]}"
        f"{' + uncommitted changes' if state['changed'] else ''}; {len(rows)} meshes, "
        f"{args.rays:,} rays each; 2 cores shared with other work (load average at the end "
        f"{load['load1']:.2f}).\n\n"
        "```\n" + "\n".join(lines) + "\n```\n")
    sections = [
        ("SAH cost and traversal (C_trav = C_isect = 1)",
         body_sah + "\n\n"
         f"quality=max against the sweep: median {np.median(ratios):.4f}×, best "
         f"{min(ratios):.4f}×, worst {max(ratios):.4f}×; with the default costs (c_trav = 0.5, "
         f"c_isect = 1) median {np.median(preset):.4f}×, worst {max(preset):.4f}× (per mesh in "
         "the JSON), which sets `QUALITY_WORST_OVERHEAD['max']` "
         f"(service/engine/options.py) to {max(preset) - 1:+.4f} rounded toward 0. Traversal "
         "work = node visits + triangle tests per ray of the device ray query, the same "
         "rays for both trees. "
         f"SAH change against measured work change over the meshes: Pearson r = {corr:.3f} "
         f"(node visits alone: r = {corr_visits:.3f}), least-squares slope {slope:.2f}; "
         f"without sponza_dabrovic r = {corr_small:.3f}. The measured work rose on {worse} "
         f"of {len(rows)} meshes although their SAH cost fell: below about 1 % the SAH change "
         "does not predict the closest-hit query's (ordered traversal, early exit).\n\n"
         "![optimize](optimize.png)"),
        ("Run time against SAH cost (one run each, C = 1)",
         markdown_table(["mesh", "default / sweep SAH", "default ms", "sweep ms",
                         "max ms (build + optimise)"], default_rows)),
        (f"Time: {timing['mesh']} ({timing['triangles']:,} triangles), default options",
         markdown_table(["build", "median s", "samples s"], timing_rows)
         + f"\n\nquality=max / default: **{timing['ratio']:.2f}×** (whole `engine.build` "
         "calls, statistics included)."),
    ]
    path = write_report(args.out, "clbvh optimiser benchmark", sections, preamble)
    return str(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--meshes", default=None, help="comma-separated corpus names/paths")
    parser.add_argument("--time-mesh", default="igea_loop1")
    parser.add_argument("--rays", type=int, default=20_000)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", type=Path, default=RESULTS / "optimize.md")
    args = parser.parse_args(argv)

    from clbvh.service.engine.device import default_device

    device = default_device()
    start = time.perf_counter()
    rows = []
    for path in resolve_meshes(args.meshes):
        row = measure_mesh(path, args.rays, device)
        rows.append(row)
        print(f"{row['mesh']:16s} max/sweep {row['sah_ratio']:.4f} work {row['work_ratio']:.4f}"
              f" passes {row['max']['passes']} optimise {row['max']['optimize_seconds']:.2f} s"
              f" same hits {row['same_hits']}", flush=True)
    timing = time_rounds(resolve_meshes(args.time_mesh)[0], args.rounds, device)
    print(f"time ratio {timing['ratio']:.2f}", flush=True)
    elapsed = time.perf_counter() - start
    load, state = machine_load(), git_state(["service", "kernels"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    plot(rows, args.out.with_suffix(".png"))
    report(rows, timing, args, elapsed, load, state)
    write_json(args.out.with_suffix(".json"), {"machine": load, "git": state,
                                               "elapsed": elapsed, "rays": args.rays,
                                               "rows": rows, "timing": timing})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
