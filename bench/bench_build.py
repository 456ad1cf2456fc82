"""Build benchmark: clbvh build time and SAH cost per bin count and the exact sweep, against
Embree 4's ``rtcCommitScene`` measured in the same run, with the issue's targets checked.

For every mesh (default: the whole corpus, see ``bench/README.md``):

* clbvh builds with bins 4, 8, 16 (the default), 32, 64 and ``method="sweep"`` (the exact
  greedy SAH), plus the default options with ``subtree_threshold=0``. Each configuration is
  built once untimed (compiles its programs and PoCL's kernel specialisations), then
  ``--repeats`` times; the figure is the best ``stats["build_seconds"]`` (device wall time
  upload → download). Embree is timed the same way (``rtcCommitScene``, default build
  quality, 2 threads, a fresh scene each time, the thread-pool start-up excluded).
  Repeats are interleaved: round r runs Embree and every configuration once, the order
  rotated by r, so that bursts of load from other processes hit all of them alike.
* SAH cost (``stats["sah_cost"]``, float64 host recompute) and its ratio to the exact sweep.
  While ``service/sweep.py`` does not exist (or fails on a mesh) the sweep column is "n/a",
  bins=256 is built instead and every ratio is relative to it, labelled as such.
* The exact sweep against its float64 twin (``service.twin.build_twin``), for meshes of at
  most ``--twin-max`` triangles (the twin takes ~30 µs per node).

Outputs in ``--out``: ``build.md`` (tables and PASS/FAIL lines), ``build.png``, ``build.json``.

    python bench/bench_build.py [--meshes a.ply,b.ply] [--quick] [--out bench/results]
                                [--code REV]

``--code REV`` benchmarks the clbvh code of a git revision (``git archive`` into a temp
folder, imported instead of the working tree), so that edits in progress in the shared
working tree neither change nor break a run; without it the installed (working tree) code runs.

``--base REV`` adds the default options built by the code of git revision REV ("before"),
in a worker process of its own (``--code REV --serve``, a ``git archive`` snapshot) that the
run asks for one build at a time inside the same interleaved rounds, so before and after
share the machine's load; the report then has a before/after table with the phases.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (  # bench/ is on sys.path (above)
    REPO,
    Mesh,
    Timing,
    code_argument,
    code_snapshot,
    corpus_dir,
    git_state,
    load_mesh,
    machine_load,
    markdown_table,
    ply_triangle_count,
    resolve_meshes,
    write_json,
    write_report,
)

CODE_REV = code_argument(sys.argv[1:]) if __name__ == "__main__" else None
CODE_SHA: str | None = None
if CODE_REV:
    _code_root, CODE_SHA = code_snapshot(CODE_REV)
    sys.path.insert(0, str(_code_root))

# clbvh is imported only now, from the snapshot when --code is given.
from clbvh.service.engine import build  # noqa: E402
from clbvh.service.engine.options import BuildOptions  # noqa: E402

BIN_COUNTS = (4, 8, 16, 32, 64)
#: Stands in for the exact sweep while ``method="sweep"`` is unavailable.
FALLBACK_BINS = 256
DEFAULT = BuildOptions()

TIME_TARGET_MESH = "igea_loop1.ply"
TIME_TARGET = 1.3  # default build_seconds <= 1.3x Embree's commit (medians of the rounds)
COST_TARGET = 1.02  # default SAH cost <= 1.02x the exact sweep's ...
COST_TARGET_BY_MESH = {"sponza_dabrovic.ply": 1.04}  # ... 1.04x on sponza
TWIN_TOLERANCE = 1e-3  # exact sweep within 0.1% of the float64 twin
THRESHOLD_SPEEDUP = 1.5  # default >= 1.5x faster than subtree_threshold=0 ...
THRESHOLD_COST_TOLERANCE = 5e-3  # ... at equal cost within 0.5%
LEVEL_FLOOR_TARGET = 3.0  # each breadth-first level within 3x of its streaming floor
#: Bytes a level must move per primitive of the nodes it splits: the partition reads index
#: and corners and writes them (2 x 36), and the children's bins it fills as it goes, written
#: once and read once by the next level (per chunk of 1024 primitives 2 slots of 3 x 16
#: records of 64 bytes: 12 per primitive, more for nodes of fewer primitives).
LEVEL_BYTES_PER_PRIMITIVE = 2 * 36 + 12
#: The first level also bins the root itself (bin_chunks reads the two float4 corners).
ROOT_LEVEL_EXTRA_BYTES = 32

PHASES = ("upload", "bounds", "levels", "subtrees", "download")
QUICK_MAX_TRIANGLES = 100_000


# --------------------------------------------------------------------------- configurations


@dataclass(frozen=True)
class Config:
    key: str
    options: BuildOptions


def bins_key(bins: int) -> str:
    return f"bins={bins}"


SWEEP = Config("sweep", DEFAULT.replace(method="sweep"))
FALLBACK = Config(bins_key(FALLBACK_BINS), DEFAULT.replace(bins=FALLBACK_BINS))
LEVELS_ONLY = Config("subtree_threshold=0", DEFAULT.replace(subtree_threshold=0))
DEFAULT_KEY = bins_key(DEFAULT.bins)
#: The default options built by the ``--base`` revision.
BASE_KEY = "before"
#: The code under test in a worker process like the base's, for the before/after table: a
#: build in this process shares it with Embree's threads, which the worker does not.
AFTER_KEY = "after"


def base_configs() -> list[Config]:
    return [Config(bins_key(b), DEFAULT.replace(bins=b)) for b in BIN_COUNTS]


@dataclass
class Outcome:
    """One configuration on one mesh: timing of ``build_seconds``, stats of the best run."""

    config: Config
    timing: Timing[dict[str, Any]] = field(default_factory=Timing)
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None and bool(self.timing.samples)

    @property
    def stats(self) -> dict[str, Any]:
        return self.timing.result or {}

    @property
    def cost(self) -> float:
        return float(self.stats.get("sah_cost", math.nan)) if self.ok else math.nan

    def to_dict(self) -> dict[str, object]:
        return {"options": self.config.options.to_dict(), "error": self.error,
                "build_seconds": self.timing.to_dict(), "stats": self.stats}


def run_build(triangles: Any, config: Config) -> tuple[float, dict[str, Any]]:
    result = build(triangles, config.options)
    stats = dict(result.stats)
    return float(stats["build_seconds"]), stats


def embree_once(mesh: Mesh) -> float:
    """One ``rtcCommitScene`` on a warm device (the first commit pays the thread pool)."""
    from embree_ctypes import embree_build_seconds

    return min(embree_build_seconds(mesh.vertices, mesh.faces, repeats=2, threads=2)[1:])


# --------------------------------------------------------------------------- one mesh


def log(message: str) -> None:
    print(message, flush=True)


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


class BaseWorker:
    """The "before" code in a worker process: ``bench_build.py --code REV --serve`` builds
    one mesh with the default options per request (a JSON line: mesh path) and answers a
    JSON line (build_seconds and the statistics)."""

    def __init__(self, rev: str | None) -> None:
        """``rev``: a git revision, or None for the working tree."""
        import subprocess

        self.rev = rev
        code = ["--code", rev] if rev else []
        self.process = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), *code, "--serve"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        hello = self.process.stdout.readline()  # type: ignore[union-attr]
        self.sha = json.loads(hello)["sha"]

    def build(self, path: Path) -> tuple[float, dict[str, Any]]:
        self.process.stdin.write(json.dumps({"mesh": str(path)}) + "\n")  # type: ignore[union-attr]
        answer = json.loads(self.process.stdout.readline())  # type: ignore[union-attr]
        if "error" in answer:
            raise RuntimeError(answer["error"])
        return float(answer["build_seconds"]), answer["stats"]

    def close(self) -> None:
        self.process.stdin.close()  # type: ignore[union-attr]
        self.process.wait(timeout=60)


def serve() -> int:
    """The worker side of :class:`BaseWorker` (stdin/stdout JSON lines)."""
    print(json.dumps({"sha": CODE_SHA}), flush=True)
    loaded: dict[str, Any] = {}
    for line in sys.stdin:
        path = json.loads(line)["mesh"]
        try:
            if path not in loaded:
                loaded.clear()
                loaded[path] = load_mesh(Path(path)).triangles
            seconds, stats = run_build(loaded[path], Config(DEFAULT_KEY, DEFAULT))
            keep = {k: stats[k] for k in ("build_seconds", "phase_seconds", "levels",
                                          "small_subtrees", "sah_cost") if k in stats}
            print(json.dumps({"build_seconds": seconds, "stats": keep}), flush=True)
        except Exception as exc:
            print(json.dumps({"error": _error_text(exc)}), flush=True)
    return 0


def bench_mesh(path: Path, repeats: int, twin_max: int,
               base: BaseWorker | None = None,
               after: BaseWorker | None = None) -> dict[str, Any]:
    load_before = machine_load()
    mesh = load_mesh(path)
    triangles = mesh.triangles
    log(f"\n== {mesh.name}: {mesh.triangle_count:,} triangles "
        f"(load {load_before['load1']:.2f})")

    outcomes: dict[str, Outcome] = {}
    sweep_note = ""
    # Warm-up: one untimed build per configuration (program compile, PoCL specialisations).
    for config in [*base_configs(), SWEEP, LEVELS_ONLY]:
        outcome = Outcome(config)
        try:
            run_build(triangles, config)
        except ImportError as exc:  # service/sweep.py not there (yet)
            outcome.error = f"not available ({_error_text(exc)})"
        except Exception as exc:
            outcome.error = _error_text(exc)
            log(traceback.format_exc())
        outcomes[config.key] = outcome
        log(f"  warm-up {config.key}: {'ok' if outcome.error is None else outcome.error}")
    if outcomes[SWEEP.key].error is not None:
        sweep_note = outcomes[SWEEP.key].error or ""
        fallback = Outcome(FALLBACK)
        try:
            run_build(triangles, FALLBACK)
        except Exception as exc:
            fallback.error = _error_text(exc)
        outcomes[FALLBACK.key] = fallback
    embree_once(mesh)  # warm-up: library load, first allocation

    embree: Timing[None] = Timing()
    live = [o for o in outcomes.values() if o.error is None]
    items: list[tuple[str, Callable[[], None]]] = [
        ("Embree", lambda: embree.add(embree_once(mesh)))]
    workers = {key: (worker, Outcome(Config(key, DEFAULT)))
               for key, worker in ((BASE_KEY, base), (AFTER_KEY, after)) if worker is not None}
    for key, (worker, outcome) in workers.items():
        try:
            worker.build(path)  # warm-up
        except Exception as exc:
            outcome.error = _error_text(exc)

        def measure_worker(worker: BaseWorker = worker, outcome: Outcome = outcome) -> None:
            if outcome.error is None:
                outcome.timing.add(*worker.build(path))
        items.append((key, measure_worker))
    for outcome in live:
        def measure(outcome: Outcome = outcome) -> None:
            if outcome.error is not None:
                return
            try:
                seconds, stats = run_build(triangles, outcome.config)
            except Exception as exc:
                outcome.error = _error_text(exc)
                return
            outcome.timing.add(seconds, stats)
        items.append((outcome.config.key, measure))
    for r in range(repeats):
        shift = r % len(items)
        for _, action in items[shift:] + items[:shift]:
            action()
        log(f"  round {r + 1}/{repeats}: Embree {embree.samples[-1] * 1e3:.1f} ms, "
            + ", ".join(f"{o.config.key} {o.timing.samples[-1] * 1e3:.1f}"
                        for o in [*live, *(w[1] for w in workers.values())] if o.ok)
            + " ms")
    for key, (_, outcome) in workers.items():
        outcomes[key] = outcome

    floors = level_floors(triangles) if mesh.name == TIME_TARGET_MESH else None
    sweep = outcomes[SWEEP.key]
    reference = SWEEP.key if sweep.ok else FALLBACK.key
    twin: dict[str, Any] | None = None
    if mesh.triangle_count <= twin_max:
        twin = twin_check(triangles, sweep)
    load_after = machine_load()
    return {
        "name": mesh.name, "path": str(path), "triangles": mesh.triangle_count,
        "vertices": int(mesh.vertices.shape[0]), "reference": reference,
        "sweep_note": sweep_note, "embree_seconds": embree.to_dict(),
        "runs": {key: o.to_dict() for key, o in outcomes.items()},
        "twin": twin, "load_before": load_before, "load_after": load_after,
        "level_floors": floors,
    }


def memory_bandwidth(nbytes: int = 256 << 20, threads: int = 2) -> float:
    """Bytes per second a copy moves (read + write) on ``threads`` threads, best of 3."""
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np

    src = np.ones(nbytes // 8, np.float64)
    dst = np.empty_like(src)
    parts = np.array_split(np.arange(src.size), threads)
    spans = [(int(p[0]), int(p[-1]) + 1) for p in parts]
    best = math.inf
    with ThreadPoolExecutor(threads) as pool:
        for _ in range(4):
            start = time.perf_counter()
            list(pool.map(lambda span: np.copyto(dst[span[0]:span[1]], src[span[0]:span[1]]),
                          spans))
            best = min(best, time.perf_counter() - start)
    return 2 * src.nbytes / best


def level_floors(triangles: Any) -> dict[str, Any]:
    """Per depth of the level loop, the primitives of the nodes it splits there (interior
    nodes above the subtree threshold) and the streaming floor of moving them once."""
    import numpy as np

    result = build(triangles, DEFAULT)
    depth, left = result.depth, result.left
    # An interior node's count is 0 in the output: its primitives are its leaves', summed
    # up from the deepest level.
    sizes = np.where(left < 0, result.count, 0).astype(np.int64)
    for d in range(int(depth.max()), -1, -1):
        inner = np.flatnonzero((depth == d) & (left >= 0))
        sizes[inner] = sizes[left[inner]] + sizes[left[inner] + 1]
    split = (left >= 0) & (sizes > DEFAULT.subtree_threshold)
    per_depth = np.bincount(depth[split], weights=sizes[split]).astype(np.int64)
    bandwidth = memory_bandwidth()
    return {"primitives": per_depth.tolist(), "bandwidth": bandwidth,
            "floor_seconds": [int(p) * (LEVEL_BYTES_PER_PRIMITIVE
                                        + (ROOT_LEVEL_EXTRA_BYTES if d == 0 else 0)) / bandwidth
                              for d, p in enumerate(per_depth)]}


def twin_check(triangles: Any, sweep: Outcome) -> dict[str, Any]:
    """Exact sweep on the device vs its float64 twin (the twin runs even without the
    device sweep: its cost is shown as information)."""
    from clbvh.service.engine.twin import build_twin

    start = time.perf_counter()
    result = build_twin(triangles, BuildOptions(method="sweep"))
    seconds = time.perf_counter() - start
    twin_cost = float(result.stats["sah_cost"])
    device_cost = sweep.cost
    rel = abs(device_cost - twin_cost) / twin_cost if sweep.ok and twin_cost > 0 else math.nan
    log(f"  twin sweep: cost {twin_cost:.6g} ({seconds:.1f} s), device sweep "
        f"{device_cost:.6g}, relative difference {rel:.2e}")
    return {"twin_cost": twin_cost, "twin_seconds": seconds, "device_cost": device_cost,
            "relative_difference": rel}


# --------------------------------------------------------------------------- derived figures


def run(mesh: dict[str, Any], key: str) -> dict[str, Any] | None:
    entry = mesh["runs"].get(key)
    if entry is None or entry["error"] is not None or not entry["build_seconds"]["samples"]:
        return None
    return entry


def best_seconds(mesh: dict[str, Any], key: str) -> float:
    entry = run(mesh, key)
    return float(entry["build_seconds"]["best"]) if entry else math.nan


def cost(mesh: dict[str, Any], key: str) -> float:
    entry = run(mesh, key)
    return float(entry["stats"]["sah_cost"]) if entry else math.nan


def cost_ratio(mesh: dict[str, Any], key: str) -> float:
    return cost(mesh, key) / cost(mesh, mesh["reference"])


def embree_best(mesh: dict[str, Any]) -> float:
    return float(mesh["embree_seconds"]["best"])


def median_seconds(mesh: dict[str, Any], key: str) -> float:
    entry = run(mesh, key)
    return float(entry["build_seconds"]["median"]) if entry else math.nan


def cost_limit(name: str) -> float:
    return COST_TARGET_BY_MESH.get(name, COST_TARGET)


def phase_seconds(stats: dict[str, Any]) -> dict[str, float]:
    phases = stats.get("phase_seconds", {})
    out = {}
    for name in PHASES:
        value = phases.get(name, math.nan)
        out[name] = float(sum(value)) if isinstance(value, list) else float(value)
    out["other"] = float(stats["build_seconds"]) - sum(out[name] for name in PHASES)
    return out


def fmt_ms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "n/a"
    ms = seconds * 1e3
    return f"{ms:.0f}" if ms >= 100 else f"{ms:.1f}" if ms >= 1 else f"{ms:.2f}"


def fmt(value: float, spec: str) -> str:
    return format(value, spec) if math.isfinite(value) else "n/a"


# --------------------------------------------------------------------------- targets


@dataclass
class Check:
    status: str  # PASS | FAIL | N/A
    target: str
    detail: str

    def line(self) -> str:
        return f"{self.status:<5} {self.target}: {self.detail}"


def verdict(ok: bool, provisional: bool = False) -> str:
    status = "PASS" if ok else "FAIL"
    return f"{status}*" if provisional else status


def isolated_key(mesh: dict[str, Any]) -> str:
    """The default build measured in a worker process of its own (``AFTER_KEY``, with
    ``--base``), else in this one: a launch-bound phase (a tiny level) measured beside
    Embree's idle threads takes several times its real latency."""
    return AFTER_KEY if run(mesh, AFTER_KEY) else DEFAULT_KEY


