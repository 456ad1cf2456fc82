"""Multi-device benchmark: scheduler throughput and large-build latency per device setup.

Three configurations, each in its own long-lived worker subprocess (PoCL reads
``POCL_DEVICES`` once, when pyopencl first initialises):

* ``1 device``: the CPU device whole (``select_devices("1")``, 2 compute units here);
* ``2 sub-devices``: the same device split by ``clCreateSubDevices`` (``select_devices("2")``,
  one compute unit each);
* ``2 pthread devices``: ``POCL_DEVICES="pthread pthread"``, ``select_devices("all")``: two
  devices that share PoCL's one pthread scheduler (and its 2 cores).

In each:

* **Throughput**: 16 concurrent builds of ``bunny.ply`` (69,451 triangles, default options)
  submitted at once to an in-process :class:`~clbvh.service.http.scheduler.Scheduler` over the
  real devices (queue large enough for all 16); builds per second = 16 / the wall time from
  the first submit to the last result, with the process's CPU time over that burst (cores
  busy, CPU per build). One untimed round first (after each device's warm-up build), then
  the best of ``--repeats`` rounds.
* **Profile**: where one bunny build on device 0 spends its time: ``build_on_device`` wall
  time and phases, the calling thread's CPU and PoCL's worker threads' CPU (per-thread, from
  ``/proc/self/task``), and the float64 statistics (``stats.tree_statistics``).
* **Latency**: one build of ``igea_loop1.ply`` (1,074,744 triangles), one untimed warm-up,
  then the best of ``--repeats`` wall times, three ways: ``engine.build(tri, devices=pool)``
  under the pool policy (``multidevice.pool_plan``: what the service does with that pool),
  the same with sharing forced (``multidevice.SHARE = "always"``: top levels on the first
  device, per-device forests, stitch; its ``phase_seconds``), and, in the ``1 device``
  configuration, ``engine.build(tri, device=...)``: what a one-device service does, the
  baseline both are measured against.

The driver asks the workers for one measurement at a time, round by round: round r runs a
throughput burst and the latency builds in every configuration, the order rotated by r, so a
burst of load from another process hits all configurations alike (the machine is shared).
The policy's builds must be byte-identical to the 1-device service's in every configuration,
the forced shared builds byte-identical across configurations (a sha1 over the seven arrays
is compared), and the bunny trees identical.

Targets (PASS/FAIL lines at the top of ``multidevice.md``):

1. throughput with 2 sub-devices ≥ 1.3 × that of 1 device;
2. the igea_loop1 build with 2 devices (each 2-device configuration, the policy's build) no
   slower than the 1-device service's build (best against best).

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
import threading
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
#: The igea_loop1 builds: the pool's policy, forced sharing, the one-device service's build.
LATENCY_KINDS = ("policy", "shared", "unshared")
#: The configuration whose figures are the baseline (the one-device service).
BASELINE = "1 device"
#: Builds of the per-configuration profile (``Worker.profile``).
PROFILE_REPEATS = 12


# --------------------------------------------------------------------------- worker


def _digest(result: Any) -> str:
    sha = hashlib.sha1()
    for array in result.arrays().values():
        sha.update(array.tobytes())
    return sha.hexdigest()


def _thread_cpu() -> dict[str, float]:
    """CPU seconds of every thread of this process (``/proc/self/task``)."""
    ticks = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat", encoding="ascii") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:  # the thread ended meanwhile
            continue
        out[tid] = (int(fields[11]) + int(fields[12])) / ticks
    return out


class Worker:
    """One configuration, in this (fresh) process: devices, meshes and a running scheduler;
    each method is one measurement."""

    def __init__(self, spec: str) -> None:
        from clbvh.service import engine
        from clbvh.service.engine import multidevice
        from clbvh.service.engine.device import select_devices
        from clbvh.service.engine.options import BuildOptions
        from clbvh.service.http.scheduler import Scheduler
        from clbvh.service.input.meshio import load_triangles

        self.engine, self.multidevice = engine, multidevice
        self.devices = select_devices(spec)
        (bunny,), (igea,) = resolve_meshes(THROUGHPUT_MESH), resolve_meshes(LATENCY_MESH)
        self.bunny, self.igea = load_triangles(bunny), load_triangles(igea)
        self.options = BuildOptions()
        self.per_device = {d.index: 0 for d in self.devices}
        self.build_cpu = 0.0  # CPU seconds of the threads that ran engine.build
        self._cpu_lock = threading.Lock()

        def warm(device: Any) -> None:
            engine.build(self.bunny, self.options, device)

        def counted(triangles: Any, options: Any, device: Any, cancel: Any = None,
                    devices: Any = None) -> Any:
            self.per_device[device.index] += 1
            start = time.thread_time()
            try:
                return engine.build(triangles, options, device, cancel=cancel,
                                    devices=devices)
            finally:
                with self._cpu_lock:
                    self.build_cpu += time.thread_time() - start

        self.scheduler = Scheduler(self.devices, queue_size=CONCURRENT, build=counted)
        self.scheduler.start(warmup=warm)
        deadline = time.monotonic() + 300
        while not self.scheduler.ready:
            if time.monotonic() > deadline:
                raise RuntimeError("the scheduler's devices did not warm up in 300 s")
            time.sleep(0.05)

    def setup(self) -> dict[str, Any]:
        parent = self.devices[0].parent
        return {"devices": [d.describe() for d in self.devices],
                "parent": parent.describe() if parent is not None else None,
                "triangles": {THROUGHPUT_MESH: self.bunny.count, LATENCY_MESH: self.igea.count}}

    def throughput(self, builds: int = CONCURRENT) -> dict[str, Any]:
        """``builds`` concurrent builds through the scheduler: wall seconds, distinct trees,
        and the CPU the process used meanwhile (all threads, and the build threads alone)."""

        async def burst() -> tuple[float, list[Any]]:
            start = time.perf_counter()
            results = await asyncio.gather(*(self.scheduler.submit(self.bunny, self.options)
                                             for _ in range(builds)))
            return time.perf_counter() - start, results

        cpu0, build0 = time.process_time(), self.build_cpu
        seconds, results = asyncio.run(burst())
        cpu, build = time.process_time() - cpu0, self.build_cpu - build0
        return {"seconds": seconds, "digests": sorted({_digest(r) for r in results}),
                "builds_per_device": {str(k): v for k, v in self.per_device.items()},
                "process_cpu": cpu, "build_thread_cpu": build}

    def profile(self, repeats: int = PROFILE_REPEATS) -> dict[str, Any]:
        """Where one bunny build on the first device spends its time: the device build
        (``build_on_device``: wall, its phases, the calling thread's CPU, the other threads'
        CPU, i.e. PoCL's workers) and the float64 statistics on the host; medians."""
        from clbvh.service.engine.builder import build_on_device
        from clbvh.service.engine.stats import tree_statistics

        device, tri = self.devices[0], self.bunny.array
        rows: list[dict[str, float]] = []
        per_thread: dict[str, float] = {}
        me = str(threading.get_native_id())
        for _ in range(repeats):
            before, thread0, wall0 = _thread_cpu(), time.thread_time(), time.perf_counter()
            result = build_on_device(tri, self.options, device)
            wall, thread = time.perf_counter() - wall0, time.thread_time() - thread0
            after = _thread_cpu()
            others = {t: after[t] - before.get(t, 0.0) for t in after if t != me}
            for t, c in others.items():
                per_thread[t] = per_thread.get(t, 0.0) + c
            t_stats = time.perf_counter()
            tree_statistics(result, self.options)
            phases = result.stats["phase_seconds"]
            rows.append({"build": wall, "host_thread_cpu": thread,
                         "other_threads_cpu": sum(others.values()),
                         "stats": time.perf_counter() - t_stats,
                         "device_phases": (phases["upload"] + phases["bounds"]
                                           + sum(phases["levels"]) + phases["subtrees"]
                                           + phases["download"]),
                         "levels": sum(phases["levels"]), "subtrees": phases["subtrees"],
                         "n_levels": len(phases["levels"])})
        out: dict[str, Any] = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
        total = sum(per_thread.values())
        # Threads that did at least a tenth of the other threads' work (PoCL's workers).
        shares = sorted((c / total for c in per_thread.values() if c >= 0.1 * total),
                        reverse=True) if total > 0 else []
        out["threads_with_cpu"] = len(shares)
        out["thread_shares"] = shares
        out["device"] = device.describe()
        return out

    def latency(self, kind: str) -> dict[str, Any]:
        """One igea_loop1 build: ``policy`` (``engine.build(devices=pool)``, what the service
        does), ``shared`` (the same with sharing forced) or ``unshared``
        (``engine.build(device=the first)``, what a one-device service does)."""
        md = self.multidevice
        where = {"device": self.devices[0]} if kind == "unshared" else {"devices": self.devices}
        md.SHARE = "always" if kind == "shared" else "auto"
        try:
            start = time.perf_counter()
            result = self.engine.build(self.igea, self.options, **where)
            wall = time.perf_counter() - start
        finally:
            md.SHARE = None
        stats, phases = result.stats, result.stats["phase_seconds"]
        record = {"seconds": wall, "build_seconds": stats["build_seconds"],
                  "sah_cost": stats["sah_cost"], "node_count": stats["node_count"],
                  "digest": _digest(result), "device": stats["device"],
                  "pool_device": stats.get("pool_device"),
                  "device_failures": stats.get("device_failures", [])}
        if "shared_tasks" in stats:
            record.update({"top": phases["top"], "forests": phases["forests"],
                           "stitch": phases["stitch"], "top_levels": len(phases["top_levels"]),
                           "shared_tasks": stats["shared_tasks"],
                           "devices_used": stats["devices_used"]})
        else:
            record.update({k: phases[k] for k in ("upload", "bounds", "subtrees", "download")})
            record["levels"] = sum(phases["levels"])
            record["devices_used"] = 1
        return record

    def serve(self) -> None:
        """Answer one JSON line per command line on stdin: setup, throughput, profile,
        policy, shared, unshared, quit."""
        for line in sys.stdin:
            command = line.strip()
            if command == "quit":
                break
            if command in LATENCY_KINDS:
                answer = self.latency(command)
            elif command.startswith("throughput "):  # half of a two-process burst
                answer = self.throughput(int(command.split()[1]))
            else:
                answer = {"setup": self.setup, "throughput": self.throughput,
                          "profile": self.profile}[command]()
            print(json.dumps(answer), flush=True)
        self.scheduler.close()


# --------------------------------------------------------------------------- driver


class Config:
    """A configuration's worker subprocess (started once, asked one measurement at a time)."""

    def __init__(self, name: str, code_root: Path | None) -> None:
        pocl, spec = CONFIGS[name]
        env = {k: v for k, v in os.environ.items() if k not in ("POCL_DEVICES", "CLBVH_SHARE")}
        if pocl:
            env["POCL_DEVICES"] = pocl
        if code_root is not None:
            env["PYTHONPATH"] = os.pathsep.join([str(code_root), env.get("PYTHONPATH", "")])
        self.name = name
        self.process = subprocess.Popen([sys.executable, __file__, "--worker", spec], env=env,
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                        text=True)
        self.samples: dict[str, list[dict[str, Any]]] = {
            "throughput": [], **{kind: [] for kind in LATENCY_KINDS}}

    @property
    def kinds(self) -> tuple[str, ...]:
        """The igea_loop1 builds measured here (the one-device service's only in 1 device)."""
        return LATENCY_KINDS if self.name == BASELINE else LATENCY_KINDS[:2]

    def ask(self, command: str) -> dict[str, Any]:
        self.send(command)
        return self.answer()

    def send(self, command: str) -> None:
        assert self.process.stdin is not None
        self.process.stdin.write(command + "\n")
        self.process.stdin.flush()

    def answer(self) -> dict[str, Any]:
        assert self.process.stdout is not None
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


def pair_burst(pair: list[Config]) -> dict[str, Any]:
    """The two-process reference: half the burst in each of two 1-device processes at once
    (each its own PoCL workers and GIL, the same 2 cores): the machine's ceiling."""
    start = time.perf_counter()
    for config in pair:
        config.send(f"throughput {CONCURRENT // 2}")
    halves = [config.answer() for config in pair]
    return {"seconds": time.perf_counter() - start,
            "digests": sorted({d for h in halves for d in h["digests"]}),
            "builds_per_device": {str(i): CONCURRENT // 2 for i in range(2)},
            "process_cpu": sum(h["process_cpu"] for h in halves),
            "build_thread_cpu": sum(h["build_thread_cpu"] for h in halves)}


def measure(names: list[str], repeats: int, code_root: Path | None) -> dict[str, dict[str, Any]]:
    """Warm-ups, then ``repeats`` interleaved rounds: round r asks every configuration for
    one throughput burst and each of its igea_loop1 builds (the order rotated by r), so a
    burst of load from another process hits all configurations alike. With the 1-device
    configuration, a second 1-device process runs the two-process throughput reference."""
    configs = [Config(name, code_root) for name in names]
    pair = ([next(c for c in configs if c.name == BASELINE), Config(BASELINE, code_root)]
            if BASELINE in names else [])
    pair_samples: list[dict[str, Any]] = []
    runs: dict[str, dict[str, Any]] = {}
    uptimes: list[str] = []
    try:
        if pair:
            pair[1].ask("setup")
            pair[1].ask("throughput")
        for config in configs:
            print(f"[{time.strftime('%H:%M:%S')}] {config.name}: POCL_DEVICES="
                  f"{CONFIGS[config.name][0] or '(default)'} --devices "
                  f"{CONFIGS[config.name][1]}", flush=True)
            runs[config.name] = {**config.ask("setup"), "load_start": machine_load()}
            config.ask("throughput")  # untimed rounds
            for kind in config.kinds:
                config.ask(kind)
        for config in configs:
            runs[config.name]["profile"] = config.ask("profile")
        for r in range(repeats):
            load = machine_load()
            uptimes.append(load["uptime"])
            print(f"[{time.strftime('%H:%M:%S')}] round {r + 1}/{repeats}, {load['uptime']}",
                  flush=True)
            for config in configs[r % len(configs):] + configs[:r % len(configs)]:
                config.samples["throughput"].append(config.ask("throughput"))
                if pair and config is pair[0]:
                    pair_samples.append(pair_burst(pair))
                kinds = config.kinds  # rotated too: none always runs right after the burst
                for kind in kinds[r % len(kinds):] + kinds[:r % len(kinds)]:
                    config.samples[kind].append(config.ask(kind))
    finally:
        for config in configs + pair[1:]:
            config.close()
    if pair_samples:
        best = min(pair_samples, key=lambda x: x["seconds"])
        runs[BASELINE]["two_processes"] = {
            "round_seconds": [x["seconds"] for x in pair_samples],
            "builds_per_second": CONCURRENT / best["seconds"],
            "cores_busy": best["process_cpu"] / best["seconds"],
            "cpu_per_build": best["process_cpu"] / CONCURRENT,
            "digests": best["digests"]}
    for config in configs:
        run = runs[config.name]
        samples = config.samples["throughput"]
        rounds = [x["seconds"] for x in samples]
        best = min(samples, key=lambda x: x["seconds"])
        digests = {d for x in samples for d in x["digests"]}
        run["throughput"] = {
            "mesh": THROUGHPUT_MESH, "builds": CONCURRENT, "round_seconds": rounds,
            "best_seconds": best["seconds"], "builds_per_second": CONCURRENT / best["seconds"],
            "median_builds_per_second": CONCURRENT / float(np.median(rounds)),
            "cores_busy": best["process_cpu"] / best["seconds"],
            "cpu_per_build": best["process_cpu"] / CONCURRENT,
            "build_thread_cpu_per_build": best["build_thread_cpu"] / CONCURRENT,
            "cores_busy_rounds": [x["process_cpu"] / x["seconds"] for x in samples],
            "identical": len(digests) == 1, "digests": sorted(digests),
            "builds_per_device": samples[-1]["builds_per_device"]}
        run["latency"] = {"mesh": LATENCY_MESH}
        for kind in config.kinds:
            kind_samples = config.samples[kind]
            fastest = min(kind_samples, key=lambda x: x["seconds"])
            run["latency"][kind] = {
                **fastest, "samples": [x["seconds"] for x in kind_samples],
                "best_seconds": fastest["seconds"],
                "median_seconds": float(np.median([x["seconds"] for x in kind_samples])),
                "digests": sorted({x["digest"] for x in kind_samples})}
        run["round_uptimes"] = uptimes
    return runs


def _ms(seconds: float) -> str:
    return f"{1000 * seconds:.0f}"


def _pool_device(run: dict[str, Any]) -> str:
    """Which device the policy's igea_loop1 build ran on."""
    lat = run["latency"]["policy"]
    if lat.get("shared_tasks"):
        return f"shared ({lat['devices_used']})"
    if lat.get("pool_device") == -1:
        parent = run.get("parent") or {}
        return f"parent ({parent.get('compute_units', '?')} CU)"
    index = lat.get("pool_device")
    units = next((d["compute_units"] for d in run["devices"] if d["index"] == index), "?")
    return f"device {index} ({units} CU)"


def paired_ratio(runs: dict[str, dict[str, Any]], name: str) -> float:
    """Median over rounds of (the policy's build in ``name``) / (the 1-device service's build
    of the same round): a burst of load that lasts a round hits both."""
    policy = runs[name]["latency"]["policy"]["samples"]
    service = runs[BASELINE]["latency"]["unshared"]["samples"]
    return float(np.median([p / s for p, s in zip(policy, service, strict=True)]))


def report(runs: dict[str, dict[str, Any]], meta: dict[str, Any], out: Path,
           plot: bool) -> list[str]:
    """Write multidevice.md, .json (and the plot); returns the target lines."""
    verdicts = target_verdicts(runs)
    sections = [
        ("Targets", "\n".join(f"- {v}" for v in verdicts) + "\n"),
        ("Results", results_table(runs)),
        ("Samples", samples_text(runs)),
        ("Where the time goes", analysis(runs, meta)),
        ("Method", method_text(meta)),
    ]
    write_report(out / "multidevice.md", "Multi-device builds", sections, preamble(meta))
    write_json(out / "multidevice.json", {"meta": meta, "runs": runs, "verdicts": verdicts})
    if plot:
        draw(runs, out / "multidevice.png")
    return verdicts


def target_verdicts(runs: dict[str, dict[str, Any]]) -> list[str]:
    """PASS / FAIL / INFO lines: throughput, one large build, the noise, identical bytes."""
    one, subs = runs[BASELINE], runs["2 sub-devices"]
    base_tp = one["throughput"]["builds_per_second"]
    service = one["latency"]["unshared"]
    base_lat = service["best_seconds"]
    verdicts: list[str] = []

    ratio = subs["throughput"]["builds_per_second"] / base_tp
    median = (subs["throughput"]["median_builds_per_second"]
              / one["throughput"]["median_builds_per_second"])
    verdicts.append(f"{'PASS' if ratio >= THROUGHPUT_TARGET else 'FAIL'}: throughput with 2 "
                    f"sub-devices {subs['throughput']['builds_per_second']:.2f} builds/s = "
                    f"{ratio:.2f}× that of 1 device ({base_tp:.2f} builds/s; best rounds, "
                    f"{median:.2f}× median against median); target ≥ {THROUGHPUT_TARGET}×")
    for name in ("2 sub-devices", "2 pthread devices"):
        lat = runs[name]["latency"]["policy"]["best_seconds"]
        verdicts.append(f"{'PASS' if lat <= base_lat else 'FAIL'}: {LATENCY_MESH} with {name} "
                        f"(the policy: {_pool_device(runs[name])}) {_ms(lat)} ms vs "
                        f"{_ms(base_lat)} ms for the 1-device service's build "
                        f"({lat / base_lat:.2f}×, best against best; median of the per-round "
                        f"ratios {paired_ratio(runs, name):.2f}×); target ≤ 1.00×")
    same = one["latency"]["policy"]["best_seconds"]
    verdicts.append(f"INFO: noise yardstick: in the 1-device configuration the policy's build is "
                    f"the same call as the 1-device service's (same process, same device): "
                    f"{_ms(same)} ms vs {_ms(base_lat)} ms ({same / base_lat:.2f}× best against "
                    f"best, {paired_ratio(runs, BASELINE):.2f}× median per round)")
    policy = {d for r in runs.values() for d in r["latency"]["policy"]["digests"]}
    policy |= set(service["digests"])
    shared = {d for r in runs.values() for d in r["latency"]["shared"]["digests"]}
    small = {d for r in runs.values() for d in r["throughput"]["digests"]}
    small |= set(one.get("two_processes", {}).get("digests", []))
    same = len(policy) == 1 and len(shared) == 1 and len(small) == 1
    verdicts.append(f"{'PASS' if same else 'FAIL'}: byte-identical {LATENCY_MESH} arrays in "
                    f"every configuration and sample: the policy's builds and the 1-device "
                    f"service's ({len(policy)} distinct), the forced shared builds "
                    f"({len(shared)} distinct); identical {THROUGHPUT_MESH} trees in every "
                    f"throughput build ({len(small)} distinct)")
    return verdicts


def results_table(runs: dict[str, dict[str, Any]]) -> str:
    """One row per configuration, and the 1-device service's build under it."""
    one = runs[BASELINE]
    base_tp = one["throughput"]["builds_per_second"]
    service = one["latency"]["unshared"]
    base_lat = service["best_seconds"]
    rows = []
    for name, r in runs.items():
        tp, lat, sh = r["throughput"], r["latency"]["policy"], r["latency"]["shared"]
        rows.append([name, len(r["devices"]),
                     "+".join(str(d["compute_units"]) for d in r["devices"]),
                     f"{tp['builds_per_second']:.2f}", f"{tp['builds_per_second'] / base_tp:.2f}×",
                     f"{tp['cores_busy']:.2f}", f"{1000 * tp['cpu_per_build']:.1f}",
                     _pool_device(r), _ms(lat["best_seconds"]),
                     f"{lat['best_seconds'] / base_lat:.2f}×",
                     _ms(sh["best_seconds"]), f"{sh['best_seconds'] / base_lat:.2f}×",
                     _ms(sh["top"]), _ms(sh["forests"]), _ms(sh["stitch"])])
    table = markdown_table(
        ["configuration", "devices", "compute units", "builds/s (16× bunny)", "vs 1 device",
         "cores busy", "CPU ms per build", "policy builds on", "igea_loop1 ms (policy)",
         "vs 1-device service", "forced shared ms", "vs 1-device service", "top ms",
         "forests ms", "stitch ms"], rows)
    table += (f"\nThe 1-device service's build (`engine.build(tri, device=...)`, unshared): "
              f"{_ms(base_lat)} ms best, {_ms(service['median_seconds'])} ms median; SAH cost "
              f"{service['sah_cost']:.6f} (forced shared: "
              f"{one['latency']['shared']['sah_cost']:.6f}, same decisions in another node "
              "order).\n")
    return table


def samples_text(runs: dict[str, dict[str, Any]]) -> str:
    """Every sample of every configuration, and the load before each round."""
    service = runs[BASELINE]["latency"]["unshared"]
    samples = markdown_table(
        ["configuration", "throughput rounds (s)", "cores busy per round",
         "igea_loop1 policy (s)", "forced shared (s)"],
        [[name, ", ".join(f"{s:.3f}" for s in r["throughput"]["round_seconds"]),
          ", ".join(f"{c:.2f}" for c in r["throughput"]["cores_busy_rounds"]),
          ", ".join(f"{s:.3f}" for s in r["latency"]["policy"]["samples"]),
          ", ".join(f"{s:.3f}" for s in r["latency"]["shared"]["samples"])]
         for name, r in runs.items()])
    samples += ("\n1-device service's build samples (s): "
                + ", ".join(f"{s:.3f}" for s in service["samples"]) + "\n")
    uptimes = next(iter(runs.values()))["round_uptimes"]
    samples += "\n`uptime` before each round:\n\n" + "\n".join(
        f"{i + 1}. `{u}`" for i, u in enumerate(uptimes)) + "\n"
    return samples


def preamble(meta: dict[str, Any]) -> str:
    """The commit, the time, the machine's load at the start and the end, the note."""
    code = f" (`--code {meta['code']}`)" if meta["code"] else " (working tree)"
    note = f"\n\n{meta['note']}" if meta.get("note") else ""
    return (f"Commit `{meta['code_sha'][:12]}`{code}, {meta['time']}. Machine: "
            f"{meta['load_start']['cpus']} CPUs, shared with other engineers.\n\n"
            f"`uptime` at start: `{meta['load_start']['uptime']}`\n\n"
            f"`uptime` at end: `{meta['load_end']['uptime']}`{note}\n")


def analysis(runs: dict[str, dict[str, Any]], meta: dict[str, Any]) -> str:
    """"Where the time goes": throughput, one large build, the noise, more devices."""
    cpus = int(meta["load_start"]["cpus"])
    parts = [throughput_analysis(runs, cpus), latency_analysis(runs),
             noise_analysis(runs, cpus), scaling_analysis(runs)]
    return "\n\n".join(parts) + "\n"


def throughput_analysis(runs: dict[str, dict[str, Any]], cpus: int) -> str:
    """Throughput: CPU per build against the cores there are."""
    one = runs[BASELINE]
    tp1, prof1 = one["throughput"], one["profile"]
    ceiling = cpus / tp1["cpu_per_build"]
    lines = [
        f"**Throughput (16× {THROUGHPUT_MESH}).** One bunny build on the whole device "
        f"(`build_on_device`, median of {PROFILE_REPEATS}): {_ms(prof1['build'])} ms wall, of "
        f"which {prof1['n_levels']:.0f} levels {_ms(prof1['levels'])} ms and the subtree launch "
        f"{_ms(prof1['subtrees'])} ms; the calling thread used {_ms(prof1['host_thread_cpu'])} "
        f"ms of CPU (launches, blocking reads of each level's counts, numpy) and the other "
        f"threads — PoCL's {prof1['threads_with_cpu']} worker threads — "
        f"{_ms(prof1['other_threads_cpu'])} ms; then the float64 statistics on the host "
        f"{prof1['stats'] * 1000:.1f} ms with the device idle. Through the scheduler one device "
        f"keeps {tp1['cores_busy']:.2f} of the {cpus} cores busy: "
        f"{1000 * tp1['cpu_per_build']:.1f} ms of CPU per build "
        f"({1000 * tp1['build_thread_cpu_per_build']:.1f} ms in the build thread, the rest in "
        f"PoCL's workers), so {cpus} fully busy cores cap the throughput at "
        f"{cpus} / {1000 * tp1['cpu_per_build']:.1f} ms ≈ {ceiling:.0f} builds/s = "
        f"{ceiling / tp1['builds_per_second']:.2f}× one device, whatever the devices: what one "
        f"device leaves idle is {cpus - tp1['cores_busy']:.2f} cores."]
    for name in ("2 sub-devices", "2 pthread devices"):
        r = runs[name]
        tp, prof = r["throughput"], r["profile"]
        lines.append(
            f"**{name}**: {tp['builds_per_second']:.2f} builds/s "
            f"({tp['builds_per_second'] / tp1['builds_per_second']:.2f}×), "
            f"{tp['cores_busy']:.2f} cores busy, {1000 * tp['cpu_per_build']:.1f} ms of CPU per "
            f"build; one bunny build alone on device 0 "
            f"({prof['device']['compute_units']} CU): {_ms(prof['build'])} ms wall, "
            f"{_ms(prof['other_threads_cpu'])} ms of CPU in {prof['threads_with_cpu']} PoCL "
            "worker threads (shares "
            + "/".join(f"{x:.0%}" for x in prof.get("thread_shares", [])) + ").")
    pair = one.get("two_processes")
    if pair:
        lines.append(
            f"**Two processes of 1 device** (the reference for what 2 cores can give: 8 builds "
            "in each of two processes at once, each with its own PoCL workers and its own GIL): "
            f"{pair['builds_per_second']:.2f} builds/s "
            f"({pair['builds_per_second'] / tp1['builds_per_second']:.2f}× one device), "
            f"{pair['cores_busy']:.2f} cores busy, {1000 * pair['cpu_per_build']:.1f} ms of CPU "
            "per build.")
    lines.append(
        "Two devices overlap one build's host work (the statistics, the Python between "
        "launches, the waits on each level's counts) with the other's kernels, and that is "
        "all they can add: PoCL runs every device and sub-device of the process on one pool "
        "of worker threads (one per core; a 1-compute-unit sub-device's build still uses "
        "both), so the second device brings no cores, only a second stream of commands; "
        "the two streams then also contend for the same workers, caches and the GIL, which "
        "raises the CPU per build. The 1.3× target needs "
        f"{THROUGHPUT_TARGET * tp1['builds_per_second']:.1f} builds/s, i.e. at most "
        f"{1000 * cpus / (THROUGHPUT_TARGET * tp1['builds_per_second']):.1f} ms of CPU per "
        f"build on {cpus} cores that nothing else uses.")
    return "\n\n".join(lines)


def latency_analysis(runs: dict[str, dict[str, Any]]) -> str:
    """One large build: the policy's, and what sharing it across devices would cost."""
    one = runs[BASELINE]
    service = one["latency"]["unshared"]
    shared1 = one["latency"]["shared"]
    total1 = shared1["best_seconds"]

    def phases(lat: dict[str, Any]) -> str:
        return (f"levels {_ms(lat['levels'])}, subtrees {_ms(lat['subtrees'])}, download "
                f"{_ms(lat['download'])} ms")

    phase_lines = "; ".join(
        f"{name} policy {phases(r['latency']['policy'])}" for name, r in runs.items()
        if "levels" in r["latency"]["policy"])
    return (
        f"**One large build.** The policy builds {LATENCY_MESH} unshared on the device with "
        "the most compute — the parent device for 2 sub-devices, device 0 for 2 pthread "
        "devices (each already has every core) — which is the very build the 1-device "
        f"service makes ({_ms(service['best_seconds'])} ms best here): the configurations "
        "differ only by noise. Forced sharing (information): on 1 device "
        f"{_ms(total1)} ms = top {_ms(shared1['top'])} ms ({shared1['top'] / total1:.0%}, "
        f"{shared1['top_levels']} levels down to {shared1['shared_tasks']} tasks of ≤ T/64), "
        f"forests {_ms(shared1['forests'])} ms ({shared1['forests'] / total1:.0%}), stitch + "
        f"device cost sums {_ms(shared1['stitch'])} ms ({shared1['stitch'] / total1:.0%}), "
        f"the rest ({_ms(total1 - shared1['top'] - shared1['forests'] - shared1['stitch'])} ms)"
        " the float64 statistics; "
        + "; ".join(
            f"{name} {_ms(r['latency']['shared']['best_seconds'])} ms (forests "
            f"{_ms(r['latency']['shared']['forests'])} ms, "
            f"{r['latency']['shared']['forests'] / shared1['forests']:.2f}× the 1-device "
            "forests)" for name, r in runs.items() if name != BASELINE)
        + ". The forests do not get faster on a second device of the same cores, and the "
        "decomposition (top phase, a second upload per forest, the host stitch) costs "
        f"{(total1 / service['best_seconds'] - 1):.0%} over the unshared build. Phases of "
        f"the fastest samples: 1-device service {phases(service)}; {phase_lines} (the same "
        "kernels on the same cores: a difference confined to the subtree launch and the "
        "download, the phases that first write freshly allocated memory, points at page "
        "faults and huge-page compaction on this loaded machine, i.e. at the process's "
        "memory state, not at the device).")


def noise_analysis(runs: dict[str, dict[str, Any]], cpus: int) -> str:
    """How far apart the samples of the same build are within the run."""
    service = runs[BASELINE]["latency"]["unshared"]

    def spread(samples: list[float]) -> float:
        return max(samples) / min(samples)

    spreads = {name: spread(r["latency"]["policy"]["samples"]) for name, r in runs.items()}
    spreads["1-device service"] = spread(service["samples"])
    tp_spreads = {name: spread(r["throughput"]["round_seconds"]) for name, r in runs.items()}
    return (
        "**Noise.** Slowest/fastest sample of the same build within this run: "
        + ", ".join(f"{name} {x:.2f}×" for name, x in spreads.items())
        + f" ({LATENCY_MESH}, policy); "
        + ", ".join(f"{name} {x:.2f}×" for name, x in tp_spreads.items())
        + " (throughput rounds). Differences between configurations smaller than that "
        f"spread are not significant; load averages above {cpus} on this {cpus}-core machine "
        "mean another process held a core for much of the run (see `uptime` above).")


def scaling_analysis(runs: dict[str, dict[str, Any]]) -> str:
    """More devices: Amdahl's law over the 1-device shared build's parts."""
    service = runs[BASELINE]["latency"]["unshared"]
    shared1 = runs[BASELINE]["latency"]["shared"]
    total1 = shared1["best_seconds"]
    serial = shared1["top"] + shared1["stitch"]
    rest = total1 - serial - shared1["forests"]
    expect = ", ".join(
        f"{n} devices ≈ {_ms(serial + shared1['forests'] / n + rest)} ms" for n in (2, 4, 8))
    return (
        "**More devices.** On CPU devices of one host the answer is the policy's: a large "
        "build runs on one device with all the cores, and more devices (sub-devices, pthread "
        "devices) change nothing; throughput gains at most what one device leaves idle "
        "(above). Sharing pays where each device brings its own cores (GPUs, other machines' "
        "devices): with the serial part (top + stitch, "
        f"{serial / total1:.0%} of the 1-device shared build here) fixed and the forests "
        "divided evenly (`assign_tasks` balances primitive counts; "
        f"~{shared1['shared_tasks']} tasks are enough for 8 devices), Amdahl's law gives "
        f"{expect} for devices each as fast as this one — at best "
        f"{total1 / (serial + rest):.1f}× the 1-device shared build, and it beats the unshared "
        f"build ({_ms(service['best_seconds'])} ms) only once the forests' share outweighs "
        "the decomposition's cost. Small builds scale with devices that bring cores: each "
        "build stays on one device, so N such devices run N builds at once.")


def method_text(meta: dict[str, Any]) -> str:
    return (
        f"`python bench/bench_multidevice.py{' --code ' + meta['code'] if meta['code'] else ''}"
        f" --repeats {meta['repeats']}`. Each configuration runs in its own worker "
        "subprocess (`CLBVH_SHARE` unset); after the warm-ups, the repeats are interleaved "
        "rounds (each round measures every configuration once, the order of the "
        "configurations and of each one's igea_loop1 builds rotated). "
        f"Throughput: {CONCURRENT} concurrent `Scheduler.submit` of {THROUGHPUT_MESH} "
        "(default options) on an in-process scheduler over the real devices, after each "
        "device's warm-up build and one untimed round; builds/s = 16 / wall time of the "
        "best round; cores busy = the process's CPU time (all threads) / wall time of that "
        "round; CPU per build = its CPU time / 16. Profile: `build_on_device` of "
        f"{THROUGHPUT_MESH} on device 0, {PROFILE_REPEATS} times, per-thread CPU from "
        "`/proc/self/task`, then `stats.tree_statistics`; medians. "
        f"Latency: {LATENCY_MESH} wall time including the host statistics, one warm-up, best "
        "of the repeats, of `engine.build(tri, devices=pool)` (the policy, what the service "
        "does with that pool), of the same with `multidevice.SHARE = \"always\"` (forced "
        "sharing; phases from `stats['phase_seconds']` of its best run, `stitch` including "
        "the device cost sums), and in the 1-device configuration of `engine.build(tri, "
        "device=...)` — what a one-device service does, the baseline. Every build's seven "
        "arrays are hashed (sha1) and compared. The machine is shared: compare figures "
        "within one run.\n")


def draw(runs: dict[str, dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(runs)
    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 4))
    tps = [runs[n]["throughput"]["builds_per_second"] for n in names]
    left.bar(names, tps, color=["#777", "#2a7", "#27a"])
    left.axhline(tps[0] * THROUGHPUT_TARGET, ls=":", color="k", label="1.3× 1 device")
    for i, n in enumerate(names):
        left.annotate(f"{runs[n]['throughput']['cores_busy']:.2f} cores busy", (i, tps[i]),
                      ha="center", va="bottom", fontsize=7)
    left.set_ylabel(f"builds/s ({CONCURRENT}× {THROUGHPUT_MESH})")
    left.legend(loc="lower right", fontsize=8)
    service = 1000 * runs[BASELINE]["latency"]["unshared"]["best_seconds"]
    x = np.arange(len(names))
    policy = [1000 * runs[n]["latency"]["policy"]["best_seconds"] for n in names]
    right.bar(x - 0.2, policy, width=0.4, color="#2a7", label="policy (what the service does)")
    bottom = np.zeros(len(names))
    for phase, colour in (("top", "#c63"), ("forests", "#39c"), ("stitch", "#999")):
        values = np.array([1000 * runs[n]["latency"]["shared"][phase] for n in names])
        right.bar(x + 0.2, values, width=0.4, bottom=bottom, color=colour,
                  label=f"forced shared: {phase}")
        bottom += values
    totals = [1000 * runs[n]["latency"]["shared"]["best_seconds"] for n in names]
    right.scatter(x + 0.2, totals, color="k", zorder=3, s=12, label="forced shared: wall")
    right.axhline(service, ls=":", color="k", label="1-device service")
    right.set_xticks(x, names)
    right.set_ylabel(f"{LATENCY_MESH} build, ms (best)")
    right.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    for axis in (left, right):
        axis.tick_params(axis="x", labelsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats (default 5)")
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
                            "load_start": machine_load(),
                            "note": args.note or ""}
    meta["code_sha"] = code_sha or meta["git"]["commit"]
    runs = measure(names, args.repeats, code_root)
    meta["load_end"] = machine_load()
    if set(names) != set(CONFIGS):
        print(json.dumps(runs, indent=1))
        return 0
    for line in report(runs, meta, args.out, plot=not args.no_plot):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
