"""Small shared helpers for the benchmarks in ``bench/`` (no clbvh imports, no side effects).

* Corpus: :func:`corpus_dir` (``$CLBVH_MESHES`` or ``<repo>/../shared/meshes``, the same rule
  as ``tests/conftest.py``), :func:`corpus_files`, :func:`resolve_meshes` (the ``--meshes``
  option), :func:`ply_triangle_count` (from the header, without loading) and
  :func:`load_mesh` (vertices, faces and the (T,3,3) float32 triangle soup, exactly as
  stored: ``process=False``, no vertex merging). Meshes are read by path, never copied.
* Timing: :func:`best_of` (warm-up runs, then the best of N) and :class:`Timing`, which also
  collects samples taken elsewhere (e.g. interleaved rounds) with :meth:`Timing.add`.
* Output: :func:`markdown_table`, :func:`write_report` (a Markdown file of sections),
  :func:`write_json` (numpy-safe), :func:`write_text`, :func:`machine_load` (load averages,
  no process lists), :func:`git_state`.
* Portable names: reports are committed, so they name no machine's folders.
  :func:`portable_path` gives a path relative to the repository (``../shared/meshes``), a
  code snapshot's file as ``<commit>:<path in the tree>``, anything else in the temp or
  home folder as ``$TMPDIR/...`` or ``~/...``; every writer above passes its text through
  :func:`portable_text`, which does that to each absolute path in it.
* Code under test: :func:`code_snapshot` extracts ``service/``, ``client/`` and
  ``kernels/`` of a git revision as a ``clbvh`` package in a temp folder; put that folder
  first on ``sys.path`` *before* importing ``clbvh`` to benchmark committed code while
  others edit the working tree (the editable install's finder comes after ``sys.path``).

Run a benchmark from the repository root, e.g. ``python bench/bench_build.py``; scripts
import this module as ``from common import ...`` (``bench/`` is on ``sys.path`` then).
"""

from __future__ import annotations

import atexit
import hashlib
import io
import json
import math
import os
import re
import shutil
import subprocess
import tarfile
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

import numpy as np

REPO = Path(__file__).resolve().parent.parent

T = TypeVar("T")


# --------------------------------------------------------------------------- corpus


def corpus_dir() -> Path:
    """``$CLBVH_MESHES`` or ``<repo>/../shared/meshes`` (as ``tests/conftest.py``)."""
    return Path(os.environ.get("CLBVH_MESHES", REPO.parent / "shared" / "meshes")).resolve()


def corpus_files() -> list[Path]:
    """Every ``*.ply`` of the corpus, sorted by name (empty if the folder is missing)."""
    folder = corpus_dir()
    return sorted(folder.glob("*.ply")) if folder.is_dir() else []


def resolve_meshes(spec: str | None) -> list[Path]:
    """The meshes a comma-separated ``--meshes`` value names: corpus file names (``bunny.ply``
    or ``bunny``) or paths. ``None`` or ``""``: the whole corpus."""
    if not spec:
        files = corpus_files()
        if not files:
            raise FileNotFoundError(f"no *.ply in {corpus_dir()} (set CLBVH_MESHES)")
        return files
    found: list[Path] = []
    for item in (part.strip() for part in spec.split(",")):
        if not item:
            continue
        candidates = [Path(item), corpus_dir() / item, corpus_dir() / f"{item}.ply"]
        path = next((c for c in candidates if c.is_file()), None)
        if path is None:
            raise FileNotFoundError(f"mesh {item!r} not found (looked in {corpus_dir()})")
        found.append(path.resolve())
    return found


def ply_triangle_count(path: Path) -> int | None:
    """Face count from a PLY header (``element face N``), or None if it is not a PLY."""
    with open(path, "rb") as handle:
        if handle.readline().strip() != b"ply":
            return None
        for _ in range(200):
            line = handle.readline()
            if not line or line.strip() == b"end_header":
                break
            parts = line.split()
            if len(parts) == 3 and parts[0] == b"element" and parts[1] == b"face":
                return int(parts[2])
    return None


@dataclass
class Mesh:
    """A mesh as stored: float32 vertices (V,3), uint32 faces (F,3)."""

    name: str
    path: Path
    vertices: np.ndarray
    faces: np.ndarray

    @property
    def triangle_count(self) -> int:
        return int(self.faces.shape[0])

    @property
    def triangles(self) -> np.ndarray:
        """(T,3,3) C-contiguous float32 triangle soup (what ``clbvh`` builds over)."""
        return np.ascontiguousarray(self.vertices[self.faces], dtype=np.float32)