def check_targets(meshes: list[dict[str, Any]]) -> list[Check]:
    checks: list[Check] = []
    by_name = {m["name"]: m for m in meshes}

    # 1. Build time on igea_loop1, default options, vs Embree in the same run.
    target = (f"{TIME_TARGET_MESH} default build_seconds <= {TIME_TARGET:g}x Embree commit"
              " (clbvh in a worker process of its own with --base)")
    mesh = by_name.get(TIME_TARGET_MESH)
    if mesh is None or not math.isfinite(best_seconds(mesh, DEFAULT_KEY)):
        checks.append(Check("N/A", target, "mesh not in this run" if mesh is None
                            else "default build failed"))
    else:
        clbvh_s = median_seconds(mesh, isolated_key(mesh))
        embree_s = float(mesh["embree_seconds"]["median"])
        ratio = clbvh_s / embree_s
        checks.append(Check(verdict(ratio <= TIME_TARGET), target,
                            f"medians {clbvh_s:.3f} s vs Embree {embree_s:.3f} s = {ratio:.2f}x"))

    # 2. SAH cost of the default options vs the exact sweep, every mesh.
    for mesh in meshes:
        limit = cost_limit(mesh["name"])
        target = f"{mesh['name']} default SAH cost <= {limit:g}x exact sweep"
        ratio = cost_ratio(mesh, DEFAULT_KEY)
        provisional = mesh["reference"] != SWEEP.key
        if not math.isfinite(ratio):
            checks.append(Check("N/A", target, "no cost (a build failed)"))
            continue
        detail = f"{ratio:.4f}x"
        if provisional:
            detail += (f" of bins={FALLBACK_BINS} (sweep n/a; PROVISIONAL: the exact sweep is"
                       " usually cheaper, so the true ratio is usually higher)")
        checks.append(Check(verdict(ratio <= limit, provisional), target, detail))

    # 3. Exact sweep vs its float64 twin.
    for mesh in meshes:
        target = f"{mesh['name']} exact sweep within {TWIN_TOLERANCE:.1%} of its float64 twin"
        twin = mesh["twin"]
        if twin is None:
            continue  # too large for the twin: listed in the report
        rel = twin["relative_difference"]
        if not math.isfinite(rel):
            checks.append(Check("N/A", target, f"device sweep n/a ({mesh['sweep_note']})"))
        else:
            checks.append(Check(verdict(rel <= TWIN_TOLERANCE), target,
                                f"relative difference {rel:.2e}"))

    # Each breadth-first level against its streaming floor, on igea_loop1.
    target = (f"{TIME_TARGET_MESH} every breadth-first level <= {LEVEL_FLOOR_TARGET:g}x its "
              "streaming floor")
    rows = level_floor_rows(by_name[TIME_TARGET_MESH]) if TIME_TARGET_MESH in by_name else []
    if rows:
        worst = max(rows, key=lambda r: r[3] / r[2])
        checks.append(Check(verdict(all(t / f <= LEVEL_FLOOR_TARGET for _, _, f, t in rows)),
                            target, f"worst depth {worst[0]}: {worst[3] / worst[2]:.1f}x "
                            f"({fmt_ms(worst[3])} vs {fmt_ms(worst[2])} ms)"))
    else:
        checks.append(Check("N/A", target, "mesh not in this run"))

    # 4. Small-subtree kernel vs level by level, on igea_loop1.
    target = (f"{TIME_TARGET_MESH} default >= {THRESHOLD_SPEEDUP:g}x faster than "
              f"subtree_threshold=0 at SAH cost within {THRESHOLD_COST_TOLERANCE:.1%}")
    mesh = by_name.get(TIME_TARGET_MESH)
    if mesh is None:
        checks.append(Check("N/A", target, "mesh not in this run"))
    else:
        t_default, t_levels = best_seconds(mesh, DEFAULT_KEY), best_seconds(mesh, LEVELS_ONLY.key)
        c_default, c_levels = cost(mesh, DEFAULT_KEY), cost(mesh, LEVELS_ONLY.key)
        speedup = t_levels / t_default
        cost_diff = abs(c_default - c_levels) / c_levels
        if not (math.isfinite(speedup) and math.isfinite(cost_diff)):
            checks.append(Check("N/A", target, "a build failed"))
        else:
            ok = speedup >= THRESHOLD_SPEEDUP and cost_diff <= THRESHOLD_COST_TOLERANCE
            checks.append(Check(verdict(ok), target,
                                f"{t_levels:.3f} s / {t_default:.3f} s = {speedup:.2f}x, "
                                f"cost difference {cost_diff:.3%}"))
    return checks


