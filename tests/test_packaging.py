"""The wheel: every file of the three subpackages is in it, and it imports on its own.

The wheel is built from a copy of the repository (so the shared work tree gets no
``build/`` folder) with ``pip wheel --no-deps``. Without build isolation when this
environment can build wheels itself (``wheel`` installed, or setuptools >= 70.1 which has
``bdist_wheel``): nothing is downloaded. Otherwise pip builds in an isolated environment
and takes ``[build-system] requires`` from the configured package index.

A subpackage left out of ``[tool.setuptools] packages`` in pyproject.toml silently vanishes
from the wheel: ``test_wheel_contains_every_source_file`` names the missing files.
"""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
import sysconfig
import textwrap
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
#: Source folder -> import package (pyproject.toml ``[tool.setuptools.package-dir]``).
SUBPACKAGES = {"service": "clbvh.service", "client": "clbvh.client", "kernels": "clbvh.kernels"}
#: Files each folder must ship: Python everywhere, OpenCL sources and headers in kernels/.
SHIPPED_SUFFIXES = {"service": (".py",), "client": (".py",), "kernels": (".py", ".cl", ".h")}
IGNORED = shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info", "__pycache__",
                                 ".pytest_cache", ".ruff_cache", "results", "*.npz", "*.whl")


def can_build_without_isolation() -> bool:
    if importlib.util.find_spec("wheel") is not None:
        return True
    try:
        import setuptools
    except ImportError:
        return False
    major, minor = (int(part) for part in setuptools.__version__.split(".")[:2])
    return (major, minor) >= (70, 1)


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the repository's sources (no VCS data, build outputs or caches)."""
    target = tmp_path_factory.mktemp("pkg") / "src"
    shutil.copytree(REPO, target, ignore=IGNORED)
    return target


@pytest.fixture(scope="module")
def wheel(source: Path) -> Path:
    out = source.parent / "dist"
    command = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(out)]
    if can_build_without_isolation():
        command.append("--no-build-isolation")
    done = subprocess.run([*command, str(source)], capture_output=True, text=True, timeout=300,
                          cwd=source.parent)
    assert done.returncode == 0, f"{' '.join(command)} failed:\n{done.stdout}\n{done.stderr}"
    wheels = sorted(out.glob("clbvh-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def expected_files(source: Path) -> set[str]:
    """Wheel paths of every file the subpackages must ship, found in the source folders."""
    names = set()
    for folder, package in SUBPACKAGES.items():
        root = source / folder
        assert root.is_dir(), root
        prefix = package.replace(".", "/")
        for path in root.rglob("*"):
            if path.is_file() and path.suffix in SHIPPED_SUFFIXES[folder] \
                    and "__pycache__" not in path.parts:
                names.add(f"{prefix}/{path.relative_to(root).as_posix()}")
    return names


def wheel_names(wheel: Path) -> set[str]:
    with zipfile.ZipFile(wheel) as archive:
        return {name for name in archive.namelist() if not name.endswith("/")}


def test_wheel_contains_every_source_file(source: Path, wheel: Path) -> None:
    expected = expected_files(source)
    names = wheel_names(wheel)
    # Sanity of the expectation itself: the three packages and the kernel sources.
    for package in SUBPACKAGES.values():
        assert f"{package.replace('.', '/')}/__init__.py" in expected
    kernels = {n for n in expected if n.startswith("clbvh/kernels/")}
    assert {n for n in kernels if n.endswith(".cl")} and {n for n in kernels if n.endswith(".h")}
    missing = sorted(expected - names)
    assert not missing, ("files missing from the wheel (is a subpackage left out of "
                         f"[tool.setuptools] packages, or a suffix of package-data?): {missing}")


def test_wheel_holds_only_the_package_and_its_metadata(wheel: Path) -> None:
    names = wheel_names(wheel)
    tops = {name.split("/", 1)[0] for name in names}
    dist_info = [top for top in tops if top.endswith(".dist-info")]
    assert len(dist_info) == 1 and tops == {"clbvh", *dist_info}, tops
    assert not any(name.startswith(("clbvh/tests", "tests/", "bench/")) for name in names)
    with zipfile.ZipFile(wheel) as archive:
        metadata = archive.read(f"{dist_info[0]}/METADATA").decode()
        entry_points = archive.read(f"{dist_info[0]}/entry_points.txt").decode()
    assert "Name: clbvh" in metadata
    assert "Requires-Dist: numpy" in metadata
    assert "clbvh = clbvh.service.cli:main" in entry_points


def test_pyproject_lists_every_package_folder() -> None:
    """Static twin of the wheel check: each folder with Python files under service/,
    client/ or kernels/ is a package named in ``[tool.setuptools] packages``."""
    config = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    setuptools_config = config["tool"]["setuptools"]
    listed = set(setuptools_config["packages"])
    package_dir = setuptools_config["package-dir"]
    for folder, package in SUBPACKAGES.items():
        assert package_dir.get(package) == folder, (package, package_dir)
        for init in (REPO / folder).rglob("*.py"):
            if "__pycache__" in init.parts:
                continue
            relative = init.parent.relative_to(REPO / folder)
            name = ".".join([package, *relative.parts])
            assert name in listed, f"{init.parent} holds Python files but {name} is not listed"
    data = config["tool"]["setuptools"]["package-data"]["clbvh.kernels"]
    assert "*.cl" in data and "*.h" in data


IMPORT_CHECK = textwrap.dedent("""
    import importlib, pkgutil, sys
    from importlib import resources
    wheel_dir, *site_dirs = sys.argv[1:]
    sys.path[:0] = [wheel_dir]
    sys.path.extend(site_dirs)
    import clbvh.service, clbvh.client, clbvh.kernels
    for package in (clbvh.service, clbvh.client, clbvh.kernels):
        assert package.__file__.startswith(wheel_dir), package.__file__
        for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
            module = importlib.import_module(info.name)
            assert module.__file__.startswith(wheel_dir), module.__file__
    shipped = sorted(p.name for p in resources.files("clbvh.kernels").iterdir()
                     if p.name.endswith((".cl", ".h")))
    print(" ".join(shipped))
    from clbvh.service.engine.device import kernel_source
    assert "__kernel" in kernel_source("bounds.cl")
""")


def test_unpacked_wheel_imports_on_its_own(wheel: Path, source: Path,
                                           tmp_path: Path) -> None:
    """The wheel's files alone (no editable install: ``python -S`` skips the .pth hooks)
    import every module of the three packages and find the kernel sources."""
    target = tmp_path / "site"
    with zipfile.ZipFile(wheel) as archive:
        archive.extractall(target)
    paths = sysconfig.get_paths()
    site_dirs = sorted({paths["purelib"], paths["platlib"]})
    done = subprocess.run([sys.executable, "-S", "-c", IMPORT_CHECK, str(target), *site_dirs],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    shipped = done.stdout.split()
    wanted = sorted(p.name for p in (source / "kernels").iterdir()
                    if p.suffix in (".cl", ".h"))
    assert shipped == wanted


def test_packages_import_in_this_environment() -> None:
    import clbvh.client
    import clbvh.kernels
    import clbvh.service

    for package in (clbvh.service, clbvh.client, clbvh.kernels):
        assert Path(package.__file__).name == "__init__.py"