def load_mesh(path: Path) -> Mesh:
    """Load any trimesh format without processing (no merging, no reordering)."""
    import trimesh

    mesh = trimesh.load(path, force="mesh", process=False)
    return Mesh(name=Path(path).name, path=Path(path),
                vertices=np.ascontiguousarray(mesh.vertices, dtype=np.float32),
                faces=np.ascontiguousarray(mesh.faces, dtype=np.uint32))


# --------------------------------------------------------------------------- portable names

#: ``code_snapshot``'s folder: ``clbvh-<commit>-<random>/clbvh/<path in the tree>``.
_SNAPSHOT = re.compile(r"clbvh-(?P<sha>[0-9a-f]{8,40})-[^/]+(?:/clbvh)?(?:/(?P<rest>.*))?")
#: An absolute path inside text: a slash not preceded by a name character, a dot or a slash
#: (so not ``a/b``, ``../x`` nor the ``//`` of a URL), then one or more path components.
_ABSOLUTE = re.compile(r"(?<![\w.~$/-])(?:/[\w.+@%=-]+)+/?")


def _under(path: Path, folder: Path) -> str | None:
    """``path`` relative to ``folder`` as a POSIX string (``""`` for the folder itself),
    or None when it is not inside it."""
    try:
        inside = path.relative_to(folder).as_posix()
    except ValueError:
        return None
    return "" if inside == "." else inside


def portable_path(path: Path | str) -> str:
    """How a committed report names ``path``: the same text on every machine.

    Relative paths stay as given. Inside the repository or its parent folder: relative to
    the repository (``service/engine/builder.py``, ``../shared/meshes/bunny.ply``). A file of
    a :func:`code_snapshot`: ``<commit>:<path in the tree>``. Elsewhere in the temp or home
    folder: ``$TMPDIR/...`` or ``~/...``. Any other absolute path (``/proc``) stays.
    """
    text = os.fspath(path)
    if not os.path.isabs(text):
        return Path(text).as_posix()
    target = Path(os.path.normpath(text))
    temp = Path(tempfile.gettempdir())
    for folder in dict.fromkeys([temp, temp.resolve()]):
        inside = _under(target, folder)
        match = _SNAPSHOT.fullmatch(inside) if inside else None
        if match:
            return match["sha"] + (f":{match['rest']}" if match["rest"] else "")
    near = REPO.parent if REPO.parent != Path(REPO.anchor) else REPO
    if _under(target, near) is not None:
        return Path(os.path.relpath(target, REPO)).as_posix()
    for folder, label in ((temp, "$TMPDIR"), (temp.resolve(), "$TMPDIR"), (Path.home(), "~")):
        if folder == Path(folder.anchor):  # HOME=/ would swallow every path
            continue
        inside = _under(target, folder)
        if inside is not None:
            return f"{label}/{inside}" if inside else label
    return text


def portable_text(text: str) -> str:
    """``text`` with every absolute path in it replaced by its :func:`portable_path`."""

    def replace(match: re.Match[str]) -> str:
        found = match[0]
        name = portable_path(found)
        return name + "/" if found.endswith("/") and not name.endswith("/") else name

    return _ABSOLUTE.sub(replace, text)


# --------------------------------------------------------------------------- timing


@dataclass
class Timing(Generic[T]):
    """Samples in seconds; ``best`` is the minimum, ``result`` the value of the best run."""

    samples: list[float] = field(default_factory=list)
    result: T | None = None

    def add(self, seconds: float, result: T | None = None) -> None:
        if not self.samples or seconds < min(self.samples):
            self.result = result
        self.samples.append(float(seconds))

    @property
    def best(self) -> float:
        return min(self.samples) if self.samples else math.nan

    @property
    def median(self) -> float:
        return float(np.median(self.samples)) if self.samples else math.nan

    def to_dict(self) -> dict[str, object]:
        return {"best": self.best, "median": self.median, "samples": list(self.samples)}


def best_of(run: Callable[[], T], repeats: int = 3, warmup: int = 1,
            seconds: Callable[[T], float] | None = None) -> Timing[T]:
    """Call ``run`` ``warmup`` times untimed, then ``repeats`` times.

    Each sample is ``seconds(value)`` when given (e.g. a device time the callee reports),
    else the wall time of the call (``time.perf_counter``).
    """
    for _ in range(warmup):
        run()
    timing: Timing[T] = Timing()
    for _ in range(repeats):
        start = time.perf_counter()
        value = run()
        wall = time.perf_counter() - start
        timing.add(seconds(value) if seconds is not None else wall, value)
    return timing


# --------------------------------------------------------------------------- output


