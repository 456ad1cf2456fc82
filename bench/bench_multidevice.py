"""Multi-device benchmark: scheduler throughput and shared-build latency per device setup.

Three configurations, each in its own long-lived worker subprocess (PoCL reads
``POCL_DEVICES`` once, when pyopencl first initialises):

* ``1 device``: the CPU device whole (``select_devices("1")``, 2 compute units here);
* ``2 sub-devices``: the same device split by ``clCreateSubDevices`` (``select_devices("2")``,
  one compute unit each);
* ``2 pthread devices``: ``POCL_DEVICES="pthread pthread"``, ``select_devices("all")``: two
  devices that share PoCL's one pthread scheduler (and its 2 cores).

In each:

* **Throughput**: 16 concurrent builds of ``bunny.ply`` (69,451 triangles, default options)
  submitted at once to an in-process :class:`~clbvh.service.scheduler.Scheduler` over the
  real devices (queue large enough for all 16); builds per second = 16 / the wall time from
  the first submit to the last result. One untimed round first (after each device's warm-up
  build), then the best of ``--repeats`` rounds.
* **Latency**: one build of ``igea_loop1.ply`` (1,074,744 triangles) through
  ``engine.build(tri, devices=pool)`` — the shared path (top levels on the first device,
  per-device forests, stitch) — one untimed warm-up, then the best of ``--repeats`` wall
  times, with the ``phase_seconds`` (top, forests, stitch) of the best run. In the
  ``1 device`` configuration also ``engine.build(tri, device=...)`` (the whole tree on one
  device, no sharing) as the reference the shared path is measured against.

The driver asks the workers for one measurement at a time, round by round: round r runs a
throughput burst and a latency build in every configuration, the order rotated by r, so a
burst of load from another process hits all configurations alike (the machine is shared).
Every configuration must give byte-identical arrays for igea_loop1 (a sha1 over the seven
arrays is compared) and identical bunny trees.

Targets (PASS/FAIL lines at the top of ``multidevice.md``):

1. throughput with 2 sub-devices ≥ 1.3 × that of 1 device;
2. the igea_loop1 shared build with 2 devices (each 2-device configuration) no slower than
   with 1 device (best of 3 against best of 3).

    python bench/bench_multidevice.py [--code REV] [--repeats N] [--out bench/results]

``--code REV`` benchmarks the clbvh code of a git revision (``git archive`` into a temp
folder put first on the workers' ``PYTHONPATH``), so edits in progress in the shared working
tree neither change nor break a run.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hashlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (  # bench/ is on sys.path (above)
    REPO,
    code_snapshot,
    git_state,
    machine_load,
    markdown_table,
    resolve_meshes,
    write_json,
    write_report,
)

#: name → (POCL_DEVICES or None for PoCL's default, the ``--devices`` spec)
CONFIGS: dict[str, tuple[str | None, str]] = {
    "1 device": (None, "1"),
    "2 sub-devices": (None, "2"),
    "2 pthread devices": ("pthread pthread", "all"),
}
CONCURRENT = 16
THROUGHPUT_MESH = "bunny.ply"
LATENCY_MESH = "igea_loop1.ply"
THROUGHPUT_TARGET = 1.3


# --------------------------------------------------------------------------- worker


def _digest(result: Any) -> str:
    sha = hashlib.sha1()
    for array in result.arrays().values():
        sha.update(array.tobytes())
    return sha.hexdigest()


class Worker:
    """One configuration, in this (fresh) process: devices, meshes and a running scheduler;
    each method is one measurement."""

    def __init__(self, spec: str) -> None:
        from clbvh.service import engine
        from clbvh.service.device import select_devices
        from clbvh.service.meshio import load_triangles
        from clbvh.service.options import BuildOptions
        from clbvh.service.scheduler import Scheduler

        self.engine = engine
        self.devices = select_devices(spec)
        (bunny,), (igea,) = resolve_meshes(THROUGHPUT_MESH), resolve_meshes(LATENCY_MESH)
        self.bunny, self.igea = load_triangles(bunny), load_triangles(igea)
        self.options = BuildOptions()
        self.per_device = {d.index: 0 for d in self.devices}

        def warm(device: Any) -> None:
            engine.build(self.bunny, self.options, device)

        def counted(triangles: Any, options: Any, device: Any, cancel: Any = None,
                    devices: Any = None) -> Any:
            self.per_device[device.index] += 1
            return engine.build(triangles, options, device, cancel=cancel, devices=devices)

        self.scheduler = Scheduler(self.devices, queue_size=CONCURRENT, build=counted)
        self.scheduler.start(warmup=warm)
        deadline = time.monotonic() + 300
        while not self.scheduler.ready:
            if time.monotonic() > deadline:
                raise RuntimeError("the scheduler's devices did not warm up in 300 s")
            time.sleep(0.05)

    def setup(self) -> dict[str, Any]:
        return {"devices": [d.describe() for d in self.devices],
                "triangles": {THROUGHPUT_MESH: self.bunny.count, LATENCY_MESH: self.igea.count}}

    def throughput(self) -> dict[str, Any]:
        """16 concurrent builds through the scheduler: wall seconds, distinct trees."""

        async def burst() -> tuple[float, list[Any]]:
            start = time.perf_counter()
            results = await asyncio.gather(*(self.scheduler.submit(self.bunny, self.options)
                                             for _ in range(CONCURRENT)))
            return time.perf_counter() - start, results

        seconds, results = asyncio.run(burst())
        return {"seconds": seconds, "digests": sorted({_digest(r) for r in results}),
                "builds_per_device": {str(k): v for k, v in self.per_device.items()}}

    def latency(self, shared: bool = True) -> dict[str, Any]:
        """One igea_loop1 build: ``engine.build(devices=pool)`` (or ``device=`` the first)."""
        where = {"devices": self.devices} if shared else {"device": self.devices[0]}
        start = time.perf_counter()
        result = self.engine.build(self.igea, self.options, **where)
        wall = time.perf_counter() - start
        stats, phases = result.stats, result.stats["phase_seconds"]
        record = {"seconds": wall, "build_seconds": stats["build_seconds"],
                  "sah_cost": stats["sah_cost"], "node_count": stats["node_count"],
                  "digest": _digest(result)}
        if "shared_tasks" in stats:
            record.update({"top": phases["top"], "forests": phases["forests"],
                           "stitch": phases["stitch"], "top_levels": len(phases["top_levels"]),
                           "shared_tasks": stats["shared_tasks"],
                           "devices_used": stats["devices_used"],
                           "device_failures": stats["device_failures"]})
        else:
            record.update({k: phases[k] for k in ("upload", "bounds", "subtrees", "download")})
            record["levels"] = sum(phases["levels"])
        return record

    def serve(self) -> None:
        """Answer one JSON line per command line on stdin: setup, throughput, latency,
        unshared, quit."""
        for line in sys.stdin:
            command = line.strip()
            if command == "quit":
                break
            answer = {"setup": self.setup, "throughput": self.throughput,
                      "latency": self.latency,
                      "unshared": lambda: self.latency(shared=False)}[command]()
            print(json.dumps(answer), flush=True)
        self.scheduler.close()


# --------------------------------------------------------------------------- driver


class Config:
    """A configuration's worker subprocess (started once, asked one measurement at a time)."""

    def __init__(self, name: str, code_root: Path | None) -> None:
        pocl, spec = CONFIGS[name]
        env = dict(os.environ)
        env.pop("POCL_DEVICES", None)
        if pocl:
            env["POCL_DEVICES"] = pocl
        if code_root is not None:
            env["PYTHONPATH"] = os.pathsep.join([str(code_root), env.get("PYTHONPATH", "")])
        self.name = name
        self.process = subprocess.Popen([sys.executable, __file__, "--worker", spec], env=env,
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                        text=True)
        self.samples: dict[str, list[dict[str, Any]]] = {"throughput": [], "latency": [],
                                                          "unshared": []}

    def ask(self, command: str) -> dict[str, Any]:
        assert self.process.stdin is not None and self.process.stdout is not None
        self.process.stdin.write(command + "\n")
        self.process.stdin.flush()
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(f"{self.name}: the worker exited ({self.process.wait()})")
        return json.loads(line)

    def close(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            assert self.process.stdin is not None
            self.process.stdin.write("quit\n")
            self.process.stdin.close()
        try:
            self.process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.process.kill()


def measure(names: list[str], repeats: int, code_root: Path | None) -> dict[str, Any]:
    """Warm-ups, then ``repeats`` interleaved rounds: round r asks every configuration for
    one throughput burst and one latency build (the order rotated by r), so a burst of load
    from another process hits all configurations alike."""
    configs = [Config(name, code_root) for name in names]
    runs: dict[str, dict[str, Any]] = {}
    uptimes: list[str] = []
    try:
        for config in configs:
            print(f"[{time.strftime('%H:%M:%S')}] {config.name}: POCL_DEVICES="
                  f"{CONFIGS[config.name][0] or '(default)'} --devices "
                  f"{CONFIGS[config.name][1]}", flush=True)
            runs[config.name] = {**config.ask("setup"), "load_start": machine_load()}
            config.ask("throughput")  # untimed rounds
            config.ask("latency")
            if config.name == "1 device":
                config.ask("unshared")
        for r in range(repeats):
            load = machine_load()
            uptimes.append(load["uptime"])
            print(f"[{time.strftime('%H:%M:%S')}] round {r + 1}/{repeats}, {load['uptime']}",
                  flush=True)
            for config in configs[r % len(configs):] + configs[:r % len(configs)]:
                config.samples["throughput"].append(config.ask("throughput"))
                config.samples["latency"].append(config.ask("latency"))
                if config.name == "1 device":
                    config.samples["unshared"].append(config.ask("unshared"))
    finally:
        for config in configs:
            config.close()
    for config in configs:
        run = runs[config.name]
        rounds = [x["seconds"] for x in config.samples["throughput"]]
        digests = {d for x in config.samples["throughput"] for d in x["digests"]}
        run["throughput"] = {
            "mesh": THROUGHPUT_MESH, "builds": CONCURRENT, "round_seconds": rounds,
            "best_seconds": min(rounds), "builds_per_second": CONCURRENT / min(rounds),
            "median_builds_per_second": CONCURRENT / float(np.median(rounds)),
            "identical": len(digests) == 1, "digests": sorted(digests),
            "builds_per_device": config.samples["throughput"][-1]["builds_per_device"]}
        run["latency"] = {"mesh": LATENCY_MESH}
        for kind in ("latency", "unshared"):
            samples = config.samples[kind]
            if samples:
                best = min(samples, key=lambda x: x["seconds"])
                run["latency"]["shared" if kind == "latency" else kind] = {
                    **best, "samples": [x["seconds"] for x in samples],
                    "best_seconds": best["seconds"],
                    "digests": sorted({x["digest"] for x in samples})}
        run["round_uptimes"] = uptimes
    return runs


def busy_processes(limit: int = 4) -> list[str]:
    """The processes using the most CPU right now (``ps``), to show what else ran."""
    try:
        listing = subprocess.run(["ps", "-eo", "pcpu,args", "--sort=-pcpu"],
                                 capture_output=True, text=True, check=False).stdout
    except OSError:
        return []
    return [line.strip()[:120] for line in listing.splitlines()[1:limit + 1]]


def _ms(seconds: float) -> str:
    return f"{1000 * seconds:.0f}"


def report(runs: dict[str, dict[str, Any]], meta: dict[str, Any], out: Path,
           plot: bool) -> list[str]:
    one, subs = runs["1 device"], runs["2 sub-devices"]
    base_tp = one["throughput"]["builds_per_second"]
    base_lat = one["latency"]["shared"]["best_seconds"]
    verdicts: list[str] = []

    ratio = subs["throughput"]["builds_per_second"] / base_tp
    verdicts.append(f"{'PASS' if ratio >= THROUGHPUT_TARGET else 'FAIL'}: throughput with 2 "
                    f"sub-devices {subs['throughput']['builds_per_second']:.2f} builds/s = "
                    f"{ratio:.2f}× that of 1 device ({base_tp:.2f} builds/s); target ≥ "
                    f"{THROUGHPUT_TARGET}×")
    for name in ("2 sub-devices", "2 pthread devices"):
        lat = runs[name]["latency"]["shared"]["best_seconds"]
        verdicts.append(f"{'PASS' if lat <= base_lat else 'FAIL'}: {LATENCY_MESH} shared build "
                        f"with {name} {_ms(lat)} ms vs {_ms(base_lat)} ms with 1 device "
                        f"({lat / base_lat:.2f}×); target ≤ 1.00×")
    shared = {d for r in runs.values() for d in r["latency"]["shared"]["digests"]}
    small = {d for r in runs.values() for d in r["throughput"]["digests"]}
    same = len(shared) == 1 and len(small) == 1
    verdicts.append(f"{'PASS' if same else 'FAIL'}: byte-identical {LATENCY_MESH} shared "
                    f"builds in every configuration and sample ({len(shared)} distinct), and "
                    f"identical {THROUGHPUT_MESH} trees in every throughput build "
                    f"({len(small)} distinct)")

    rows = []
    for name, r in runs.items():
        tp, lat = r["throughput"], r["latency"]["shared"]
        rows.append([name, len(r["devices"]),
                     "+".join(str(d["compute_units"]) for d in r["devices"]),
                     f"{tp['builds_per_second']:.2f}", f"{tp['builds_per_second'] / base_tp:.2f}×",
                     _ms(lat["best_seconds"]), f"{lat['best_seconds'] / base_lat:.2f}×",
                     _ms(lat["top"]), _ms(lat["forests"]), _ms(lat["stitch"]),
                     f"{lat['devices_used']}",
                     "/".join(str(v) for v in r["throughput"]["builds_per_device"].values())])
    table = markdown_table(
        ["configuration", "devices", "compute units", "builds/s (16× bunny)", "vs 1 device",
         "igea_loop1 ms", "vs 1 device", "top ms", "forests ms", "stitch ms",
         "devices used", "bunny builds per device"], rows)
    unshared = one["latency"].get("unshared")
    ref_line = ""
    if unshared:
        ref_line = (f"\nReference: `engine.build(tri, device=...)` on the whole device (no "
                    f"sharing, one tree): {_ms(unshared['best_seconds'])} ms, "
                    f"{unshared['best_seconds'] / base_lat:.2f}× the 1-device shared build "
                    f"(same SAH cost: {unshared['sah_cost']:.6f} vs "
                    f"{one['latency']['shared']['sah_cost']:.6f}).\n")
    samples = markdown_table(
        ["configuration", "throughput rounds (s)", "igea_loop1 samples (s)"],
        [[name, ", ".join(f"{s:.3f}" for s in r["throughput"]["round_seconds"]),
          ", ".join(f"{s:.3f}" for s in r["latency"]["shared"]["samples"])]
         for name, r in runs.items()])
    if unshared:
        samples += ("\nUnshared reference samples (s): "
                    + ", ".join(f"{s:.3f}" for s in unshared["samples"]) + "\n")
    uptimes = next(iter(runs.values()))["round_uptimes"]
    samples += "\n`uptime` before each round:\n\n" + "\n".join(
        f"{i + 1}. `{u}`" for i, u in enumerate(uptimes)) + "\n"

    sections = [
        ("Targets", "\n".join(f"- {v}" for v in verdicts) + "\n"),
        ("Results", table + ref_line),
        ("Samples", samples),
        ("Where the time goes", analysis(runs)),
        ("Method", method_text(meta)),
    ]
    code = f" (`--code {meta['code']}`)" if meta["code"] else " (working tree)"
    busy = "".join(
        f"\n\nBusiest processes at {when}: " + "; ".join(f"`{p}`" for p in meta[key])
        for when, key in (("start", "busy_start"), ("end", "busy_end")) if meta.get(key))
    note = f"\n\n{meta['note']}" if meta.get("note") else ""
    preamble = (f"Commit `{meta['code_sha'][:12]}`{code}, {meta['time']}. Machine: "
                f"{meta['load_start']['cpus']} CPUs, shared with other engineers.\n\n"
                f"`uptime` at start: `{meta['load_start']['uptime']}`\n\n"
                f"`uptime` at end: `{meta['load_end']['uptime']}`{busy}{note}\n")
    write_report(out / "multidevice.md", "Multi-device builds", sections, preamble)
    write_json(out / "multidevice.json", {"meta": meta, "runs": runs, "verdicts": verdicts})
    if plot:
        draw(runs, out / "multidevice.png")
    return verdicts


def analysis(runs: dict[str, dict[str, Any]]) -> str:
    one = runs["1 device"]["latency"]
    shared1 = one["shared"]
    total1 = shared1["best_seconds"]
    serial = shared1["top"] + shared1["stitch"]
    parts = [
        f"**Shared build, 1 device** ({shared1['shared_tasks']} tasks, "
        f"{shared1['top_levels']} top levels): top {_ms(shared1['top'])} ms "
        f"({shared1['top'] / total1:.0%}), forests {_ms(shared1['forests'])} ms "
        f"({shared1['forests'] / total1:.0%}), stitch + device cost sums "
        f"{_ms(shared1['stitch'])} ms ({shared1['stitch'] / total1:.0%}); the rest "
        f"({_ms(total1 - shared1['top'] - shared1['forests'] - shared1['stitch'])} ms) is "
        "the float64 statistics on the host. Only the forests run on several devices at "
        "once: the top levels run on the first device and the stitch on the host whatever "
        "the pool."]
    for name in ("2 sub-devices", "2 pthread devices"):
        lat = runs[name]["latency"]["shared"]
        parts.append(
            f"**{name}**: top {_ms(lat['top'])} ms ({lat['top'] / shared1['top']:.2f}× the "
            f"1-device top), forests {_ms(lat['forests'])} ms "
            f"({lat['forests'] / shared1['forests']:.2f}×), stitch {_ms(lat['stitch'])} ms.")
    unshared = one.get("unshared")
    if unshared:
        parts.append(
            f"Against the unshared build of the whole device ({_ms(unshared['best_seconds'])} "
            "ms) the shared path pays for the decomposition: the top phase stops at "
            "T/64-primitive tasks and downloads, each forest uploads the whole mesh again, "
            "and the stitch remaps every node on the host.")
    def spread(samples: list[float]) -> float:
        return max(samples) / min(samples)

    spreads = {name: spread(r["latency"]["shared"]["samples"]) for name, r in runs.items()}
    tp_spreads = {name: spread(r["throughput"]["round_seconds"]) for name, r in runs.items()}
    if unshared:
        spreads["unshared reference"] = spread(unshared["samples"])
    parts.append(
        "**Noise.** Slowest/fastest sample of the same build within this run: "
        + ", ".join(f"{name} {x:.2f}×" for name, x in spreads.items())
        + " (igea_loop1); " + ", ".join(f"{name} {x:.2f}×" for name, x in tp_spreads.items())
        + " (throughput rounds). Differences between configurations smaller than that "
        "spread are not significant; load averages above 2 on this 2-core machine mean "
        "another process held a core for much of the run (see `uptime` above).")
    fraction = serial / total1
    expect = []
    for n in (4, 8):
        estimate = serial + shared1["forests"] / n + (total1 - serial - shared1["forests"])
        expect.append(f"{n} devices ≈ {_ms(estimate)} ms")
    parts.append(
        f"**More devices.** With the serial part (top + stitch, {fraction:.0%} of the 1-device "
        f"shared build) fixed and the forests divided evenly (`assign_tasks` balances "
        f"primitive counts; ~{shared1['shared_tasks']} tasks are enough for 8 devices), "
        f"Amdahl's law gives, for devices that each have the cores this one has: "
        f"{', '.join(expect)} — at best {1 / max(fraction, 1e-9):.1f}× however many devices. "
        "That holds only where devices bring their own cores: on this 2-core machine, "
        "sub-devices halve the cores of the device running the top levels, and PoCL pthread "
        "devices share one scheduler, so extra devices add no compute. Throughput of many "
        "small builds scales differently: each build stays on one device, so N devices run "
        "N builds at once, and the gain is what one device leaves idle (launch gaps, "
        "serial top levels of each build).")
    return "\n\n".join(parts) + "\n"


def method_text(meta: dict[str, Any]) -> str:
    return (
        f"`python bench/bench_multidevice.py{' --code ' + meta['code'] if meta['code'] else ''}"
        f" --repeats {meta['repeats']}`. Each configuration runs in its own worker "
        "subprocess; after the warm-ups, the repeats are interleaved rounds (each round "
        "measures every configuration once, the order rotated). "
        f"Throughput: {CONCURRENT} concurrent `Scheduler.submit` of {THROUGHPUT_MESH} "
        "(default options) on an in-process scheduler over the real devices, after each "
        "device's warm-up build and one untimed round; builds/s = 16 / wall time of the "
        f"best round. Latency: `engine.build({LATENCY_MESH}, devices=pool)` wall time "
        "(includes the host statistics), one warm-up, best of the repeats; phases from "
        "`stats['phase_seconds']` of the best run (`stitch` includes the device cost sums "
        "over the stitched tree). The machine is shared: compare figures within one run.\n")


def draw(runs: dict[str, dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(runs)
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    tps = [runs[n]["throughput"]["builds_per_second"] for n in names]
    left.bar(names, tps, color=["#777", "#2a7", "#27a"])
    left.axhline(tps[0] * THROUGHPUT_TARGET, ls=":", color="k", label="1.3× 1 device")
    left.set_ylabel(f"builds/s ({CONCURRENT}× {THROUGHPUT_MESH})")
    left.legend(loc="lower right", fontsize=8)
    bottom = [0.0] * len(names)
    for phase, colour in (("top", "#c63"), ("forests", "#39c"), ("stitch", "#999")):
        values = [1000 * runs[n]["latency"]["shared"][phase] for n in names]
        right.bar(names, values, bottom=bottom, label=phase, color=colour)
        bottom = [b + v for b, v in zip(bottom, values, strict=True)]
    totals = [1000 * runs[n]["latency"]["shared"]["best_seconds"] for n in names]
    right.scatter(names, totals, color="k", zorder=3, label="wall (best)")
    right.set_ylabel(f"{LATENCY_MESH} shared build, ms")
    right.legend(loc="lower left", fontsize=8, framealpha=0.9)
    for axis in (left, right):
        axis.tick_params(axis="x", labelsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats (default 3)")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    parser.add_argument("--code", metavar="REV", help="benchmark the clbvh code of this git "
                        "revision instead of the working tree")
    parser.add_argument("--configs", help="comma-separated subset of: " + ", ".join(CONFIGS))
    parser.add_argument("--no-plot", action="store_true")
    parser.add_argument("--rerender", type=Path, metavar="MULTIDEVICE_JSON",
                        help="rewrite the report (and plot) from a previous run's JSON, "
                        "measuring nothing")
    parser.add_argument("--note", help="a paragraph added under the header (e.g. what else "
                        "ran on the machine)")
    parser.add_argument("--worker", metavar="SPEC", help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker is not None:
        Worker(args.worker).serve()
        return 0
    if args.rerender is not None:
        saved = json.loads(args.rerender.read_text(encoding="utf-8"))
        if args.note:
            saved["meta"]["note"] = args.note
        for line in report(saved["runs"], saved["meta"], args.out, plot=not args.no_plot):
            print(line)
        return 0
    code_root, code_sha = (code_snapshot(args.code) if args.code else (None, ""))
    names = [n.strip() for n in args.configs.split(",")] if args.configs else list(CONFIGS)
    meta: dict[str, Any] = {"code": args.code or "", "repeats": args.repeats,
                            "git": git_state(("service", "kernels")),
                            "time": time.strftime("%Y-%m-%d %H:%M:%S %z"),
                            "load_start": machine_load(), "busy_start": busy_processes(),
                            "note": args.note or ""}
    meta["code_sha"] = code_sha or meta["git"]["commit"]
    runs = measure(names, args.repeats, code_root)
    meta["load_end"], meta["busy_end"] = machine_load(), busy_processes()
    if set(names) != set(CONFIGS):
        print(json.dumps(runs, indent=1))
        return 0
    for line in report(runs, meta, args.out, plot=not args.no_plot):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