# --------------------------------------------------------------------------- report


def reference_label(meshes: list[dict[str, Any]]) -> str:
    refs = {m["reference"] for m in meshes}
    if refs == {SWEEP.key}:
        return "the exact sweep"
    if refs == {FALLBACK.key}:
        return f"**bins={FALLBACK_BINS} (the exact sweep is n/a in this run)**"
    return f"the exact sweep, or **bins={FALLBACK_BINS} where marked † (sweep n/a)**"


def time_table(meshes: list[dict[str, Any]]) -> str:
    header = ["mesh", "triangles", "Embree ms", *(
        f"bins={b}" + (" (default)" if b == DEFAULT.bins else "") for b in BIN_COUNTS), "sweep"]
    rows = []
    for m in meshes:
        e = embree_best(m)
        cells = []
        for key in [*(bins_key(b) for b in BIN_COUNTS), SWEEP.key]:
            s = best_seconds(m, key)
            cells.append(f"{fmt_ms(s)} ({s / e:.1f}×)" if math.isfinite(s) else "n/a")
        rows.append([m["name"], f"{m['triangles']:,}", fmt_ms(e), *cells])
    return markdown_table(header, rows)


def cost_table(meshes: list[dict[str, Any]]) -> str:
    header = ["mesh", "reference", "reference SAH cost",
              *(f"bins={b}" for b in BIN_COUNTS), "limit"]
    rows = []
    for m in meshes:
        fallback = m["reference"] != SWEEP.key
        ref = f"bins={FALLBACK_BINS} †" if fallback else "sweep"
        limit = cost_limit(m["name"])
        cells = []
        for b in BIN_COUNTS:
            ratio = cost_ratio(m, bins_key(b))
            text = fmt(ratio, ".4f")
            cells.append(f"**{text}**" if math.isfinite(ratio) and ratio > limit else text)
        rows.append([m["name"], ref, fmt(cost(m, m["reference"]), ".5g"), *cells, f"{limit:g}"])
    return markdown_table(header, rows)


