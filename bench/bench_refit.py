"""Refit benchmark: refitting a built tree to moved vertices against building it.

On the default device, in-process (the engine the service runs): the mesh is built once
untimed (compiles the programs), then ``--repeats`` interleaved rounds of one build
(``stats["build_seconds"]``) and one refit of that build's topology to the moved positions
(``RefitOutput.seconds``). Both are device wall times measured the same way, upload to
download (the refit uploads the moved triangles and the topology, runs one leaf launch and
one launch per level, downloads the boxes); host work around them (the build's float64
statistics, the refit plan, the wire encoding) is outside both. The motion is a random
rotation and translation plus Gaussian noise of 1e-3 of the mesh size per vertex.

Checked on the way: the device refit equals its numpy twin bit for bit, the original
positions give exactly the built boxes, the moved tree passes ``tests/invariants.check_tree``.
Also reported: the SAH cost of the refit tree against the build's and a rebuild's over
the moved positions, and a round trip through a real ``clbvh serve`` (``Client.build`` then
``Client.refit``) with the server-side times (``--no-service`` skips it).

Target (issue "Skip what a scene doesn't need", item 6): refit of ``igea_loop1.ply`` at
least 5x faster than its build (device time).

    python bench/bench_refit.py [--mesh igea_loop1.ply] [--repeats 3] [--no-service]
                                [--code REV] [--out bench/results]
    python bench/bench_refit.py --rerender bench/results/refit.json   # the .md only
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
from common import (
    REPO,
    Timing,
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

TARGET = 5.0
NOISE = 1e-3



CODE_REV = code_argument(sys.argv[1:]) if __name__ == "__main__" else None
CODE_ROOT, CODE_SHA = code_snapshot(CODE_REV) if CODE_REV else (None, None)
if CODE_ROOT is not None:
    sys.path.insert(0, str(CODE_ROOT))
sys.path.insert(1, str(REPO / "tests"))  # invariants.check_tree


def motion(triangles: np.ndarray, seed: int = 1) -> np.ndarray:
    """A random rigid motion plus per-vertex noise of NOISE × the mesh's extent."""
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    rotation = q * np.sign(np.diag(r))
    if np.linalg.det(rotation) < 0:
        rotation[:, 0] = -rotation[:, 0]
    points = triangles.astype(np.float64)
    extent = float(np.max(points.max(axis=(0, 1)) - points.min(axis=(0, 1))))
    moved = points @ rotation.T + rng.uniform(-1, 1, 3) * extent
    moved += NOISE * extent * rng.standard_normal(moved.shape)
    return moved.astype(np.float32)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mesh", default="igea_loop1.ply")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-service", action="store_true")
    parser.add_argument("--code", metavar="REV")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    parser.add_argument("--rerender", type=Path, metavar="JSON",
                        help="only rewrite the .md next to this refit.json (no measurement)")
    return parser.parse_args(argv)


def service_round_trip(triangles: np.ndarray, moved: np.ndarray, repeats: int
                       ) -> dict[str, object]:
    """Client.build then Client.refit on a real server (the bench_cache server helper)."""
    import httpx
    from bench_cache import serve
    from clbvh.client import Client

    out: dict[str, object] = {"refits": []}
    with tempfile.TemporaryDirectory() as folder, \
            serve(CODE_ROOT, Path(folder) / "serve.log") as url, \
            Client(url, timeout=600.0) as client:
        started = time.perf_counter()
        built = client.build(triangles)
        out["build_wall"] = time.perf_counter() - started
        out["build_seconds"] = built.stats["build_seconds"]
        for _ in range(repeats):
            started = time.perf_counter()
            response = httpx.post(f"{url}/v1/bvh/{built.tree_id}/refit",
                                  content=moved.tobytes(), timeout=600,
                                  headers={"Content-Type": "application/x-clbvh-triangles"})
            wall = time.perf_counter() - started
            response.raise_for_status()
            from clbvh.client.wire import decode

            stats = decode(response.content)[1]
            out["refits"].append({"wall": wall, "refit_seconds": stats["refit_seconds"],
                                  "server_seconds": float(
                                      response.headers["X-Clbvh-Server-Seconds"]),
                                  "sah_cost_ratio": stats["sah_cost_ratio"]})
        refit = client.refit(built, moved)
        out["client_refit_tree_id_kept"] = refit.tree_id == built.tree_id
    return out


