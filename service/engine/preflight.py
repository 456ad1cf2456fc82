"""Check, before any kernel is built, that PoCL can link kernels on this machine.

PoCL compiles each kernel with its embedded clang, then links it into a shared object with
the *system* linker: ``ld`` on ``PATH``, with ``-lgcc_s`` and ``-lc`` found the way clang's
driver finds them (the GCC installation's folder and the multiarch library folders). On a
minimal system (a slim container) one of these is missing and the first kernel build kills
the process with ``abort()``; this check turns that into a clear error naming the Debian
packages to install (``binutils``, ``libgcc-<N>-dev``, ``libc6-dev``).

It asks ``ld`` itself: linking an empty shared object against ``-lgcc_s -lc`` with the same
search folders fails exactly when PoCL's final link would. Set ``CLBVH_SKIP_PREFLIGHT=1`` to
skip it (a system whose toolchain lives elsewhere than Debian puts it).
"""

from __future__ import annotations

import os
import platform
import re
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from .errors import DeviceError

#: The GCC major version of each Debian release: it names the package with libgcc_s.so.
_DEBIAN_GCC = {"bullseye": 10, "bookworm": 12, "trixie": 14}
_DEFAULT_GCC = 12
#: Seconds the probe link may take (it links nothing; anything longer is a broken ld).
_LINK_TIMEOUT = 20.0


class ToolchainMissing(DeviceError):
    """PoCL cannot link kernels here: the message names what to install."""

    kind = "toolchain_missing"


@dataclass
class Toolchain:
    """Where the probe looks: ``PATH`` for ``ld``, and the file system root for libraries."""

    path: str = field(default_factory=lambda: os.environ.get("PATH", os.defpath))
    root: Path = Path("/")
    triple: str = field(default_factory=lambda: _multiarch())

    def gcc_dirs(self) -> list[Path]:
        """The GCC installation folders clang's driver would search (newest first)."""
        base = self.root / "usr/lib/gcc" / self.triple
        if not base.is_dir():
            return []
        # clang's driver knows a GCC installation by crtbegin.o; PoCL's link needs no crt
        # file, only libgcc_s.so (which ld is asked for).
        dirs = [d for d in base.iterdir() if d.is_dir() and re.fullmatch(r"[\d.]+", d.name)
                and (d / "crtbegin.o").exists()]
        return sorted(dirs, key=lambda d: _version_key(d.name), reverse=True)

    def library_dirs(self) -> list[Path]:
        dirs = [*self.gcc_dirs()[:1]]
        for sub in (f"lib/{self.triple}", f"usr/lib/{self.triple}", "lib", "usr/lib"):
            if (self.root / sub).is_dir():
                dirs.append(self.root / sub)
        return dirs


def _multiarch() -> str:
    triple = sysconfig.get_config_var("MULTIARCH")
    return str(triple) if triple else f"{platform.machine()}-linux-gnu"


def _version_key(name: str) -> tuple[int, ...]:
    return tuple(int(part) for part in re.findall(r"\d+", name)) or (0,)


def debian_gcc_version(os_release: Path = Path("/etc/os-release")) -> int:
    """The GCC major version of this Debian release (12 when unknown)."""
    try:
        text = os_release.read_text()
    except OSError:
        return _DEFAULT_GCC
    match = re.search(r"^VERSION_CODENAME=\"?([a-z]+)", text, re.MULTILINE)
    return _DEBIAN_GCC.get(match.group(1), _DEFAULT_GCC) if match else _DEFAULT_GCC


def missing_packages(toolchain: Toolchain | None = None) -> list[str]:
    """The Debian packages PoCL's kernel link lacks here ([] when it can link)."""
    toolchain = toolchain or Toolchain()
    ld = shutil.which("ld", path=toolchain.path)
    gcc_package = f"libgcc-{debian_gcc_version(toolchain.root / 'etc/os-release')}-dev"
    if ld is None:
        # Without ld nothing can be probed: name all three, a slim system lacks them all.
        missing = ["binutils"]
        if not toolchain.gcc_dirs():
            missing.append(gcc_package)
        if not any((d / "libc.so").exists() for d in toolchain.library_dirs()):
            missing.append("libc6-dev")
        return missing
    failures = _probe_link(ld, toolchain)
    missing = []
    if "gcc_s" in failures or not toolchain.gcc_dirs():
        missing.append(gcc_package)
    if "c" in failures:
        missing.append("libc6-dev")
    return missing


def _probe_link(ld: str, toolchain: Toolchain) -> set[str]:
    """The libraries ``ld`` cannot link (``{"gcc_s", "c"}`` or a subset) into an empty shared
    object, searched the way PoCL's link searches. One probe per library: ld stops at the
    first library a linker script (libgcc_s.so's) cannot resolve."""
    search = [f"-L{d}" for d in toolchain.library_dirs()]
    failing = set()
    with tempfile.TemporaryDirectory(prefix="clbvh-preflight-") as tmp:
        for library in ("gcc_s", "c"):
            command = [ld, "-shared", "-o", str(Path(tmp) / "probe.so"), "-nostdlib",
                       *search, f"-l{library}"]
            try:
                done = subprocess.run(command, capture_output=True, text=True,
                                      timeout=_LINK_TIMEOUT, check=False)
            except (OSError, subprocess.TimeoutExpired) as exc:
                raise ToolchainMissing(f"the linker {ld} does not run: {exc}") from exc
            if done.returncode == 0:
                continue
            if "cannot find" not in done.stderr:  # ld runs but fails: not a package
                raise ToolchainMissing(f"the linker {ld} fails: {done.stderr.strip()[:300]}")
            failing.add(library)
    return failing


def check_toolchain(toolchain: Toolchain | None = None) -> None:
    """Raise :class:`ToolchainMissing` naming the packages to install when PoCL could not
    link a kernel here. Only Linux is checked; ``CLBVH_SKIP_PREFLIGHT=1`` skips it."""
    if os.environ.get("CLBVH_SKIP_PREFLIGHT", "").strip() in ("1", "true", "yes"):
        return
    if toolchain is None and not sys.platform.startswith("linux"):
        return
    missing = missing_packages(toolchain)
    if missing:
        raise ToolchainMissing(
            "PoCL cannot link OpenCL kernels on this machine: install the linker and the C "
            f"runtime it links against (Debian/Ubuntu: apt-get install {' '.join(missing)}); "
            "set CLBVH_SKIP_PREFLIGHT=1 to try anyway")