def phase_table(meshes: list[dict[str, Any]]) -> str:
    header = ["mesh", "build ms", *PHASES, "not in a phase", "level count", "small subtrees"]
    rows = []
    for m in meshes:
        entry = run(m, DEFAULT_KEY)
        if entry is None:
            continue
        stats = entry["stats"]
        total = float(stats["build_seconds"])
        phases = phase_seconds(stats)
        cells = [f"{fmt_ms(phases[p])} ({phases[p] / total:.0%})" for p in [*PHASES, "other"]]
        rows.append([m["name"], fmt_ms(total), *cells, stats.get("levels", ""),
                     f"{stats.get('small_subtrees', 0):,}"])
    return markdown_table(header, rows)


def before_after(meta: dict[str, Any], meshes: list[dict[str, Any]]) -> str:
    """The default options: the ``--base`` revision against the code under test, medians
    of the same interleaved rounds, and the phases of each one's fastest build."""
    header = ["mesh", "before ms", "after ms", "after / before", "Embree ms",
              "before / Embree", "after / Embree",
              *(f"{p} before → after" for p in [*PHASES, "other"])]
    rows = []
    for m in meshes:
        after = AFTER_KEY if run(m, AFTER_KEY) else DEFAULT_KEY
        b, a = median_seconds(m, BASE_KEY), median_seconds(m, after)
        e = float(m["embree_seconds"]["median"])
        cells = []
        if run(m, BASE_KEY) and run(m, after):
            pb = phase_seconds(run(m, BASE_KEY)["stats"])
            pa = phase_seconds(run(m, after)["stats"])
            cells = [f"{fmt_ms(pb[p])} → {fmt_ms(pa[p])}" for p in [*PHASES, "other"]]
        rows.append([m["name"], fmt_ms(b), fmt_ms(a), fmt(a / b, ".2f") + "×", fmt_ms(e),
                     fmt(b / e, ".2f") + "×", fmt(a / e, ".2f") + "×", *cells])
    base = meta["base"]
    return (f"Default options, before = commit `{base['sha'][:12]}` (`--base {base['rev']}`, a "
            "git archive snapshot in a worker process asked for one build at a time inside "
            "the same interleaved rounds), after = the code under test in a worker process of "
            "its own, asked the same way (so neither shares its process with Embree's "
            "threads). Times are medians of the rounds; phases (ms) are those of each one's "
            "fastest build.\n\n"
            + markdown_table(header, rows))