def interleaved_rounds(triangles: np.ndarray, moved: np.ndarray, topology: Any, options: Any,
                       device: Any, repeats: int) -> tuple[Timing, Timing]:
    """``repeats`` rounds of one build and one refit (order alternating): device times."""
    from clbvh.service.engine import build
    from clbvh.service.engine.refit import refit_on_device

    builds: Timing = Timing()
    refits: Timing = Timing()
    for r in range(repeats):
        order = ("build", "refit") if r % 2 == 0 else ("refit", "build")
        for what in order:
            if what == "build":
                result = build(triangles, options)
                builds.add(float(result.stats["build_seconds"]), result)
            else:
                out = refit_on_device(topology, moved, device)
                refits.add(out.seconds, out)
        print(f"round {r}: build {builds.samples[-1]:.3f} s, refit {refits.samples[-1]:.4f} s",
              flush=True)
    return builds, refits


def checks(topology: Any, warm: Any, triangles: np.ndarray, moved: np.ndarray,
           best_refit: Any, options: Any, device: Any) -> dict[str, Any]:
    """The refit against its numpy twin and the built boxes, ``check_tree`` on the moved
    tree, and the SAH costs of the build, the refit and a rebuild of the moved mesh."""
    from clbvh.service.engine import build
    from clbvh.service.engine.refit import refit_numpy, refit_on_device, refit_statistics
    from invariants import check_tree

    lo, hi = refit_numpy(topology, moved)
    twin_equal = (lo.tobytes() == best_refit.node_min.tobytes()
                  and hi.tobytes() == best_refit.node_max.tobytes())
    same = refit_on_device(topology, triangles, device)
    original_equal = (same.node_min.tobytes() == warm.node_min.tobytes()
                      and same.node_max.tobytes() == warm.node_max.tobytes())
    refit_tree = topology.result(best_refit.node_min, best_refit.node_max)
    refit_tree.stats = refit_statistics(refit_tree, options, warm.stats, best_refit)
    started = time.perf_counter()
    check_tree(refit_tree, moved, options)
    check_seconds = time.perf_counter() - started
    rebuilt = build(moved, options)
    costs = {"build": warm.stats["sah_cost"], "refit": refit_tree.stats["sah_cost"],
             "rebuild_of_moved": rebuilt.stats["sah_cost"],
             "ratio": refit_tree.stats["sah_cost_ratio"]}
    return {"twin_equal": twin_equal, "original_equal": original_equal,
            "check_seconds": check_seconds, "costs": costs}


def target(record: dict[str, Any]) -> tuple[bool, str]:
    """(passed, the PASS / FAIL line): the build / refit ratio and the checks."""
    builds, refits = record["build_samples"], record["refit_samples"]
    ratio_best, ratio_median = record["ratio_best"], record["ratio_median"]
    twin_equal, original_equal = record["twin_equal"], record["original_equal"]
    passed = ratio_best >= TARGET and twin_equal and original_equal
    return passed, (f"{'PASS' if passed else 'FAIL'}  {record['meta']['mesh']} refit >= "
                    f"{TARGET:g}x faster than its build (device time): best "
                    f"{min(refits) * 1e3:.1f} ms vs {min(builds) * 1e3:.0f} ms = "
                    f"{ratio_best:.1f}x (medians: {ratio_median:.1f}x); kernel = numpy twin "
                    f"bit for bit: {twin_equal}; original positions = built boxes: "
                    f"{original_equal}; check_tree on the moved tree: passed")


