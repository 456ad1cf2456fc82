"""Where tiny meshes should skip the device: host port vs device build, by triangle count.

Both builders give the same bytes (tests/test_hostbuild.py); this measures which is faster
for random soups of 1 to 256 triangles (the subtree kernel's range), best of N each, in the
same process. Writes bench/results/host.md and host.png; the crossover sets
``service/hostbuild.py: HOST_MAX_TRIANGLES``.

    python bench/bench_host.py [--repeats 20] [--out bench/results]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from clbvh.service.engine.builder import build_on_device
from clbvh.service.engine.device import default_device
from clbvh.service.engine.hostbuild import HOST_MAX_TRIANGLES, build_on_host
from clbvh.service.engine.options import BuildOptions

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_text  # bench/ is on sys.path (above)

SIZES = (1, 2, 4, 8, 12, 16, 24, 32, 48, 64, 128, 256)


def soup(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.random((n, 1, 3)) + 0.05 * rng.standard_normal((n, 3, 3))).astype(np.float32)


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    device, options = default_device(), BuildOptions()
    build_on_device(soup(300), options, device)  # compile
    rows = []
    for n in SIZES:
        tri = soup(n, seed=n)
        dev = best_of(lambda tri=tri: build_on_device(tri, options, device), args.repeats)
        host = best_of(lambda tri=tri: build_on_host(tri, options), args.repeats)
        rows.append((n, dev, host))
    crossover = max((n for n, dev, host in rows if host < dev), default=0)
    args.out.mkdir(parents=True, exist_ok=True)
    lines = ["# Tiny meshes: host port against the device", "",
             f"`python bench/bench_host.py --repeats {args.repeats}`; load average at the end: "
             f"{os.getloadavg()[0]:.2f}. Best of {args.repeats}, ms; same options (defaults), "
             "same output bytes.", "",
             "| triangles | device ms | host ms | host / device |", "|---:|---:|---:|---:|"]
    lines += [f"| {n} | {dev * 1e3:.3f} | {host * 1e3:.3f} | {host / dev:.2f} |"
              for n, dev, host in rows]
    lines += ["", f"Largest size where the host was faster: **{crossover}** triangles; "
              f"`HOST_MAX_TRIANGLES` = {HOST_MAX_TRIANGLES}.", ""]
    write_text(args.out / "host.md", "\n".join(lines))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        ax.loglog([r[0] for r in rows], [r[1] * 1e3 for r in rows], "o-", label="device (PoCL)")
        ax.loglog([r[0] for r in rows], [r[2] * 1e3 for r in rows], "s-", label="host port")
        ax.axvline(HOST_MAX_TRIANGLES, color="grey", ls="--", label="HOST_MAX_TRIANGLES")
        ax.set_xlabel("triangles")
        ax.set_ylabel(f"build ms (best of {args.repeats})")
        ax.set_title("Where tiny meshes skip the device")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.out / "host.png", dpi=120)
    except ImportError:
        pass
    print("\n".join(lines))


if __name__ == "__main__":
    main()
