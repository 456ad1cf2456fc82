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
    files = [name for name in tracked_text_files() if name != THIS_FILE]
    assert len(files) > 50  # the listing worked
    offenders = {name: lines for name in files if (lines := offending_lines(name))}
    assert not offenders, "machine paths or process lists (use paths relative to the " \
        "repository; see bench/README.md):\n" + "\n".join(
            f"{name}:{line}" for name, lines in offenders.items() for line in lines[:5])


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


def _bench_common():
    """``bench/common.py``, loaded by path (bench/ is not a package)."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location("_clbvh_bench_common",
                                                  REPO / "bench" / "common.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_the_bench_writers_name_paths_relative_to_the_repository(tmp_path: Path) -> None:
    import json
    import tempfile

    common = _bench_common()
    sha = "0123456789abcdef0123456789abcdef01234567"
    corpus = REPO.parent / "shared" / "meshes"
    snapshot = Path(tempfile.gettempdir()) / f"clbvh-{sha}-x1y2" / "clbvh" / "service" / "a.py"
    scratch = Path(tempfile.gettempdir()) / "clbvh-bench-inst-q" / "hits.npy"
    text = (f"* corpus: `{corpus}`\n* mesh: {corpus / 'bunny.ply'}\n* module: {snapshot}\n"
            f"* python: {REPO / '.venv' / 'bin' / 'python'}\n* scratch: {scratch}\n"
            "* served at http://127.0.0.1:8000/ready, CPU from /proc/stat\n")
    report = common.write_report(tmp_path / "r.md", "title", [("Paths", text)])
    data = json.loads(common.write_json(tmp_path / "r.json", {
        "corpus": corpus, "lines": text.splitlines(), str(corpus): 1}).read_text())
    written = report.read_text()
    assert "* corpus: `../shared/meshes`" in written
    assert "* mesh: ../shared/meshes/bunny.ply" in written
    assert f"* module: {sha}:service/a.py" in written
    assert "* python: .venv/bin/python" in written
    if REPO.parent != Path(tempfile.gettempdir()):  # else it is near the repository: ../
        assert "* scratch: $TMPDIR/clbvh-bench-inst-q/hits.npy" in written
    assert "http://127.0.0.1:8000/ready, CPU from /proc/stat" in written  # not paths here
    assert data["corpus"] == "../shared/meshes" and "../shared/meshes" in data
    assert data["lines"][2] == f"* module: {sha}:service/a.py"
    assert not MACHINE_FOLDER.search(written) and not MACHINE_FOLDER.search(json.dumps(data))