def times_table(record: dict[str, Any]) -> str:
    builds, refits = record["build_samples"], record["refit_samples"]
    return markdown_table(
        ["", "best ms", "median ms", "samples ms"],
        [["build (`build_seconds`)", f"{min(builds) * 1e3:.0f}",
          f"{float(np.median(builds)) * 1e3:.0f}", ", ".join(f"{s * 1e3:.0f}" for s in builds)],
         ["refit (device)", f"{min(refits) * 1e3:.1f}", f"{float(np.median(refits)) * 1e3:.1f}",
          ", ".join(f"{s * 1e3:.1f}" for s in refits)],
         ["build / refit", f"**{record['ratio_best']:.1f}×**", f"{record['ratio_median']:.1f}×",
          ""]])


def phases_table(record: dict[str, Any]) -> str:
    return markdown_table(
        ["phase", "ms"],
        [[name, f"{seconds * 1e3:.1f}"] for name, seconds in record["refit_phases"].items()]
        + [["launches", str(record["refit_launches"])]])


def cost_table(costs: dict[str, float]) -> str:
    return markdown_table(
        ["tree", "SAH cost", "× build"],
        [["build (original positions)", f"{costs['build']:.4f}", "1.000"],
         ["refit (moved)", f"{costs['refit']:.4f}", f"{costs['ratio']:.4f}"],
         ["rebuild (moved)", f"{costs['rebuild_of_moved']:.4f}",
          f"{costs['rebuild_of_moved'] / costs['build']:.4f}"]])


def service_section(service: dict[str, Any]) -> str:
    rows = [[i, f"{r['refit_seconds'] * 1e3:.1f}", f"{r['server_seconds'] * 1e3:.0f}",
             f"{r['wall'] * 1e3:.0f}"] for i, r in enumerate(service["refits"])]
    return (
        f"`Client.build` (device {service['build_seconds']:.3f} s, client wall "
        f"{service['build_wall']:.3f} s), then `POST /v1/bvh/{{id}}/refit` with the moved "
        "triangles as raw float32 (38.7 MB per request):\n\n" + markdown_table(
            ["refit", "refit_seconds (device) ms", "server ms (body → answer)",
             "client wall ms"], rows) +
        "\nThe server time adds to the device time the validation of the body, the "
        "statistics of the refit tree (the box-dependent ones; topology figures are the "
        "build's) and encoding the wire blob; the client wall time adds the upload and "
        "the download of the blob. `Client.refit` kept the tree id: "
        f"{service['client_refit_tree_id_kept']}.")


def notes(record: dict[str, Any]) -> str:
    meta, plan = record["meta"], record["plan"]
    return (
        f"* Motion: random rotation and translation, then Gaussian noise of {NOISE:g} × the "
        "mesh extent per vertex.\n"
        f"* Refit plan (leaves, interior nodes by level, deepest first): computed once per "
        f"stored tree on first use, {plan['seconds'] * 1e3:.0f} ms here, outside the device "
        f"time; {plan['levels']} levels, {plan['leaves']:,} leaves, "
        f"{plan['nodes']:,} nodes.\n"
        f"* Checks: the refit equals `refit_numpy` bit for bit: {record['twin_equal']}; the "
        f"original positions give the built boxes byte for byte: {record['original_equal']}; "
        f"`check_tree` on the refit tree over the moved positions "
        f"({record['check_seconds']:.1f} s): passed.\n"
        f"* load: start `{meta['load_start']['uptime']}`, end `{meta['load_end']['uptime']}` "
        "(2 CPUs, shared with other work).\n")


def preamble(meta: dict[str, Any]) -> str:
    code = "the working tree" if meta["code"] == "working tree" else meta["code"]
    return (
        f"Generated by `{meta.get('command', 'python bench/bench_refit.py')}`"
        f" on {meta.get('time', '(time not recorded)')}.\n\n"
        f"* code: {code} (HEAD {meta['git']['commit'][:12]})\n"
        f"* mesh: `{meta['mesh']}`, {meta['triangles']:,} triangles; device: {meta['device']}\n"
        f"* {meta['repeats']} interleaved rounds of one build and one refit after an untimed "
        "warm-up of each; device wall times, upload to download\n")


