"""Wide layouts: node count, bytes and SAH cost of the bvh4/bvh8 collapses against the binary
tree, per corpus mesh, and the collapse's time.

For every corpus mesh: the default build (``BuildOptions()``, c_trav = 0.5, c_isect = 1),
its bvh2 blob, and the collapses to W = 4 and 8 (``engine/collapse.py``) with their wide
blobs: nodes, blob bytes, SAH cost (``wide_sah_cost``; the binary tree's ``sah_cost``), the
collapse's seconds (median of ``--rounds`` runs, host numpy), and over one fixed ray set
(``accuracy.sphere_rays``) the numpy traversal's boxes tested and triangle tests per ray,
the closest hits checked equal to the binary tree's.

Output: ``bench/results/wide.md`` and ``.json``.

    python bench/bench_wide.py [--meshes bunny,spot] [--rays 2000] [--rounds 3]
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


def measure(path: Path, rays: int, rounds: int) -> dict[str, Any]:
    from clbvh.client import BVH, WideBVH, wire
    from clbvh.service.engine import build
    from clbvh.service.engine.collapse import collapse
    from clbvh.service.engine.options import BuildOptions

    mesh = load_mesh(path)
    triangles = mesh.triangles
    options = BuildOptions()
    binary = build(triangles, options)
    origins, directions = sphere_rays(triangles, rays)
    hits = BVH(binary.arrays(), binary.stats).intersect(origins, directions, triangles)
    row: dict[str, Any] = {
        "mesh": path.stem, "triangles": mesh.triangle_count,
        "bvh2": {"nodes": binary.node_count,
                 "bytes": len(wire.encode(binary.arrays(), binary.stats,
                                          triangle_count=mesh.triangle_count)),
                 "sah_cost": binary.stats["sah_cost"],
                 "boxes_per_ray": float(hits["node_visits"].mean()),
                 # 1 root box, then 2 boxes per interior node entered
                 "steps_per_ray": float((np.maximum(hits["node_visits"] - 1, 0) / 2).mean()),
                 "tests_per_ray": float(hits["tri_tests"].mean())},
    }
    for width in (4, 8):
        seconds = []
        for _ in range(rounds):
            start = time.perf_counter()
            wide = collapse(binary, width, options.c_trav, options.c_isect)
            seconds.append(time.perf_counter() - start)
        blob = wire.encode_wide(wide.arrays(), {**binary.stats, **wide.stats},
                                triangle_count=mesh.triangle_count)
        got = WideBVH(wide.arrays(), wide.stats, check=False).intersect(origins, directions,
                                                                       triangles)
        row[f"bvh{width}"] = {
            "nodes": wide.node_count, "bytes": len(blob),
            "sah_cost": wide.stats["wide_sah_cost"], "depth": wide.stats["wide_depth"],
            "collapse_seconds": statistics.median(seconds),
            "boxes_per_ray": float(got["node_visits"].mean()),
            "steps_per_ray": float(got["interior_steps"].mean()),
            "tests_per_ray": float(got["tri_tests"].mean()),
            "same_t": bool(np.array_equal(got["t"], hits["t"])),
        }
    return row


def report(rows: list[dict[str, Any]], args: argparse.Namespace) -> str:
    header = ["mesh", "triangles", "bvh2 nodes", "bvh2 MB", "bvh2 SAH",
              "bvh4 nodes", "bvh4 MB", "bvh4 SAH (×bvh2)", "bvh8 nodes", "bvh8 MB",
              "bvh8 SAH (×bvh2)", "collapse s (4 / 8)", "same hits"]
    table = []
    for r in rows:
        b2, b4, b8 = r["bvh2"], r["bvh4"], r["bvh8"]
        table.append([
            r["mesh"], f"{r['triangles']:,}", f"{b2['nodes']:,}", f"{b2['bytes'] / 1e6:.2f}",
            f"{b2['sah_cost']:.3f}",
            f"{b4['nodes']:,} ({b4['nodes'] / b2['nodes']:.2f}×)",
            f"{b4['bytes'] / 1e6:.2f}",
            f"{b4['sah_cost']:.3f} ({b4['sah_cost'] / b2['sah_cost']:.3f})",
            f"{b8['nodes']:,} ({b8['nodes'] / b2['nodes']:.2f}×)",
            f"{b8['bytes'] / 1e6:.2f}",
            f"{b8['sah_cost']:.3f} ({b8['sah_cost'] / b2['sah_cost']:.3f})",
            f"{b4['collapse_seconds']:.3f} / {b8['collapse_seconds']:.3f}",
            "yes" if b4["same_t"] and b8["same_t"] else "NO"])
    layouts = ("bvh2", "bvh4", "bvh8")
    work = [["mesh", "interior nodes entered/ray (2 / 4 / 8)", "boxes tested/ray (2 / 4 / 8)",
             "triangle tests/ray (2 / 4 / 8)"]]
    for r in rows:
        work.append([r["mesh"], *(" / ".join(f"{r[k][what]:.{digits}f}" for k in layouts)
                                  for what, digits in (("steps_per_ray", 1),
                                                       ("boxes_per_ray", 1),
                                                       ("tests_per_ray", 2)))])
    sections = [
        ("Trees", markdown_table(header, table)),
        ("Traversal (numpy, the same rays)", markdown_table(work[0], work[1:])),
    ]
    preamble = (
        "Default build (c_trav = 0.5, c_isect = 1), collapsed by the SAH-optimal dynamic "
        "programme (service/engine/collapse.py). SAH: `sah_cost` of the binary tree, "
        "`wide_sah_cost` of the wide ones (c_trav per wide node entered, c_isect per "
        "triangle; docs/FORMAT.md). MB: the wire blob with its statistics. Collapse: host "
        f"numpy, median of {args.rounds} runs on a shared, noisy machine. Traversal: "
        f"{args.rays} sphere rays per mesh (`accuracy.sphere_rays`), boxes tested and "
        "triangle tests per ray of the numpy queries (`BVH.intersect`, "
        "`WideBVH.intersect`); \"same hits\": equal closest-hit distances on every ray.\n\n"
        "Regenerate: `python bench/bench_wide.py`.")
    return write_report(args.out, "clbvh wide layouts", sections, preamble).read_text()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--meshes", help="comma-separated corpus names (default: all)")
    parser.add_argument("--rays", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", type=Path, default=RESULTS / "wide.md")
    args = parser.parse_args(argv)
    rows = []
    for path in resolve_meshes(args.meshes):
        rows.append(measure(path, args.rays, args.rounds))
        print(path.stem, "done", flush=True)
    print(report(rows, args))
    write_json(args.out.with_suffix(".json"), {
        "machine": machine_load(), "git": git_state(["service", "client"]), "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