def level_floor_rows(mesh: dict[str, Any]) -> list[tuple[int, int, float, float]]:
    """(depth, primitives split, floor s, measured s) per level of the fastest default
    build; a level's kernels are timed in the next level's clock (see the notes)."""
    floors, entry = mesh.get("level_floors"), run(mesh, isolated_key(mesh))
    if not floors or entry is None:
        return []
    times = entry["stats"].get("phase_seconds", {}).get("levels", [])
    rows = []
    for d, (prims, floor) in enumerate(zip(floors["primitives"], floors["floor_seconds"],
                                           strict=True)):
        if prims and d + 1 < len(times):
            rows.append((d, prims, floor, float(times[d + 1])))
    return rows


def level_floor_table(meshes: list[dict[str, Any]]) -> str:
    mesh = next((m for m in meshes if m["name"] == TIME_TARGET_MESH), None)
    rows = level_floor_rows(mesh) if mesh else []
    if not rows:
        return f"{TIME_TARGET_MESH} not in this run.\n"
    bandwidth = mesh["level_floors"]["bandwidth"]
    return (f"{TIME_TARGET_MESH}, default options: each level's streaming floor is the "
            f"primitives of the nodes it splits × {LEVEL_BYTES_PER_PRIMITIVE} bytes (the "
            "partition reads and writes index and corners, and writes the children's bins, "
            "which the next level reads; the first level "
            f"{ROOT_LEVEL_EXTRA_BYTES} more: it bins the root) "
            f"at {bandwidth / 1e9:.1f} GB/s (a two-thread numpy copy, read + write, best of "
            "4, measured in this run); measured = the level's kernels in the fastest default "
            "build (timed in the next level's clock), in a worker process of its own when the "
            "run has one (`--base`).\n\n"
            + markdown_table(["depth", "primitives split", "floor ms", "measured ms",
                              "measured / floor"],
                             [[d, f"{p:,}", fmt_ms(f), fmt_ms(t), f"{t / f:.1f}×"]
                              for d, p, f, t in rows]))


