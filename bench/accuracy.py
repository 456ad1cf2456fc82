"""Run time against error: what binning costs, per corpus mesh, next to the exact sweep.

For every mesh (default: the whole corpus) and every configuration, bins 2, 4, 8, 16, 32,
64, 128, 256 (``method="binned"``), ``method="sweep"`` (the exact greedy SAH) and "max"
(the sweep, then the optimiser: ``quality=max``, time = build + optimise seconds):

Bins are fixed (``adaptive_bins=False``: every node gets exactly ``bins``); the engine's
default options (``bins=16`` as a per-node maximum, ``adaptive_bins=True``) are measured as
one more point, "default".

* build time: the engine's ``stats["build_seconds"]``, best of ``--repeats`` (3) after one
  untimed build (which compiles the configuration's programs);
* error (1), the cost of binning: SAH cost (``stats["sah_cost"]``, float64) above the
  sweep's, relative;
* error (2), measured traversal work above the sweep's: mean node visits (boxes tested)
  and mean triangle tests per ray of the device ray query
  (``clbvh.service.engine.raycast.closest_hit_device``) over one fixed ray set per mesh: ``--rays``
  (20,000) rays from a sphere around the mesh (radius the box diagonal, centred on the box)
  toward uniform random points inside its box. It shows how well the SAH predicts real cost;
* error (3): the relative error of the device's float32 cost sums against the float64
  recomputation (``stats["sah_cost_relative_error"]``).

Output: the "accuracy" section of ``docs/ACCURACY.md`` (between its markers), the plots
``docs/img/accuracy_pareto.png`` (build time against cost above the sweep, one line per mesh,
each mesh's Pareto-optimal configurations filled) and ``docs/img/accuracy_sah_vs_rays.png``
(SAH excess against measured traversal-work excess), and ``--json`` with every number.
Without the sweep (``clbvh.service.engine.sweep`` missing) bins=256 stands in as the baseline,
for development only, and the section says so.

    python bench/accuracy.py [--meshes bunny,spot] [--quick] [--rays 20000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (  # bench/ is on sys.path
    REPO,
    best_of,
    git_state,
    load_mesh,
    machine_load,
    markdown_table,
    resolve_meshes,
    write_json,
)
from stress import have_sweep, replace_section

BINS = (2, 4, 8, 16, 32, 64, 128, 256)
QUICK_BINS = (4, 16, 256)
QUICK_MESHES = "suzanne,spot,bunny"
#: The stand-in baseline while the sweep is missing (development only).
FALLBACK_BINS = 256


@dataclass
class Point:
    mesh: str
    triangles: int
    config: str  # "bins=16" or "sweep"
    bins: int | None
    build_seconds: float
    build_samples: list[float]
    sah_cost: float
    cost_error: float  # stats["sah_cost_relative_error"]
    nodes: int
    max_depth: int
    visits: float  # mean node visits per ray
    tests: float  # mean triangle tests per ray
    hits: int
    cost_above: float = math.nan  # relative to the baseline
    visits_above: float = math.nan
    tests_above: float = math.nan
    work_above: float = math.nan  # c_trav·visits + c_isect·tests, relative
    pareto: bool = False


def sphere_rays(triangles: np.ndarray, count: int, seed: int = 2024
                ) -> tuple[np.ndarray, np.ndarray]:
    """float32 rays from a sphere around the mesh (radius = box diagonal) toward uniform
    random points of its box."""
    rng = np.random.default_rng(seed)
    v = triangles.reshape(-1, 3).astype(np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre, radius = 0.5 * (lo + hi), float(np.linalg.norm(hi - lo))
    u = rng.standard_normal((count, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    origins = (centre + radius * u).astype(np.float32)
    targets = rng.uniform(lo, hi, (count, 3))
    return origins, (targets - origins).astype(np.float32)


def measure(mesh_name: str, tri: np.ndarray, config: str, options: Any, repeats: int,
            rays: tuple[np.ndarray, np.ndarray], device: Any) -> Point:
    from clbvh.service.engine import build
    from clbvh.service.engine.raycast import closest_hit_device

    timing = best_of(lambda: build(tri, options, device), repeats=repeats, warmup=1,
                     seconds=lambda r: float(r.stats["build_seconds"])
                     + float(r.stats.get("optimize_seconds", 0.0)))
    result = timing.result
    assert result is not None
    hits = closest_hit_device(result, tri, rays[0], rays[1], device=device)
    stats = result.stats
    return Point(mesh=mesh_name, triangles=int(tri.shape[0]), config=config,
                 bins=options.bins if config.startswith("bins=") else None,
                 build_seconds=timing.best, build_samples=timing.samples,
                 sah_cost=float(stats["sah_cost"]),
                 cost_error=float(stats["sah_cost_relative_error"]),
                 nodes=int(stats["node_count"]), max_depth=int(stats["max_depth"]),
                 visits=float(hits["node_visits"].mean()),
                 tests=float(hits["tri_tests"].mean()),
                 hits=int(np.isfinite(hits["t"]).sum()))


def relate(points: list[Point], baseline: str, c_trav: float, c_isect: float) -> None:
    """Fill the *_above fields relative to the mesh's baseline point, and mark each mesh's
    Pareto front (no other configuration both faster and cheaper)."""
    base = next(p for p in points if p.config == baseline)
    base_work = c_trav * base.visits + c_isect * base.tests
    for p in points:
        p.cost_above = p.sah_cost / base.sah_cost - 1.0
        p.visits_above = p.visits / base.visits - 1.0
        p.tests_above = p.tests / base.tests - 1.0
        p.work_above = (c_trav * p.visits + c_isect * p.tests) / base_work - 1.0
    for p in points:
        p.pareto = not any(q is not p and q.build_seconds <= p.build_seconds
                           and q.sah_cost <= p.sah_cost
                           and (q.build_seconds < p.build_seconds or q.sah_cost < p.sah_cost)
                           for q in points)


def plot(per_mesh: dict[str, list[Point]], baseline: str, out_dir: Path, repeats: int
         ) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    colours = plt.get_cmap("tab20")(np.linspace(0, 1, 20))[::2].tolist() + \
        plt.get_cmap("tab20")(np.linspace(0, 1, 20))[1::2].tolist()
    fig, ax = plt.subplots(figsize=(12, 6.5))
    for index, (name, points) in enumerate(per_mesh.items()):
        ordered = sorted((p for p in points if p.config not in ("default", "max")),
                         key=lambda p: (p.bins is None, p.bins or 0))  # bins, then sweep
        x = [p.build_seconds * 1e3 for p in ordered]
        y = [p.cost_above * 100 for p in ordered]
        binned = [i for i, p in enumerate(ordered) if p.bins is not None]
        (line,) = ax.plot([x[i] for i in binned], [y[i] for i in binned], "-", lw=1, alpha=0.8,
                          label=f"{name} ({points[0].triangles:,})",
                          color=colours[index % len(colours)])
        for p, xi, yi in zip(ordered, x, y, strict=True):
            ax.plot(xi, yi, "o" if p.bins is not None else "s", ms=6, color=line.get_color(),
                    mfc=line.get_color() if p.pareto else "white")
            if p.bins in (2, 256):
                ax.annotate(str(p.bins), (xi, yi), fontsize=6, xytext=(3, 3),
                            textcoords="offset points", color=line.get_color())
        for p in points:
            if p.config in ("default", "max"):
                ax.plot(p.build_seconds * 1e3, p.cost_above * 100,
                        "*" if p.config == "default" else "D", ms=10 if p.config == "default"
                        else 6, color=line.get_color(),
                        mfc=line.get_color() if p.pareto else "white")
    ax.plot([], [], "ko", mfc="k", label="Pareto-optimal (per mesh)")
    ax.plot([], [], "ko", mfc="white", label="dominated")
    ax.plot([], [], "ks", mfc="white", label="exact sweep")
    ax.plot([], [], "k*", ms=10, mfc="white", label="default options (adaptive bins ≤ 16)")
    ax.plot([], [], "kD", mfc="white", label="quality=max (sweep + optimiser)")
    ax.set_xscale("log")
    ax.set_yscale("symlog", linthresh=0.1)
    top = max(p.cost_above for ps in per_mesh.values() for p in ps) * 100
    bottom = min(p.cost_above for ps in per_mesh.values() for p in ps) * 100
    ax.set_ylim(bottom=min(bottom * 1.3, -0.1), top=max(top, 1.0) * 2)
    ax.set_xlabel(f"build time, ms (best of {repeats}, stats['build_seconds'], "
                  "+ optimize_seconds for max)")
    ax.set_ylabel(f"SAH cost above {baseline}, % (linear below 0.1 %, log above)")
    ax.set_title("clbvh: build time against the cost of binning (lines: fixed bins 2 … 256)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # off the points
    fig.tight_layout()
    path = out_dir / "accuracy_pareto.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(path)

    fig, ax = plt.subplots(figsize=(7, 6))
    for index, (name, points) in enumerate(per_mesh.items()):
        pts = [p for p in points if p.config != baseline]
        ax.plot([p.cost_above * 100 for p in pts], [p.work_above * 100 for p in pts], "o",
                ms=4, label=name, color=colours[index % len(colours)])
    lim = max([abs(p.cost_above) for ps in per_mesh.values() for p in ps] + [1e-3]) * 100
    ax.plot([-lim * 0.1, lim], [-lim * 0.1, lim], "k--", lw=0.8, label="measured = predicted")
    ax.set_xlabel(f"SAH cost above {baseline}, % (predicted)")
    ax.set_ylabel(f"traversal work above {baseline}, % (0.5·visits + tests, measured)")
    ax.set_title("Does the SAH predict the ray query's work?")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path = out_dir / "accuracy_sah_vs_rays.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(path)
    return paths


def _pct(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x * 100:+.2f} %"


def section(per_mesh: dict[str, list[Point]], baseline: str, args: argparse.Namespace,
            elapsed: float, images: list[Path], out: Path,
            load: dict[str, Any] | None = None) -> str:
    all_points = [p for ps in per_mesh.values() for p in ps]
    configs = list(dict.fromkeys(p.config for p in all_points))
    lines = []
    if baseline != "sweep":
        lines += ["**Development run: `clbvh.service.engine.sweep` is missing, so bins=256 "
                  "stands in for the exact sweep. These are not the report's numbers.**", ""]
    load = load or machine_load()
    lines += [f"Generated by `python bench/accuracy.py{' --quick' if args.quick else ''}` on "
              f"{str(load['time'])[:10]} in {elapsed:.0f} s; {len(per_mesh)} meshes, "
              f"{args.rays:,} rays each, build time best of {args.repeats} "
              f"(`stats['build_seconds']`), 2 cores shared (load average at the end "
              f"{load['load1']:.2f}). Errors are relative to the {baseline} build of the same "
              "mesh: SAH cost (predicted), mean node visits and triangle tests per ray of "
              "the device closest-hit query (measured), and the float32 device cost sums "
              "against their float64 recomputation.", ""]
    # Summary over meshes, per configuration.
    rows = []
    for config in configs:
        pts = [p for p in all_points if p.config == config]
        speed = [p.build_seconds / b.build_seconds for p, b in _pairs(pts, per_mesh, baseline)]
        rows.append([config, f"{np.median(speed):.2f}",
                     _pct(float(np.median([p.cost_above for p in pts]))),
                     _pct(max(p.cost_above for p in pts)),
                     _pct(float(np.median([p.visits_above for p in pts]))),
                     _pct(float(np.median([p.tests_above for p in pts]))),
                     _pct(float(np.median([p.work_above for p in pts]))),
                     f"{max(p.cost_error for p in pts):.1e}",
                     sum(p.pareto for p in pts)])
    lines += ["Summary over the meshes (medians unless marked):", "",
              markdown_table(["config", f"time / {baseline}", "SAH above", "SAH above (max)",
                              "visits above", "tests above", "work above",
                              "float32 cost error (max)", "Pareto-optimal on"], rows), ""]
    xs = np.array([p.cost_above for p in all_points if p.config not in (baseline, "max")])
    ys = np.array([p.work_above for p in all_points if p.config not in (baseline, "max")])
    if xs.size > 2 and np.std(xs) > 0 and np.std(ys) > 0:
        corr = float(np.corrcoef(xs, ys)[0, 1])
        slope = float(np.polyfit(xs, ys, 1)[0])
        lines += [f"SAH excess against measured work excess over all binned builds: Pearson "
                  f"r = {corr:.3f}, least-squares slope {slope:.2f} (1 would mean the SAH "
                  "predicts the work excess exactly).", ""]
    for path in images:
        lines += [f"![{path.stem}]({path.relative_to(out.parent).as_posix()})", ""]
    lines += ["<details><summary>Every mesh and configuration</summary>", ""]
    detail = []
    for name, points in per_mesh.items():
        for p in points:
            detail.append([name, f"{p.triangles:,}", p.config, f"{p.build_seconds * 1e3:.1f}",
                           f"{p.sah_cost:.4f}", _pct(p.cost_above), f"{p.visits:.1f}",
                           _pct(p.visits_above), f"{p.tests:.1f}", _pct(p.tests_above),
                           f"{p.cost_error:.1e}", "yes" if p.pareto else ""])
    lines += [markdown_table(["mesh", "triangles", "config", "build ms", "SAH cost",
                              "SAH above", "visits/ray", "visits above", "tests/ray",
                              "tests above", "float32 cost error", "Pareto"], detail),
              "", "</details>"]
    return "\n".join(lines) + "\n"


def _pairs(pts: list[Point], per_mesh: dict[str, list[Point]], baseline: str
           ) -> list[tuple[Point, Point]]:
    return [(p, next(b for b in per_mesh[p.mesh] if b.config == baseline)) for p in pts]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--meshes", default=None, help="comma-separated corpus names/paths")
    parser.add_argument("--quick", action="store_true",
                        help=f"smoke run: {QUICK_MESHES}, bins {QUICK_BINS}, 1 repeat, "
                             "2,000 rays")
    parser.add_argument("--rays", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "ACCURACY.md")
    parser.add_argument("--img", type=Path, default=None,
                        help="plot folder (default: img/ next to --out)")
    parser.add_argument("--json", type=Path, default=None,
                        help="write every number here too (e.g. bench/results/accuracy.json)")
    parser.add_argument("--from-json", type=Path, default=None,
                        help="re-render the section and plots from a --json file, no builds")
    args = parser.parse_args(argv)
    if args.from_json:
        return rerender(args)
    args.rays = args.rays or (2000 if args.quick else 20_000)
    args.repeats = args.repeats or (1 if args.quick else 3)
    bins = QUICK_BINS if args.quick else BINS
    meshes = resolve_meshes(args.meshes or (QUICK_MESHES if args.quick else None))

    from clbvh.service.engine.device import default_device
    from clbvh.service.engine.options import BuildOptions

    device = default_device()
    sweep = have_sweep()
    baseline = "sweep" if sweep else f"bins={FALLBACK_BINS}"
    # Fixed bin counts (adaptive_bins off: every node gets exactly ``bins``), the engine's
    # default options (bins=16 as a per-node maximum, adaptive) for reference, the sweep.
    configs = [(f"bins={b}", BuildOptions(bins=b, adaptive_bins=False)) for b in bins]
    configs.append(("default", BuildOptions()))
    if sweep:
        configs.append(("sweep", BuildOptions(method="sweep")))
        # The optimiser after the sweep; its time is build_seconds + optimize_seconds.
        configs.append(("max", BuildOptions(method="sweep", optimize="auto")))
    elif FALLBACK_BINS not in bins:
        configs.append((baseline, BuildOptions(bins=FALLBACK_BINS, adaptive_bins=False)))
    start = time.perf_counter()
    per_mesh: dict[str, list[Point]] = {}
    for path in meshes:
        mesh = load_mesh(path)
        tri = mesh.triangles
        rays = sphere_rays(tri, args.rays)
        points = []
        for label, options in configs:
            point = measure(path.stem, tri, label, options, args.repeats, rays, device)
            points.append(point)
            print(f"{path.stem:16s} {label:9s} {point.build_seconds * 1e3:9.1f} ms "
                  f"SAH {point.sah_cost:9.4f} visits {point.visits:7.1f} "
                  f"tests {point.tests:6.1f} err {point.cost_error:.1e}", flush=True)
        relate(points, baseline, BuildOptions().c_trav, BuildOptions().c_isect)
        per_mesh[path.stem] = points
    elapsed = time.perf_counter() - start
    images = plot(per_mesh, baseline, args.img or args.out.parent / "img", args.repeats)
    load = machine_load()
    replace_section(args.out, "accuracy", section(per_mesh, baseline, args, elapsed, images,
                                                  args.out, load))
    if args.json:
        write_json(args.json, {"baseline": baseline, "machine": load,
                               "elapsed": elapsed, "rays": args.rays, "repeats": args.repeats,
                               "quick": args.quick,
                               "git": git_state(["service", "kernels"]),
                               "points": [asdict(p) for ps in per_mesh.values() for p in ps]})
    print(f"wrote the accuracy section of {args.out} and {', '.join(map(str, images))}")
    return 0


def rerender(args: argparse.Namespace) -> int:
    """The section and the plots from a ``--json`` file of an earlier run."""
    import json

    data = json.loads(args.from_json.read_text(encoding="utf-8"))
    per_mesh: dict[str, list[Point]] = {}
    for fields in data["points"]:
        # write_json stores NaN as null; bins is None for the sweep and the default.
        fields = {k: (math.nan if v is None and k != "bins" else v) for k, v in fields.items()}
        per_mesh.setdefault(fields["mesh"], []).append(Point(**fields))
    args.rays, args.repeats, args.quick = data["rays"], data["repeats"], data["quick"]
    images = plot(per_mesh, data["baseline"], args.img or args.out.parent / "img", args.repeats)
    replace_section(args.out, "accuracy", section(per_mesh, data["baseline"], args,
                                                  data["elapsed"], images, args.out,
                                                  data["machine"]))
    print(f"re-rendered the accuracy section of {args.out} from {args.from_json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
