"""Run a fuzz target with atheris (libFuzzer) under a time and a memory bound.

    python -m tests.fuzz --list
    python -m tests.fuzz mesh-ply --seconds 60          # one target
    python -m tests.fuzz --all --seconds 600            # every target, one after another
    python -m tests.fuzz wire -- -runs=100000           # extra libFuzzer flags after --

Run from the repository root. New inputs the fuzzer finds go to a scratch corpus (or
``--corpus DIR``), never into the committed seeds; a contract violation (see
``targets.py``) stops the run with the traceback and writes the input to
``--artifacts`` (default: the current directory) as ``crash-<sha1>``. The exit status is
0 when the run ended without one.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

SEEDS = Path(__file__).resolve().parent / "seeds"


def _arguments(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m tests.fuzz", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("target", nargs="?", help="a target name (--list shows them)")
    parser.add_argument("--list", action="store_true", help="list the targets")
    parser.add_argument("--all", action="store_true", help="run every target in turn")
    parser.add_argument("--seconds", type=int, default=60, help="run time per target")
    parser.add_argument("--memory-mb", type=int, default=3072,
                        help="address-space limit of the process (RLIMIT_AS)")
    parser.add_argument("--input-timeout", type=int, default=10,
                        help="seconds one input may take before it counts as a hang")
    parser.add_argument("--corpus", type=Path, help="where new inputs go (default: scratch)")
    parser.add_argument("--artifacts", type=Path, default=Path("."),
                        help="where a crashing input is written")
    parser.add_argument("libfuzzer", nargs="*", help="extra libFuzzer flags (after --)")
    return parser.parse_args(argv)


def _run_all(args: argparse.Namespace) -> int:
    from .targets import TARGETS

    failed = []
    for name in TARGETS:
        command = [sys.executable, "-m", "tests.fuzz", name, "--seconds", str(args.seconds),
                   "--memory-mb", str(args.memory_mb), "--input-timeout",
                   str(args.input_timeout), "--artifacts", str(args.artifacts),
                   "--", *args.libfuzzer]
        print(f"== {name}", flush=True)
        if subprocess.run(command, check=False).returncode != 0:
            failed.append(name)
    print("failed: " + (", ".join(failed) if failed else "none"))
    return 1 if failed else 0


def _fuzz(args: argparse.Namespace, corpus: Path) -> None:
    import atheris

    with atheris.instrument_imports(include=["clbvh"]):
        # Everything the targets reach, imported here so that it is instrumented.
        import clbvh.client.wire
        import clbvh.service.engine.refit
        import clbvh.service.input.meshio
        import clbvh.service.input.scenes  # noqa: F401

        from .targets import HIDDEN, TARGETS, check
    if args.target not in {**TARGETS, **HIDDEN}:
        sys.exit(f"unknown fuzz target {args.target!r}; --list shows them")
    target = {**TARGETS, **HIDDEN}[args.target]
    seeds = SEEDS / args.target
    flags = [f"-max_total_time={args.seconds}", f"-timeout={args.input_timeout}",
             f"-rss_limit_mb={args.memory_mb}", f"-artifact_prefix={args.artifacts}/",
             "-print_final_stats=1", *args.libfuzzer]
    replay = [a for a in args.libfuzzer if not a.startswith("-")]  # files: run just those
    corpora = [] if replay else [str(corpus)] + ([str(seeds)] if seeds.is_dir() else [])

    def one_input(data: bytes) -> None:
        check(target, data)

    atheris.Setup([sys.argv[0], *flags, *corpora], one_input)
    atheris.Fuzz()  # exits the process


def main(argv: list[str] | None = None) -> int:
    args = _arguments(sys.argv[1:] if argv is None else argv)
    if args.list or args.all or args.target is None:
        from .targets import TARGETS  # not instrumented: nothing is fuzzed in this process

        if args.all:
            return _run_all(args)
        print("\n".join(TARGETS))
        return 0
    limit = args.memory_mb << 20
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    if args.corpus is not None:
        args.corpus.mkdir(parents=True, exist_ok=True)
        _fuzz(args, args.corpus)
    with tempfile.TemporaryDirectory(prefix="clbvh-fuzz-") as scratch:
        _fuzz(args, Path(scratch))
    return 0


if __name__ == "__main__":
    sys.exit(main())
