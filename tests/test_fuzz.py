"""Short bounded fuzz runs of every target (``tests/fuzz``): the contract holds.

Each target runs for a few seconds in its own process (``python -m tests.fuzz``, which
limits its address space with ``setrlimit`` and each input's time) under a wall-clock
timeout; any input that raises anything but the project's typed errors fails the run.
The longer run is ``python -m tests.fuzz --all --seconds 600`` (docs/FUZZING.md).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from fuzz.targets import TARGETS

REPO = Path(__file__).resolve().parent.parent
SECONDS = 2
MEMORY_MB = 3072
#: Start-up (imports, seeds) plus the run, on a shared machine.
WALL_TIMEOUT = 120


def _fuzz(target: str, artifacts: Path, seconds: int = SECONDS) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tests.fuzz", target, "--seconds", str(seconds),
         "--memory-mb", str(MEMORY_MB), "--artifacts", str(artifacts)],
        cwd=REPO, capture_output=True, text=True, timeout=WALL_TIMEOUT,
        stdin=subprocess.DEVNULL)


@pytest.mark.slow
@pytest.mark.parametrize("target", list(TARGETS))
def test_fuzz_target_keeps_the_contract(target: str, tmp_path: Path) -> None:
    run = _fuzz(target, tmp_path)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-6000:]
    assert "Done " in run.stderr, run.stderr[-3000:]
    assert not list(tmp_path.iterdir()), "the run left a crashing input"


def test_the_harness_reports_a_contract_violation(tmp_path: Path) -> None:
    run = _fuzz("_selftest", tmp_path, seconds=1)
    assert run.returncode != 0
    assert "IndexError: not a typed error" in run.stdout + run.stderr
    assert [p.name.startswith("crash-") for p in tmp_path.iterdir()] == [True]


def test_every_format_has_a_target_and_seeds() -> None:
    from clbvh.service.input.meshio import FORMATS

    assert {f"mesh-{fmt}" for fmt in FORMATS} | {"mesh-sniff"} <= set(TARGETS)
    seeds = REPO / "tests" / "fuzz" / "seeds"
    for target in TARGETS:
        files = list((seeds / target).iterdir())
        assert files and all(0 < f.stat().st_size < 64 << 10 for f in files), target
