"""Instanced vs flattened builds of a scene of N instances of one corpus mesh.

    python bench/bench_instancing.py [--instances 1000] [--instanced bunny,spot,suzanne]
                                     [--flattened spot,suzanne] [--repeats 2]
                                     [--code REV] [--out bench/results] [--quick]

For every mesh, one GLB is made in memory (trimesh): the mesh once, placed N times on a
jittered grid with random rotations, scales (some non-uniform) and translations, the nodes
sharing the mesh. Each (mesh, mode) runs in a child process of its own, so its peak RSS is
its own; both modes read the same GLB bytes:

* ``instanced``: ``instancing.scene_instances`` (parse, validate the one mesh) then
  ``instancing.build_instanced`` (one BLAS, world boxes, the TLAS) and the "inst" blob;
* ``flattened``: ``meshio.load_triangles`` (parse, flatten every copy, validate) then
  ``engine.build`` and the bvh2 blob.

Reported per run: prepare seconds (GLB bytes → validated input, host), build seconds
(device ``build_seconds``; for instanced the sum over BLAS and TLAS) and host wall seconds
of the build call, best of ``--repeats`` after one untimed warm-up build; the bytes of the
result (the wire blob; and the node/instance arrays held), peak RSS of the child
(``ru_maxrss``) and its RSS before the scene was made (imports + warm-up), the SAH cost
(flattened: the tree's; instanced: the two-level estimate, docs/FORMAT.md).

A flattened mesh whose copies would exceed ``--max-flat`` triangles (default 20M) is not
built; its footprint is estimated from the measured bytes per triangle of the largest
flattened run, and the report says so. Results: ``<out>/instancing.json`` and
``<out>/instancing.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (  # bench/ is on sys.path (above)
    REPO,
    code_snapshot,
    git_state,
    machine_load,
    markdown_table,
    ply_triangle_count,
    resolve_meshes,
    write_json,
    write_report,
)

DEFAULT_INSTANCED = "bunny,spot,suzanne"
DEFAULT_FLATTENED = "spot,suzanne"


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _current_rss_mb() -> float:
    with open("/proc/self/statm") as handle:
        pages = int(handle.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def scene_glb(path: Path, instances: int, seed: int = 0) -> tuple[bytes, Any]:
    """The mesh once, placed ``instances`` times (shared geometry), as GLB bytes, and the
    scene's (2, 3) bounds."""
    import numpy as np
    import trimesh

    mesh = trimesh.load(path, force="mesh", process=False)
    extent = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    side = max(1, round(instances ** (1 / 3) + 0.5))
    rng = np.random.default_rng(seed)
    scene = trimesh.Scene()
    for k in range(instances):
        matrix = trimesh.transformations.random_rotation_matrix(rng.random(3))
        scale = rng.uniform(0.6, 1.4) * (rng.uniform(0.7, 1.3, 3) if k % 4 == 0 else 1.0)
        matrix[:3, :3] = matrix[:3, :3] @ np.diag(np.broadcast_to(scale, (3,)))
        cell = np.array([k % side, k // side % side, k // side // side], dtype=np.float64)
        matrix[:3, 3] = 1.5 * extent * (cell + rng.uniform(-0.2, 0.2, 3))
        if k == 0:
            scene.add_geometry(mesh, geom_name="mesh", node_name="n0", transform=matrix)
        else:
            scene.graph.update(frame_to=f"n{k}", frame_from=scene.graph.base_frame,
                               geometry="mesh", matrix=matrix)
    return scene.export(file_type="glb"), np.asarray(scene.bounds, dtype=np.float64)


def rays(bounds: Any, count: int, seed: int = 1) -> tuple[Any, Any]:
    """Rays from a sphere around the scene toward random points of its box."""
    import numpy as np

    rng = np.random.default_rng(seed)
    lo, hi = bounds
    centre, radius = 0.5 * (lo + hi), float(np.linalg.norm(hi - lo))
    unit = rng.standard_normal((count, 3))
    origins = centre + radius * unit / np.linalg.norm(unit, axis=1)[:, None]
    directions = rng.uniform(lo, hi, (count, 3)) - origins
    return origins, directions / np.linalg.norm(directions, axis=1)[:, None]


# ------------------------------------------------------------------------------ child


def child(args: argparse.Namespace) -> None:
    """One (mesh, mode) measurement; prints one JSON object on the last line."""
    if args.code_root:
        sys.path.insert(0, args.code_root)
    import numpy as np
    from clbvh.client import wire
    from clbvh.service.engine import build
    from clbvh.service.engine.options import BuildOptions
    from clbvh.service.input import scenes as instancing
    from clbvh.service.input.meshio import load_triangles

    options = BuildOptions()
    rng = np.random.default_rng(0)
    warm = (rng.random((500, 1, 3)) + 0.05 * rng.standard_normal((500, 3, 3)))
    build(warm.astype(np.float32), options)  # compile the programs, untimed
    rss_base = _current_rss_mb()

    glb, bounds = scene_glb(Path(args.mesh), args.instances)
    started = time.perf_counter()
    if args.mode == "instanced":
        prepared: Any = instancing.scene_instances(glb, "glb")
    else:
        prepared = load_triangles(glb, "glb")
    prepare = time.perf_counter() - started
    del glb

    device: list[float] = []
    wall: list[float] = []
    result: Any = None
    for _ in range(args.repeats):
        result = None  # free the previous result before the next build
        started = time.perf_counter()
        if args.mode == "instanced":
            result = instancing.build_instanced(prepared, options)
        else:
            result = build(prepared, options)
        wall.append(time.perf_counter() - started)
        device.append(float(result.stats["build_seconds"]))
    if args.mode == "instanced":
        blob = result.to_bytes()
        held = result.nbytes
        stats = result.stats
        extra = {"instances": stats["instance_count"], "blas": stats["blas_count"],
                 "triangles_total": stats["triangles_total"],
                 "triangles_stored": stats["triangles_stored"],
                 "tlas_sah_cost": stats["tlas_sah_cost"],
                 "tlas_nodes": stats["tlas_node_count"],
                 "blas_sah_cost": stats["blas"][0]["sah_cost"],
                 "blas_seconds": stats["blas_seconds"], "tlas_seconds": stats["tlas_seconds"]}
        sah = stats["sah_cost"]
        triangles = stats["triangles_stored"]
        nodes = stats["tlas_node_count"] + sum(b["node_count"] for b in stats["blas"])
    else:
        blob = wire.encode(result.arrays(), json.loads(json.dumps(result.stats, default=str)),
                           triangle_count=prepared.count)
        held = sum(a.nbytes for a in result.arrays().values())
        sah = result.stats["sah_cost"]
        triangles = prepared.count
        nodes = result.node_count
        extra = {"triangles_total": prepared.count, "triangles_stored": prepared.count}
    rss_peak = _rss_mb()  # before the ray queries (numpy copies the triangles to float64)

    origins, directions = rays(bounds, args.rays)
    started = time.perf_counter()
    if args.mode == "instanced":
        from clbvh.client import InstancedBVH

        hits = InstancedBVH.from_bytes(blob).intersect(
            origins, directions, [m.array for m in prepared.meshes])
        hit = hits["instance"] >= 0
    else:
        from clbvh.client.intersect import closest_hit

        arrays = result.arrays()
        hits = closest_hit(*(arrays[k] for k in ("node_min", "node_max", "left", "right",
                                                  "first", "count", "prim_index")),
                           prepared.array, origins, directions)
        hit = hits["prim"] >= 0
    ray_seconds = time.perf_counter() - started
    if args.hits:
        np.save(args.hits, np.where(hit, hits["t"], np.inf))
    print(json.dumps({
        "mesh": Path(args.mesh).name,
        "rays": args.rays, "ray_seconds": ray_seconds, "ray_hits": int(hit.sum()),
        "node_visits": float(hits["node_visits"].mean()),
        "tri_tests": float(hits["tri_tests"].mean()), "mode": args.mode,
        "instances": args.instances,
        "prepare_seconds": prepare, "build_seconds": min(device), "build_samples": device,
        "wall_seconds": min(wall), "wall_samples": wall, "blob_bytes": len(blob),
        "held_bytes": held, "input_bytes": triangles * 36, "nodes": nodes,
        "sah_cost": sah, "rss_base_mb": rss_base, "rss_peak_mb": rss_peak,
        "device": result.stats.get("device"), **extra,
    }))


# ------------------------------------------------------------------------------ parent


def run_child(mesh: Path, mode: str, args: argparse.Namespace, code_root: str | None
              ) -> dict[str, Any]:
    hits = Path(args.scratch) / f"{mesh.stem}-{mode}.npy"
    command = [sys.executable, str(Path(__file__).resolve()), "--child", "--mesh", str(mesh),
               "--mode", mode, "--instances", str(args.instances),
               "--repeats", str(args.repeats), "--rays", str(args.rays), "--hits", str(hits)]
    if code_root:
        command += ["--code-root", code_root]
    print(f"  {mesh.name} {mode} …", flush=True)
    done = subprocess.run(command, capture_output=True, text=True, check=False,
                          cwd=str(REPO))
    if done.returncode != 0:
        raise SystemExit(f"{mesh.name} {mode} failed ({done.returncode}):\n{done.stderr}")
    record = json.loads(done.stdout.strip().splitlines()[-1])
    record["hits_file"] = str(hits)
    return record


def compare_hits(runs: list[dict[str, Any]]) -> None:
    """Per mesh built both ways: how the same rays' hits agree (added to the instanced run)."""
    import numpy as np

    by = {(r["mesh"], r["mode"]): r for r in runs}
    for (mesh, mode), inst in by.items():
        flat = by.get((mesh, "flattened"))
        if mode != "instanced" or flat is None:
            continue
        t_inst, t_flat = np.load(inst["hits_file"]), np.load(flat["hits_file"])
        both = np.isfinite(t_inst) & np.isfinite(t_flat)
        inst["hit_mismatches"] = int((np.isfinite(t_inst) != np.isfinite(t_flat)).sum())
        inst["max_t_relative_difference"] = float(
            (np.abs(t_inst[both] - t_flat[both]) / t_flat[both]).max()) if both.any() else 0.0
    for run in runs:  # scratch files, gone after the run: not part of the record
        run.pop("hits_file", None)


def _mb(value: float) -> str:
    return f"{value / 2**20:,.1f}"


def _by_mode(data: dict[str, Any]) -> tuple[dict[tuple[str, str], dict[str, Any]], list[str]]:
    """The runs by (mesh, mode), and the meshes in run order."""
    runs = data["runs"]
    return ({(r["mesh"], r["mode"]): r for r in runs},
            list(dict.fromkeys(r["mesh"] for r in runs)))


def results_table(data: dict[str, Any]) -> str:
    """Per mesh and mode: sizes, times, memory and SAH cost."""
    by, meshes = _by_mode(data)
    rows = []
    for name in meshes:
        for mode in ("flattened", "instanced"):
            r = by.get((name, mode))
            if r is None:
                continue
            rows.append([name, mode, f"{r['triangles_total']:,}", f"{r['triangles_stored']:,}",
                         f"{r['nodes']:,}", f"{r['prepare_seconds']:.3f}",
                         f"{r['build_seconds']:.3f}", f"{r['wall_seconds']:.3f}",
                         _mb(r["blob_bytes"]), _mb(r["held_bytes"]),
                         f"{r['rss_peak_mb']:,.0f}",
                         f"{r['rss_peak_mb'] - r['rss_base_mb']:,.0f}",
                         f"{r['sah_cost']:.2f}"])
    return markdown_table(
        ["mesh", "mode", "triangles (flattened)", "triangles stored", "nodes", "prepare s",
         "build s (device)", "build s (wall)", "blob MiB", "arrays MiB", "peak RSS MiB",
         "RSS over base MiB", "SAH cost"], rows, align="ll" + "r" * 11)


def ray_table(data: dict[str, Any]) -> str:
    """Per mesh and mode: the rays' hits and traversal work, and the agreement of modes."""
    by, meshes = _by_mode(data)
    ray_rows = []
    for name in meshes:
        for mode in ("flattened", "instanced"):
            r = by.get((name, mode))
            if r is None:
                continue
            agree = "" if "hit_mismatches" not in r else (
                f"{r['hit_mismatches']} / {r['max_t_relative_difference']:.1e}")
            ray_rows.append([name, mode, f"{r['ray_hits']:,} / {r['rays']:,}",
                             f"{r['node_visits']:.1f}", f"{r['tri_tests']:.1f}",
                             f"{r['ray_seconds']:.2f}", agree])
    return markdown_table(
        ["mesh", "mode", "hits / rays", "node visits per ray", "triangle tests per ray",
         "numpy query s", "vs flattened: hit/miss differences / max t rel. difference"],
        ray_rows, align="ll" + "r" * 5)


def ratio_table(data: dict[str, Any]) -> str:
    """Flattened over instanced, for the meshes built both ways."""
    by, meshes = _by_mode(data)
    ratios = []
    for name in meshes:
        flat, inst = by.get((name, "flattened")), by.get((name, "instanced"))
        if flat and inst:
            total = [r["prepare_seconds"] + r["wall_seconds"] for r in (flat, inst)]
            rss = [r["rss_peak_mb"] - r["rss_base_mb"] for r in (flat, inst)]
            ratios.append([name, f"{flat['wall_seconds'] / inst['wall_seconds']:.1f}x",
                           f"{total[0] / total[1]:.1f}x",
                           f"{flat['blob_bytes'] / inst['blob_bytes']:.0f}x",
                           f"{rss[0] / max(rss[1], 1.0):.0f}x",
                           f"{inst['sah_cost'] / flat['sah_cost']:.2f}"])
    return markdown_table(
        ["mesh", "build wall: flat / inst", "prepare + build: flat / inst",
         "blob: flat / inst", "RSS over base: flat / inst", "SAH: inst / flat"],
        ratios) if ratios else "(no mesh ran in both modes)\n"


def skipped_notes(data: dict[str, Any]) -> list[str]:
    """One paragraph per flattened scene too large to build, with the estimate."""
    skipped = []
    for item in data["skipped"]:
        skipped.append(f"* **{item['mesh']} flattened: not built.** {item['instances']:,} "
                       f"copies are {item['triangles']:,} triangles ({item['input_gib']:.1f} "
                       f"GiB of float32 triangles alone); at the {item['per_triangle']:.0f} "
                       f"bytes of RSS per triangle measured for {item['basis']} flattened, "
                       f"the build would need about {item['estimate_gib']:.0f} GiB (this "
                       f"machine has {item['memory_gib']:.0f} GiB, shared), and at its "
                       f"{item['ns_per_triangle']:.0f} ns per triangle about "
                       f"{item['estimate_seconds']:.0f} s of build. The flattened "
                       "comparison uses the smaller meshes above instead.")
    return skipped


def method_notes(data: dict[str, Any]) -> str:
    """The command, the code, the scene, what each column measures, the load."""
    return f"""* command: `{data['command']}`
* clbvh code: {data['code']}
* device: {data['device']}; default options (`BuildOptions()`) for every build; the TLAS
  with `c_isect` = the mean cost of entering an instance (`instancing.tlas_options`)
* scene: the mesh once, {data['instances']:,} nodes sharing it, on a jittered
  {round(data['instances'] ** (1 / 3) + 0.5)}³ grid (spacing 1.5 mesh diagonals), random
  rotations, scales 0.6–1.4 (every 4th non-uniform); one GLB in memory, read by both modes
* each (mesh, mode) in its own child process, sequentially; times are the best of
  {data['repeats']} after one untimed warm-up build (programs compiled); **prepare** =
  GLB bytes → validated input (instanced: parse + one mesh; flattened: parse + every copy
  transformed + validation); **build (device)** = `stats["build_seconds"]` (instanced: all
  BLAS + TLAS); **build (wall)** = the host call (instanced includes world boxes and
  assembly)
* **blob** = the wire answer (bvh2, or the "inst" container); **arrays** = node arrays,
  prim indices and instance records held; **peak RSS** = the child's `ru_maxrss` (parse,
  build and encode included), **over base** = minus its RSS after imports and warm-up
* **SAH cost**: flattened, the tree's `sah_cost`; instanced, the two-level `sah_cost`
  (`instancing.two_level_cost`: TLAS interior nodes at `c_trav`, each instance in a TLAS
  leaf two box tests plus its BLAS's cost weighted by the chance that a ray through its
  world box enters the BLAS root), same constants and the same uniform-ray model —
  comparable (exact in that model for rotations and uniform scales, an estimate for the
  non-uniformly scaled quarter)
* **build (wall)** of a flattened mesh also holds the host work outside the device timer,
  notably the engine's float64 statistics recomputation over every node
  (`engine.finish_statistics`), so for millions of triangles it is well above the device
  time (not broken down here)
* machine load: start `{data['load_start']['uptime']}`, end `{data['load_end']['uptime']}`
  (2 cores shared with other engineers)
"""


def render(data: dict[str, Any]) -> str:
    """The report of a run (the saved JSON), as one Markdown text."""
    skipped = skipped_notes(data)
    return "\n".join([
        method_notes(data), "## Results\n", results_table(data),
        "## Flattened / instanced\n", ratio_table(data),
        "## Rays\n", ray_note(data), ray_table(data),
        *(["## Not built\n", "\n".join(skipped) + "\n"] if skipped else []),
    ])


def ray_note(data: dict[str, Any]) -> str:
    return (f"The same {data['rays']:,} rays per mesh in both modes (from a sphere around the "
            "scene toward random points of its box), through the numpy traversals: "
            "`clbvh.client.intersect.closest_hit` over the flattened tree, "
            "`InstancedBVH.intersect` (TLAS, then each entered instance's BLAS) over the "
            "decoded container. Node visits count box tests (TLAS and BLAS). This measures "
            "the work the SAH costs above predict, and checks that both modes hit the same "
            "rays at the same distances. Two cautions: these are closest-hit queries that "
            "stop early on rays that are not the SAH's uniform rays, so visits per ray need "
            "not track the SAH cost; and the numpy query time of the instanced mode is "
            "dominated by its Python loop over entered instances (one `closest_hit` call "
            "each), not by traversal work.\n\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--instances", type=int, default=1000)
    parser.add_argument("--instanced", default=DEFAULT_INSTANCED)
    parser.add_argument("--flattened", default=DEFAULT_FLATTENED)
    parser.add_argument("--max-flat", type=int, default=20_000_000)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--rays", type=int, default=1000)
    parser.add_argument("--code", default=None)
    parser.add_argument("--out", default=None)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--rerender", metavar="JSON",
                        help="rewrite the .md next to this instancing.json, no builds")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--mesh", help=argparse.SUPPRESS)
    parser.add_argument("--mode", help=argparse.SUPPRESS)
    parser.add_argument("--code-root", help=argparse.SUPPRESS)
    parser.add_argument("--hits", help=argparse.SUPPRESS)
    parser.add_argument("--scratch", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    if args.rerender:
        source = Path(args.rerender)
        data = json.loads(source.read_text())
        title = "clbvh instanced vs flattened scenes"
        report = write_report(source.with_suffix(".md"), title, [], preamble=render(data))
        print(f"rewrote {report}")
        return
    if args.quick:
        args.repeats = 1
    out = Path(args.out) if args.out else (
        Path(os.environ.get("TMPDIR", "/tmp")) / "clbvh-bench-quick" if args.quick
        else REPO / "bench" / "results")
    code_root, code = None, "the working tree (editable install)"
    if args.code:
        root, sha = code_snapshot(args.code)
        code_root, code = str(root), f"commit `{sha[:12]}` (`--code {args.code}`)"
    else:
        state = git_state(["service", "client", "kernels"])
        code = (f"working tree at `{state['commit'][:12]}`"
                + (f", {len(state['changed'])} uncommitted changes" if state["changed"] else ""))

    scratch = tempfile.TemporaryDirectory(prefix="clbvh-bench-inst-")
    args.scratch = scratch.name
    load_start = machine_load()
    runs: list[dict[str, Any]] = []
    skipped: list[dict[str, Any]] = []
    # Both lists resolved before any build, so a bad name fails at once.
    flat_paths = resolve_meshes(args.flattened) if args.flattened else []
    instanced_paths = resolve_meshes(args.instanced) if args.instanced else []
    pending_flat: list[tuple[Path, int]] = []
    for mesh in flat_paths:
        triangles = (ply_triangle_count(mesh) or 0) * args.instances
        if triangles > args.max_flat:
            pending_flat.append((mesh, triangles))
            continue
        runs.append(run_child(mesh, "flattened", args, code_root))
    for mesh in instanced_paths:
        triangles = (ply_triangle_count(mesh) or 0) * args.instances
        if triangles > args.max_flat and all(m != mesh for m, _ in pending_flat):
            pending_flat.append((mesh, triangles))
        runs.append(run_child(mesh, "instanced", args, code_root))
    compare_hits(runs)
    flat_runs = [r for r in runs if r["mode"] == "flattened"]
    if pending_flat and flat_runs:
        basis = max(flat_runs, key=lambda r: r["triangles_total"])
        per = (basis["rss_peak_mb"] - basis["rss_base_mb"]) * 2**20 / basis["triangles_total"]
        ns = basis["wall_seconds"] * 1e9 / basis["triangles_total"]
        memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
        for mesh, triangles in pending_flat:
            skipped.append({"mesh": mesh.name, "instances": args.instances,
                            "triangles": triangles, "input_gib": triangles * 36 / 2**30,
                            "per_triangle": per, "basis": basis["mesh"],
                            "estimate_gib": per * triangles / 2**30,
                            "ns_per_triangle": ns, "estimate_seconds": ns * triangles / 1e9,
                            "memory_gib": memory})
    data = {"command": "python " + " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]),
            "code": code, "instances": args.instances, "repeats": args.repeats,
            "rays": args.rays,
            "device": next((r["device"] for r in runs if r.get("device")), "?"),
            "load_start": load_start, "load_end": machine_load(), "runs": runs,
            "skipped": skipped}
    write_json(out / "instancing.json", data)
    title = "clbvh instanced vs flattened scenes" + (" (QUICK RUN)" if args.quick else "")
    report = write_report(out / "instancing.md", title, [], preamble=render(data))
    print(report.read_text())
    print(f"wrote {report} and {out / 'instancing.json'}")


if __name__ == "__main__":
    main()