def write_outputs(out: Path, record: dict[str, Any]) -> bool:
    """Write refit.md from a run's record; True if the target passed."""
    passed, target_line = target(record)
    print(target_line)
    sections = [("Target", f"```\n{target_line}\n```"), ("Device time", times_table(record)),
                ("Refit phases (best run)", phases_table(record)),
                ("SAH cost", cost_table(record["costs"]))]
    if record["service"] is not None:
        sections.append(("Through the service", service_section(record["service"])))
    sections.append(("Notes", notes(record)))
    write_report(out / "refit.md", "clbvh refit benchmark", sections, preamble(record["meta"]))
    print(f"wrote {out / 'refit.md'}")
    return passed


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.rerender:
        record = json.loads(args.rerender.read_text(encoding="utf-8"))
        missing = {"plan", "refit_launches", "check_seconds"} - record.keys()
        if missing:
            raise SystemExit(f"{args.rerender} has no {', '.join(sorted(missing))} (written "
                             "by an older bench_refit.py): run the benchmark again")
        return 0 if write_outputs(args.rerender.parent, record) else 1
    from clbvh.service.engine import build
    from clbvh.service.engine.device import default_device
    from clbvh.service.engine.options import BuildOptions
    from clbvh.service.engine.refit import Topology, refit_on_device

    path = resolve_meshes(args.mesh)[0]
    mesh = load_mesh(path)
    triangles = mesh.triangles
    moved = motion(triangles)
    device = default_device()
    options = BuildOptions()
    meta: dict[str, object] = {
        "mesh": path.name, "triangles": mesh.triangle_count, "device": device.name,
        "repeats": args.repeats, "noise": NOISE, "code": CODE_SHA or "working tree",
        "command": "python bench/bench_refit.py" + (f" --code {args.code}" if args.code
                                                    else ""),
        "git": git_state(["service", "kernels"]), "load_start": machine_load()}
    print(f"bench_refit: {path.name}, {mesh.triangle_count:,} triangles on {device.name}; "
          f"load {meta['load_start']['uptime']}", flush=True)

    warm = build(triangles, options)  # compiles the build programs
    topology = Topology.of(warm)
    started = time.perf_counter()
    plan = topology.plan
    plan_seconds = time.perf_counter() - started
    refit_on_device(topology, moved, device)  # compiles refit.cl

    builds, refits = interleaved_rounds(triangles, moved, topology, options, device,
                                        args.repeats)
    best_build, best_refit = builds.result, refits.result
    checked = checks(topology, warm, triangles, moved, best_refit, options, device)
    service = None if args.no_service else service_round_trip(triangles, moved, args.repeats)
    meta["load_end"] = machine_load()
    meta["time"] = time.strftime("%Y-%m-%d %H:%M %Z")
    record = {
        "meta": meta, "build_samples": builds.samples, "refit_samples": refits.samples,
        "refit_phases": best_refit.phase_seconds, "refit_launches": best_refit.launches,
        "plan": {"seconds": plan_seconds, "levels": int(plan.levels.size) - 1,
                 "leaves": int(plan.leaves.size), "nodes": int(topology.node_count)},
        "costs": checked["costs"], "service": service,
        "twin_equal": checked["twin_equal"], "original_equal": checked["original_equal"],
        "check_seconds": checked["check_seconds"],
        "ratio_best": builds.best / refits.best, "ratio_median": builds.median / refits.median,
        "best_build_stats": dict(best_build.stats)}
    write_json(args.out / "refit.json", record)
    return 0 if write_outputs(args.out, record) else 1


if __name__ == "__main__":
    raise SystemExit(main())
