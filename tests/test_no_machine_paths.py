"""No tracked file names one machine's folders or lists its processes.

The repository is read on other machines: paths in code, docs and the committed benchmark
reports are relative to the repository (``../shared/meshes``), and a report says how busy
the machine was with its load average, not with a process list (``bench/README.md``).
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
THIS_FILE = Path(__file__).resolve().relative_to(REPO).as_posix()  # it spells the patterns

#: A folder of one machine: not preceded by a name character or a dot, so ``../work/`` and
#: ``a/tmp/`` (relative) pass, ``file:///tmp/`` does not.
MACHINE_FOLDER = re.compile(r"(?<![\w.~$-])/(?:work|tmp|root|home)/")
#: What a process list leaves in a report: the old heading, its JSON keys, ``ps`` itself.
PROCESS_LIST = re.compile(r"Busiest processes|\bbusy_(?:start|end)\b|--sort=-?pcpu"
                          r"|\bps[\"']?(?:,\s*[\"']|\s+)(?:-e|aux\b)")

#: The only lines allowed to name such a folder: (file, line pattern, why).
ALLOWED: list[tuple[str, re.Pattern[str], str]] = [
    ("docker/Dockerfile", re.compile(r"^WORKDIR /home/clbvh\s*$"),
     "the image's own home folder, inside the container, not this machine's"),
]

#: Files regenerated on another branch, whose fix lands at merge: each must still fail here
#: (``test_pending_files_still_need_their_fix``), so the entry goes once it is clean.
PENDING = {
    "bench/results/build.md": "rewritten by the engine's bench_build.py run",
    "bench/results/build.json": "rewritten by the engine's bench_build.py run",
}


def tracked_text_files() -> list[str]:
    """Every file git tracks that reads as text (binary files such as PNGs are skipped)."""
    try:
        listing = subprocess.run(["git", "-C", str(REPO), "ls-files", "-z"], capture_output=True,
                                 check=True, timeout=60).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    files = []
    for name in listing.decode().split("\0"):
        path = REPO / name
        if not name or not path.is_file():
            continue
        with open(path, "rb") as handle:
            if b"\0" in handle.read(8192):
                continue
        files.append(name)
    return files


def offending_lines(name: str) -> list[str]:
    """``line number: text`` of each line of ``name`` that names a machine folder (outside
    :data:`ALLOWED`) or carries a process-list marker."""
    text = (REPO / name).read_text(encoding="utf-8", errors="replace")
    allowed = [pattern for file, pattern, _ in ALLOWED if file == name]
    found = []
    for number, line in enumerate(text.splitlines(), 1):
        machine = MACHINE_FOLDER.search(line) and not any(p.search(line) for p in allowed)
        if machine or PROCESS_LIST.search(line):
            found.append(f"{number}: {line.strip()[:160]}")
    return found


def test_no_tracked_file_names_a_machine_folder_or_lists_processes() -> None:
    files = [name for name in tracked_text_files() if name not in PENDING and name != THIS_FILE]
    assert len(files) > 50  # the listing worked
    offenders = {name: lines for name in files if (lines := offending_lines(name))}
    assert not offenders, "machine paths or process lists (use paths relative to the " \
        "repository; see bench/README.md):\n" + "\n".join(
            f"{name}:{line}" for name, lines in offenders.items() for line in lines[:5])


@pytest.mark.parametrize("name", sorted(PENDING))
def test_pending_files_still_need_their_fix(name: str) -> None:
    if not (REPO / name).is_file():
        pytest.fail(f"{name} is gone: remove it from PENDING")
    assert offending_lines(name), f"{name} is clean now: remove it from PENDING"


@pytest.mark.parametrize(("file", "pattern", "why"), ALLOWED)
def test_every_allowed_line_is_still_there(file: str, pattern: re.Pattern[str],
                                           why: str) -> None:
    """An exception nobody needs any more is removed, not kept as a blind spot."""
    text = (REPO / file).read_text(encoding="utf-8") if (REPO / file).is_file() else ""
    assert any(pattern.search(line) for line in text.splitlines()), \
        f"{file}: no line matches {pattern.pattern!r} any more ({why}): remove the entry"


@pytest.mark.parametrize("line", [
    "* corpus: `/work/shared/meshes`", '"path": "/tmp/clbvh-1588c2bd-x/clbvh/builder.py"',
    "nohup /tmp/venv/bin/python bench/bench_build.py", "file:///root/data", "cd /home/me",
    "Busiest processes at start: `125 python`", '  "busy_end": [',
    'subprocess.run(["ps", "-eo", "pcpu,args"])', "ps aux | sort",
])
def test_the_patterns_catch_machine_paths_and_process_lists(line: str) -> None:
    assert MACHINE_FOLDER.search(line) or PROCESS_LIST.search(line)


@pytest.mark.parametrize("line", [
    "* corpus: `../shared/meshes`", "$TMPDIR/clbvh-bench-quick/build.md", "a/tmp/b",
    "1588c2bd:service/engine/builder.py", "~/clbvh", "GET /v1/bvh/{id}", "load average: 1.6",
    "Two processes of 1 device", "steps/s over /proc/stat",
])
def test_the_patterns_spare_relative_paths(line: str) -> None:
    assert not MACHINE_FOLDER.search(line) and not PROCESS_LIST.search(line)