def threshold_table(meshes: list[dict[str, Any]]) -> str:
    header = ["mesh", "default ms", "subtree_threshold=0 ms", "speed-up of default",
              "default SAH cost", "threshold=0 SAH cost", "cost difference"]
    rows = []
    for m in meshes:
        t_d, t_0 = best_seconds(m, DEFAULT_KEY), best_seconds(m, LEVELS_ONLY.key)
        c_d, c_0 = cost(m, DEFAULT_KEY), cost(m, LEVELS_ONLY.key)
        rows.append([m["name"], fmt_ms(t_d), fmt_ms(t_0), fmt(t_0 / t_d, ".2f") + "×",
                     fmt(c_d, ".6g"), fmt(c_0, ".6g"), fmt((c_d - c_0) / c_0 * 100, "+.3f") + "%"])
    return markdown_table(header, rows)


def level_lines(meshes: list[dict[str, Any]]) -> str:
    """Per-level times (ms) on the time-target mesh (or the largest mesh of the run)."""
    if not meshes:
        return ""
    mesh = next((m for m in meshes if m["name"] == TIME_TARGET_MESH),
                max(meshes, key=lambda m: m["triangles"]))
    lines = [f"Per-level times on {mesh['name']}, ms (level 0 first; each includes the "
             "previous level's kernels, see the notes above):", ""]
    for key in (DEFAULT_KEY, LEVELS_ONLY.key, SWEEP.key):
        entry = run(mesh, key)
        if entry is None:
            continue
        levels = entry["stats"].get("phase_seconds", {}).get("levels", [])
        lines.append(f"* {key}: " + " ".join(fmt_ms(t) for t in levels))
    return "\n".join(lines) + "\n"


def twin_table(meshes: list[dict[str, Any]]) -> str:
    header = ["mesh", "triangles", "device sweep SAH cost", "float64 twin SAH cost",
              "relative difference", "twin seconds", f"default (bins={DEFAULT.bins}) / twin"]
    rows = []
    for m in meshes:
        t = m["twin"]
        if t is None:
            continue
        rows.append([m["name"], f"{m['triangles']:,}", fmt(t["device_cost"], ".6g"),
                     fmt(t["twin_cost"], ".6g"), fmt(t["relative_difference"], ".2e"),
                     f"{t['twin_seconds']:.1f}", fmt(cost(m, DEFAULT_KEY) / t["twin_cost"], ".4f")])
    return markdown_table(header, rows)


def load_summary(meta: dict[str, Any], meshes: list[dict[str, Any]]) -> str:
    loads = [m[k]["load1"] for m in meshes for k in ("load_before", "load_after")]
    lines = [f"* start: `{meta['load_start']['uptime']}`",
             f"* end:   `{meta['load_end']['uptime']}`"]
    if loads:
        lines.append(f"* 1-minute load average sampled before/after each mesh: "
                     f"min {min(loads):.2f}, max {max(loads):.2f} on {meta['load_start']['cpus']} "
                     "CPUs (this benchmark itself keeps about 2 busy while it builds)")
    return "\n".join(lines) + "\n"


def code_line(meta: dict[str, Any]) -> str:
    code, git = meta["code"], meta["git"]
    if code["sha"]:
        return (f"* clbvh code: commit `{code['sha'][:12]}` (`--code {code['rev']}`, extracted "
                "with git archive; the working tree's uncommitted edits are not in it)")
    text = f"* clbvh code: the working tree at commit `{git['commit'][:12]}`"
    if git["changed"]:
        text += (" **with uncommitted changes** in service/ or kernels/ (diff sha1 "
                 f"`{git['diff_sha1'][:12]}`): "
                 + ", ".join(f"`{c.strip()}`" for c in git["changed"]))
    else:
        text += " (service/ and kernels/ clean)"
    return text


def write_markdown(out: Path, meta: dict[str, Any], meshes: list[dict[str, Any]],
                   checks: list[Check], plot_name: str | None) -> Path:
    ref = reference_label(meshes)
    too_big = [m["name"] for m in meshes if m["twin"] is None]
    twin_done = [m["name"] for m in meshes if m["twin"] is not None]
    status_note = ""
    if any(c.status.endswith("*") for c in checks):
        status_note = (f"\n`PASS*`/`FAIL*`: provisional, measured against bins={FALLBACK_BINS} "
                       "because the exact sweep is not available in this run.\n")
    preamble = (
        f"{'**QUICK RUN** (for development; not the reference figures). ' if meta['quick'] else ''}"
        f"Generated by `python bench/bench_build.py {meta['argv']}` on {meta['date']}"
        + (f" (report re-rendered from build.json on {meta['rerendered']})"
           if meta.get("rerendered") else "") + ".\n\n"
        + code_line(meta) + "\n"
        f"* device: {meta['device']} ({meta['compute_units']} compute units), "
        f"pyopencl {meta['pyopencl']}; Embree {meta['embree_version']}, 2 threads, "
        "default build quality (medium)\n"
        f"* times: best of {meta['repeats']} after one untimed warm-up build per configuration; "
        "clbvh = `stats[\"build_seconds\"]` (upload → download), Embree = `rtcCommitScene`\n"
        f"* default options: `{meta['default_options']}`; each bins=N column changes only "
        "`bins` (with `adaptive_bins` on, N is the most bins a node gets), `sweep` only "
        "`method`, `subtree_threshold=0` only that\n"
        f"* corpus: `{meta['corpus']}`\n"
        f"* sweep: {'available' if meta['sweep_available'] else 'n/a — ' + meta['sweep_note']}\n"
    )
    sections = [
        ("Targets", "```\n" + "\n".join(c.line() for c in checks) + "\n```\n" + status_note),
        ("Machine load", load_summary(meta, meshes)),
        *([("Before and after", before_after(meta, meshes))]
          if meta.get("base", {}).get("sha") else []),
        ("Build time", "Best build time in ms, (×) = ratio to Embree's `rtcCommitScene` on the "
         "same mesh in the same run.\n\n" + time_table(meshes)),
        ("SAH cost", f"SAH cost ratio to {ref} (c_trav={DEFAULT.c_trav:g}, "
         f"c_isect={DEFAULT.c_isect:g}, max_leaf_size={DEFAULT.max_leaf_size}); **bold**: above "
         "the mesh's limit (the target applies to the default, bins=16)."
         + ("\n\n† reference is bins=256, not the exact sweep (sweep n/a)."
            if any(m["reference"] != SWEEP.key for m in meshes) else "")
         + "\n\n" + cost_table(meshes)),
        ("Where the time goes (default options)",
         "Phases of the fastest default build, ms (share of build_seconds). `levels` is the sum "
         "of the per-level times over `levels` levels; `not in a phase` is build_seconds minus "
         "the five phases. Read with the notes below.\n\n" + phase_table(meshes)
         + "\nNotes on the phase clock (from `service/builder.py` as benchmarked):\n\n"
         "* a level's time starts with `plan_level` and a blocking read of the level record, "
         "which waits for the previous level's enqueued kernels: each level is charged with "
         "the previous level's binning/partition work, and the last level's partition "
         "(waited for by the final, empty level, which is not recorded) lands in `not in a "
         "phase`;\n"
         "* `download` also waits for the device statistics kernels (`node_sums`, "
         "`fold_sums`), which are enqueued before the download clock starts;\n"
         "* for the sweep, the host presort of the three centroid lists (and their upload) "
         "runs between `bounds` and `levels`, in `not in a phase`.\n\n"
         + level_lines(meshes)),
        ("Breadth-first levels against their streaming floor", level_floor_table(meshes)),
        ("Small-subtree kernel vs level by level",
         "Default options (subtree_threshold=256) against `subtree_threshold=0` (every node "
         "built level by level down to the leaves). The target applies to "
         f"{TIME_TARGET_MESH}.\n\n" + threshold_table(meshes)),
        ("Exact sweep vs its float64 twin",
         f"Meshes of at most {meta['twin_max']:,} triangles (the twin is slow): "
         f"{', '.join(twin_done) or 'none'}; not checked (too large): "
         f"{', '.join(too_big) or 'none'}.\n\n" + (twin_table(meshes) if twin_done else "")),
    ]
    if plot_name:
        sections.append(("Plot", f"![build time against SAH cost]({plot_name})\n"))
    sections.append(("Raw data", "`build.json` next to this file: every sample, the stats of "
                     "the best run of every configuration, load averages.\n"))
    return write_report(out / "build.md", "clbvh build benchmark", sections, preamble)


