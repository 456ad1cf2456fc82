"""The toolchain preflight: what PoCL needs to link a kernel, named as Debian packages."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from clbvh.service.engine.preflight import (
    Toolchain,
    ToolchainMissing,
    check_toolchain,
    debian_gcc_version,
    missing_packages,
)

needs_ld = pytest.mark.skipif(shutil.which("ld") is None, reason="no ld on this machine")
TRIPLE = Toolchain().triple


def fake_root(tmp_path: Path, *, gcc: bool, libc: bool, codename: str = "bookworm") -> Path:
    """A file system root with (or without) a GCC installation folder and libc's linker
    script, the library files taken from this machine."""
    root = tmp_path / "root"
    (root / "etc").mkdir(parents=True)
    (root / "etc/os-release").write_text(f'VERSION_CODENAME={codename}\n')
    libdir = root / "usr/lib" / TRIPLE
    libdir.mkdir(parents=True)
    if gcc:
        host_gcc = Toolchain().gcc_dirs()[0]
        gccdir = root / "usr/lib/gcc" / TRIPLE / host_gcc.name
        gccdir.mkdir(parents=True)
        for name in ("crtbegin.o", "libgcc_s.so", "libgcc.a"):
            shutil.copy(host_gcc / name, gccdir / name)
        # libgcc_s.so.1 itself comes with libgcc-s1 (essential): libgcc_s.so names it.
        runtime = next(d / "libgcc_s.so.1" for d in Toolchain().library_dirs()
                       if (d / "libgcc_s.so.1").exists())
        shutil.copy(runtime, libdir / "libgcc_s.so.1")
    if libc:
        host_libc = next(d / "libc.so" for d in Toolchain().library_dirs()
                         if (d / "libc.so").exists())
        shutil.copy(host_libc, libdir / "libc.so")
    return root


@needs_ld
def test_this_machine_can_link_kernels() -> None:
    assert missing_packages() == []
    check_toolchain()  # no exception


def test_no_ld_on_path_names_binutils(tmp_path: Path) -> None:
    empty = tmp_path / "bin"
    empty.mkdir()
    missing = missing_packages(Toolchain(path=str(empty)))
    assert "binutils" in missing
    root = fake_root(tmp_path, gcc=False, libc=False)
    bare = missing_packages(Toolchain(path=str(empty), root=root))
    assert bare == ["binutils", "libgcc-12-dev", "libc6-dev"]


@needs_ld
@pytest.mark.parametrize(("gcc", "libc", "expected"), [
    (False, False, ["libgcc-12-dev", "libc6-dev"]),
    (True, False, ["libc6-dev"]),
    (False, True, ["libgcc-12-dev"]),
    (True, True, []),
])
def test_ld_is_asked_for_gcc_s_and_c(tmp_path: Path, gcc: bool, libc: bool,
                                     expected: list[str]) -> None:
    if gcc and not Toolchain().gcc_dirs():
        pytest.skip("no GCC installation folder on this machine to copy")
    root = fake_root(tmp_path, gcc=gcc, libc=libc)
    assert missing_packages(Toolchain(root=root)) == expected


def test_the_gcc_package_follows_the_debian_release(tmp_path: Path) -> None:
    release = tmp_path / "os-release"
    release.write_text('PRETTY_NAME="Debian GNU/Linux 13"\nVERSION_CODENAME=trixie\n')
    assert debian_gcc_version(release) == 14
    assert debian_gcc_version(tmp_path / "absent") == 12


def test_check_raises_a_typed_error_naming_the_packages(tmp_path: Path) -> None:
    root = fake_root(tmp_path, gcc=False, libc=False)
    with pytest.raises(ToolchainMissing) as caught:
        check_toolchain(Toolchain(path=str(tmp_path), root=root))
    assert "apt-get install binutils libgcc-12-dev libc6-dev" in caught.value.message
    assert caught.value.kind == "toolchain_missing"


@pytest.mark.parametrize("command", [["devices"], ["serve", "--port", "0"],
                                     ["build", "MESH"]])
def test_cli_exits_with_the_packages_before_any_kernel(tmp_path: Path,
                                                      command: list[str]) -> None:
    mesh = tmp_path / "tiny.raw"
    mesh.write_bytes(bytes(36 * 4))
    args = [str(mesh) if arg == "MESH" else arg for arg in command]
    empty = tmp_path / "bin"
    empty.mkdir()
    env = {**os.environ, "PATH": str(empty)}
    env.pop("CLBVH_SKIP_PREFLIGHT", None)
    done = subprocess.run([sys.executable, "-m", "clbvh.service.cli", *args],
                          capture_output=True, text=True, timeout=120, env=env,
                          stdin=subprocess.DEVNULL)
    assert done.returncode == 1, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("clbvh: error: PoCL cannot link")
    assert "binutils" in lines[0] and "[toolchain_missing]" in lines[0]
