"""The README's main install, as a new user runs it: a wheel built from a clean clone of
HEAD, installed (not editable) into a fresh venv with the ``service`` extra, then the
README's Python examples run against a real server started from that venv.

The suite itself installs editable, which cannot see a packaging bug such as stale files
copied into the wheel from a tracked ``build/`` folder; this test can. Dependencies come
from the package index as the README's command gets them (pip's cache keeps it short).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_service import running_server

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"
#: Names the README's examples use without defining them: a user's own data.
PREAMBLE = """
import numpy as np, trimesh
_mesh = trimesh.creation.icosphere(subdivisions=3)
_mesh.export("mesh.ply")
triangles = np.ascontiguousarray(_mesh.vertices[_mesh.faces], dtype=np.float32)
mesh_a, mesh_b, mesh_c = triangles[:40], triangles[40:200], triangles[200:]
_rng = np.random.default_rng(0)
origins = _rng.uniform(-2, 2, (64, 3))
directions = -origins
"""

pytestmark = pytest.mark.slow


def python_examples(text: str) -> list[str]:
    """The README's ```python blocks, in order."""
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def run(command: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    done = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    output = f"{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    assert done.returncode == 0, f"{' '.join(command)}:\n{output}"
    return done


@pytest.fixture(scope="module")
def fresh_install(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("needs git and a git checkout (the wheel is built from a clean clone)")
    root = tmp_path_factory.mktemp("install")
    clone = root / "clone"
    run(["git", "clone", "--quiet", "--no-hardlinks", str(REPO), str(clone)], root)
    run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--quiet",
         "-w", str(root / "dist"), str(clone)], root)
    wheel = next((root / "dist").glob("clbvh-*.whl"))
    # The wheel's files are the clone's: nothing stale slipped in.
    with zipfile.ZipFile(wheel) as archive:
        shipped = archive.read("clbvh/client/__init__.py").decode()
    assert shipped == (clone / "client" / "__init__.py").read_text(encoding="utf-8")
    venv = root / "venv"
    run([sys.executable, "-m", "venv", str(venv)], root)
    run([str(venv / "bin" / "pip"), "install", "--quiet", f"{wheel}[service]"], root, 900)
    return venv


@pytest.fixture(scope="module")
def fresh_server(fresh_install: Path) -> Iterator[str]:
    with running_server([str(fresh_install / "bin" / "clbvh")]) as server:
        yield server.url


def test_readme_has_python_examples() -> None:
    examples = python_examples(README.read_text(encoding="utf-8"))
    assert len(examples) >= 2
    assert any("clbvh.client" in e for e in examples)
    assert any("clbvh.service" in e for e in examples)


def test_the_installed_package_is_the_wheel(fresh_install: Path) -> None:
    done = run([str(fresh_install / "bin" / "python"), "-c",
                "import clbvh.client, clbvh.service, clbvh.kernels;"
                "print(clbvh.client.__file__); from clbvh.client import Client"],
               fresh_install.parent)
    assert Path(done.stdout.strip()).is_relative_to(fresh_install), done.stdout


def test_readme_python_examples_run_on_the_fresh_install(fresh_install: Path,
                                                         fresh_server: str,
                                                         tmp_path: Path) -> None:
    """Each example as written (the service's address is the one this test started)."""
    examples = python_examples(README.read_text(encoding="utf-8"))
    for number, example in enumerate(examples):
        script = tmp_path / f"example_{number}.py"
        script.write_text(PREAMBLE + example.replace("http://127.0.0.1:8000", fresh_server),
                          encoding="utf-8")
        env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
        done = subprocess.run([str(fresh_install / "bin" / "python"), str(script)],
                              cwd=tmp_path, capture_output=True, text=True, timeout=300,
                              env=env)
        assert done.returncode == 0, f"README example {number}:\n{example}\n{done.stderr}"