# --------------------------------------------------------------------------- plot


def write_plot(out: Path, meshes: list[dict[str, Any]]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    markers = ["o", "s", "^", "D", "v"]
    colours = plt.get_cmap("viridis")(
        [i / max(len(BIN_COUNTS) - 1, 1) * 0.9 for i in range(len(BIN_COUNTS))])
    n = len(meshes) + 1
    ncols = min(4, n)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 3.4 * nrows), squeeze=False)
    flat = list(axes.ravel())
    fallback = any(m["reference"] != SWEEP.key for m in meshes)
    xlabel = ("SAH cost above bins=256 (%) [sweep n/a]" if fallback
              else "SAH cost above exact sweep (%)")
    for ax, m in zip(flat, meshes, strict=False):
        e_ms = embree_best(m) * 1e3
        ys = [e_ms]
        for i, b in enumerate(BIN_COUNTS):
            key = bins_key(b)
            x, y = (cost_ratio(m, key) - 1) * 100, best_seconds(m, key) * 1e3
            if math.isfinite(x) and math.isfinite(y):
                ax.plot(x, y, markers[i], color=colours[i], ms=7, label=f"bins={b}")
                ax.annotate(str(b), (x, y), textcoords="offset points", xytext=(5, 3), fontsize=7)
                ys.append(y)
        ref_ms = best_seconds(m, m["reference"]) * 1e3
        if math.isfinite(ref_ms):
            label = "exact sweep" if m["reference"] == SWEEP.key else f"bins={FALLBACK_BINS}"
            ax.plot(0, ref_ms, "*", color="tab:red", ms=11, label=label)
            ys.append(ref_ms)
        ax.axhline(e_ms, color="black", ls="--", lw=1, label="Embree commit")
        ax.axhline(TIME_TARGET * e_ms, color="grey", ls=":", lw=1, label="2× Embree")
        ys.append(TIME_TARGET * e_ms)
        limit = (cost_limit(m["name"]) - 1) * 100
        ax.axvline(limit, color="tab:orange", ls=":", lw=1, label="cost limit")
        if max(ys) / max(min(ys), 1e-9) > 30:
            ax.set_yscale("log")
        else:
            ax.set_ylim(0, max(ys) * 1.15)
        ax.set_title(f"{m['name']} ({m['triangles']:,} tris)", fontsize=9)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.set_ylabel("build time (ms)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    # Last panel: time ratio to Embree against mesh size.
    ax = flat[len(meshes)]
    by_size = sorted(meshes, key=lambda m: m["triangles"])
    sizes = [m["triangles"] for m in by_size]
    for i, b in enumerate(BIN_COUNTS):
        ratios = [best_seconds(m, bins_key(b)) / embree_best(m) for m in by_size]
        ax.plot(sizes, ratios, markers[i] + "-", color=colours[i], ms=5, lw=0.8,
                label=f"bins={b}")
    sweep_ratios = [best_seconds(m, SWEEP.key) / embree_best(m) for m in by_size]
    if any(math.isfinite(r) for r in sweep_ratios):
        ax.plot(sizes, sweep_ratios, "*-", color="tab:red", ms=8, lw=0.8, label="exact sweep")
    ax.axhline(1, color="black", ls="--", lw=1)
    ax.axhline(TIME_TARGET, color="grey", ls=":", lw=1)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_title("build time / Embree commit", fontsize=9)
    ax.set_xlabel("triangles", fontsize=8)
    ax.set_ylabel("ratio", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3, which="both")
    for extra in flat[len(meshes) + 1:]:
        extra.axis("off")
    handles, labels = flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8,
               frameon=False)
    fig.suptitle("clbvh build time against SAH cost (best of N; dashed: Embree "
                 "rtcCommitScene same run)" + (" — reference bins=256, sweep n/a"
                                               if fallback else ""), fontsize=11)
    fig.tight_layout(rect=(0, 0.04, 1, 0.97))
    path = out / "build.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- main