def _cell(value: object) -> str:
    text = "" if value is None else str(value)
    return text.replace("|", "\\|").replace("\n", " ")


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[object]],
                   align: str | None = None) -> str:
    """A GitHub Markdown table. ``align``: one letter per column, ``l``/``r``/``c``
    (default: first column left, the others right)."""
    header = list(header)
    align = align or ("l" + "r" * (len(header) - 1))
    marks = {"l": ":---", "r": "---:", "c": ":---:"}
    lines = ["| " + " | ".join(_cell(h) for h in header) + " |",
             "|" + "|".join(marks[a] for a in align) + "|"]
    for row in rows:
        cells = [_cell(c) for c in row]
        if len(cells) != len(header):
            raise ValueError(f"row has {len(cells)} cells, header {len(header)}: {row!r}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_report(path: Path | str, title: str, sections: Sequence[tuple[str, str]],
                 preamble: str = "") -> Path:
    """Write a Markdown report: ``# title``, ``preamble``, then ``## heading`` + body for
    each section. Creates the parent folder; returns the path."""
    parts = [f"# {title}\n"]
    if preamble:
        parts.append(preamble.rstrip() + "\n")
    for heading, body in sections:
        parts.append(f"## {heading}\n\n{body.rstrip()}\n")
    return write_text(path, "\n".join(parts))


def write_text(path: Path | str, text: str) -> Path:
    """Write ``text`` (UTF-8) with its absolute paths made portable (:func:`portable_text`).
    Creates the parent folder; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(portable_text(text), encoding="utf-8")
    return path


def _json_default(value: Any) -> Any:
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return portable_path(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def write_json(path: Path | str, data: object) -> Path:
    """Write ``data`` as indented JSON (numpy scalars/arrays and paths allowed; NaN as null;
    absolute paths in strings made portable)."""

    def clean(value: Any) -> Any:
        if isinstance(value, float | np.floating) and not math.isfinite(float(value)):
            return None
        if isinstance(value, str):
            return portable_text(value)
        if isinstance(value, dict):
            return {portable_text(str(k)): clean(v) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return [clean(v) for v in value]
        return value

    return write_text(path, json.dumps(clean(data), indent=1, default=_json_default) + "\n")


def machine_load() -> dict[str, object]:
    """Load averages (1, 5, 15 min), the CPU count and the ``uptime`` line: how busy the
    machine was, without naming what ran (reports list no processes)."""
    one, five, fifteen = os.getloadavg()
    try:
        uptime = subprocess.run(["uptime"], capture_output=True, text=True,
                                check=False).stdout.strip()
    except OSError:
        uptime = ""
    return {"load1": one, "load5": five, "load15": fifteen, "cpus": os.cpu_count(),
            "uptime": uptime, "time": time.strftime("%Y-%m-%d %H:%M:%S %z")}


def git_state(paths: Sequence[str] = ()) -> dict[str, object]:
    """The repository's HEAD commit, the uncommitted changes (``git status --porcelain``
    lines, under ``paths`` if given) and the sha1 of ``git diff HEAD`` over them."""

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True,
                                  text=True, check=False).stdout.strip()
        except OSError:
            return ""

    changed = git("status", "--porcelain", "--", *paths)
    diff = git("diff", "HEAD", "--", *paths)
    return {"commit": git("rev-parse", "HEAD"),
            "changed": [line for line in changed.splitlines() if line],
            "diff_sha1": hashlib.sha1(diff.encode()).hexdigest()}


def code_argument(argv: Sequence[str]) -> str | None:
    """The ``--code`` value, read before argparse: it decides where clbvh is imported from."""
    for i, item in enumerate(argv):
        if item == "--code" and i + 1 < len(argv):
            return argv[i + 1]
        if item.startswith("--code="):
            return item.split("=", 1)[1]
    return None


def code_snapshot(rev: str) -> tuple[Path, str]:
    """Extract the ``clbvh`` packages of git revision ``rev`` into a temp folder (removed at
    exit). Returns (folder to put first on ``sys.path``, full commit sha). The folder's name
    carries the commit, so :func:`portable_path` names its files ``<commit>:<path>``."""
    sha = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--verify", f"{rev}^{{commit}}"],
                         capture_output=True, text=True, check=True).stdout.strip()
    archive = subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", sha,
                              "service", "client", "kernels"], capture_output=True, check=True)
    root = Path(tempfile.mkdtemp(prefix=f"clbvh-{sha}-"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    package = root / "clbvh"
    package.mkdir()
    with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
        tar.extractall(package, filter="data")
    (package / "__init__.py").write_text(f'"""clbvh at {sha} (bench snapshot)."""\n')
    return root, sha