def code_description() -> dict[str, object]:
    """Where the benchmarked clbvh came from (a ``--code`` snapshot or the working tree)."""
    import clbvh.service.engine.builder as builder_module

    return {"rev": CODE_REV, "sha": CODE_SHA, "builder_file": builder_module.__file__}


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", help="comma-separated corpus names or paths "
                        "(default: the whole corpus; with --quick, meshes of at most "
                        f"{QUICK_MAX_TRIANGLES:,} triangles)")
    parser.add_argument("--quick", action="store_true",
                        help="1 timed repeat, twin up to 20k triangles, output to a temp folder")
    parser.add_argument("--out", type=Path, help="output folder (default bench/results; "
                        "with --quick <tmp>/clbvh-bench-quick)")
    parser.add_argument("--repeats", type=int, help="timed repeats (default 3, --quick 1)")
    parser.add_argument("--twin-max", type=int, help="largest mesh (triangles) checked "
                        "against the float64 twin (default 70000, --quick 20000)")
    parser.add_argument("--code", metavar="REV", help="benchmark the clbvh code of this git "
                        "revision (e.g. HEAD) instead of the working tree")
    parser.add_argument("--base", metavar="REV", help="also build the default options with "
                        "the code of this git revision (before/after in one run)")
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--no-plot", action="store_true")
    parser.add_argument("--rerender", type=Path, metavar="BUILD_JSON",
                        help="only rewrite build.md/build.png from an earlier build.json")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.serve:
        return serve()
    if args.rerender:
        return rerender(args.rerender, args.out, args.no_plot)
    repeats = args.repeats or (1 if args.quick else 3)
    twin_max = args.twin_max if args.twin_max is not None else (20_000 if args.quick else 70_000)
    out = args.out or (Path(tempfile.gettempdir()) / "clbvh-bench-quick" if args.quick
                       else REPO / "bench" / "results")
    paths = resolve_meshes(args.meshes)
    if not args.meshes:  # the corpus, smallest first
        paths.sort(key=lambda p: (ply_triangle_count(p) or 0, p.name))
        if args.quick:
            paths = [p for p in paths if (ply_triangle_count(p) or 0) <= QUICK_MAX_TRIANGLES]

    import pyopencl as cl
    from clbvh.service.engine.device import default_device
    from embree_ctypes import library, new_device, version

    device = default_device()
    edev = new_device(2)
    embree_version = version(edev)
    library().rtcReleaseDevice(edev)
    meta: dict[str, Any] = {
        "argv": " ".join(sys.argv[1:] if argv is None else argv),
        "date": time.strftime("%Y-%m-%d %H:%M %Z"), "quick": args.quick, "repeats": repeats,
        "twin_max": twin_max, "corpus": str(corpus_dir()), "device": device.name,
        "compute_units": device.compute_units, "pyopencl": cl.VERSION_TEXT,
        "python": platform.python_version(),
        "embree_version": f"{embree_version // 10000}.{embree_version // 100 % 100}."
                          f"{embree_version % 100}",
        "git": git_state(["service", "kernels"]), "load_start": machine_load(),
        "code": code_description(),
        "default_options": DEFAULT.to_dict(), "bin_counts": list(BIN_COUNTS),
    }
    log(f"clbvh build benchmark: {len(paths)} meshes, best of {repeats}, out {out}")
    log(f"load: {meta['load_start']['uptime']}")

    base = BaseWorker(args.base) if args.base else None
    after = BaseWorker(args.code) if args.base else None
    meta["base"] = {"rev": args.base, "sha": base.sha if base else None}
    try:
        meshes = [bench_mesh(path, repeats, twin_max, base, after) for path in paths]
    finally:
        for worker in (base, after):
            if worker is not None:
                worker.close()
    meta["load_end"] = machine_load()
    notes = {m["sweep_note"] for m in meshes if m["sweep_note"]}
    meta["sweep_available"] = not notes
    meta["sweep_note"] = "; ".join(sorted(notes))
    checks = check_targets(meshes)
    write_json(out / "build.json", {"meta": meta, "meshes": meshes,
                                    "targets": [c.__dict__ for c in checks]})
    log(f"\nload: {meta['load_end']['uptime']}\nwrote {out / 'build.json'}")
    write_outputs(out, meta, meshes, checks, args.no_plot)
    return 0


def write_outputs(out: Path, meta: dict[str, Any], meshes: list[dict[str, Any]],
                  checks: list[Check], no_plot: bool) -> None:
    out.mkdir(parents=True, exist_ok=True)
    meshes = sorted(meshes, key=lambda m: (m["triangles"], m["name"]))
    plot = None if no_plot else write_plot(out, meshes)
    report = write_markdown(out, meta, meshes, checks, plot.name if plot else None)
    log("\n".join(c.line() for c in checks))
    log(f"wrote {report}" + (f", {plot}" if plot else ""))


def rerender(source: Path, out: Path | None, no_plot: bool) -> int:
    """Rewrite build.md and build.png from a build.json (no measuring; the JSON is kept)."""
    import json

    data = json.loads(source.read_text(encoding="utf-8"))
    meta, meshes = data["meta"], data["meshes"]
    for mesh in meshes:  # write_json stored NaN as null
        twin = mesh.get("twin")
        if twin:
            for key, value in twin.items():
                twin[key] = math.nan if value is None else value
    meta["rerendered"] = time.strftime("%Y-%m-%d %H:%M %Z")
    write_outputs(out or source.parent, meta, meshes, check_targets(meshes), no_plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
