"""The container image, without a Docker engine: its file system built the way the
Dockerfile builds it, then the service started in it as the image's user.

The layers, read from docker/Dockerfile so the two cannot drift:

1. **base**: ``debootstrap --variant=minbase`` of the base image's Debian release (from its
   ``FROM`` tag) with python3, its venv and ca-certificates, and a venv at ``/usr/local``
   (``python`` and ``pip`` on the default ``PATH``, as ``python:3.11-slim`` has them);
2. **apt**: the ``apt-get install`` packages of the Dockerfile's ``RUN``;
3. the source tree copied to ``/src`` and the Dockerfile's ``pip install``, the ``useradd``.

Layers 1 and 2 are cached as tarballs under ``$CLBVH_TEST_CACHE`` (default
``~/.cache/clbvh-test``), keyed by what made them, and so are pip's downloads: a warm run
unpacks them instead of downloading Debian again. The service then runs in a chroot (in
its own mount namespace, so the ``/proc``, ``/sys`` and ``/dev`` mounts vanish with it) as
the image's uid, on a free loopback port: ``/ready``, a build through the client equal to
a local build, and the Dockerfile's ``HEALTHCHECK`` command. Needs root (chroot, mounts),
``debootstrap`` and ``unshare`` (``.ci/run`` installs debootstrap) and the network to
Debian's mirror and PyPI on a cold cache.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shlex
import shutil
import signal
import socket
import ssl
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
from clbvh.client import Client
from clbvh.service.engine.result import ARRAY_NAMES
from conftest import sphere_triangles
from test_docker import dockerfile_instructions, exec_form

REPO = Path(__file__).resolve().parent.parent
MIRROR = os.environ.get("CLBVH_DEBIAN_MIRROR", "http://deb.debian.org/debian")
CACHE = Path(os.environ.get("CLBVH_TEST_CACHE", "~/.cache/clbvh-test")).expanduser()
#: What python:3.11-slim has besides Debian's minbase: python with pip and venv, CA roots.
BASE_PACKAGES = ("python3", "python3-venv", "ca-certificates")
#: PATH of the python images (their ENV), where the venv at /usr/local puts python and pip.
IMAGE_PATH = "/usr/local/bin:/usr/local/sbin:/usr/sbin:/usr/bin:/sbin:/bin"
STARTUP_TIMEOUT = 180.0
STEP_TIMEOUT = 900.0

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not sys.platform.startswith("linux") or os.geteuid() != 0,
                       reason="chroot and mounts need root on Linux"),
    pytest.mark.skipif(shutil.which("debootstrap", path=os.environ.get("PATH", "") +
                                    ":/usr/sbin") is None,
                       reason="debootstrap is not installed (.ci/run installs it)"),
    pytest.mark.skipif(shutil.which("unshare") is None, reason="no unshare"),
]


# ------------------------------------------------------------------------------ Dockerfile


@dataclass
class Image:
    """What the Dockerfile says the image is."""

    release: str
    python: str
    apt_packages: list[str]
    pip_commands: list[str]
    useradd: str
    uid: int
    user: str
    env: dict[str, str]
    healthcheck: list[str]
    healthcheck_timeout: float
    cmd: list[str]
    copies: list[tuple[list[str], str]]


def read_dockerfile(path: Path = REPO / "docker" / "Dockerfile") -> Image:
    instructions = dockerfile_instructions(path.read_text())
    base = next(args for key, args in instructions if key == "FROM")
    match = re.fullmatch(r"python:(\d+\.\d+)(?:\.\d+)?-slim-(\w+)", base)
    assert match, f"the base image names no Debian release: {base}"
    runs = [args for key, args in instructions if key == "RUN"]
    apt = [part for run in runs for part in re.split(r"&&|;", run)
           if re.search(r"\bapt-get\s+install\b", part)]
    packages = [word for part in apt for word in shlex.split(part)[2:]
                if not word.startswith("-") and word != "install"]
    pips = [part.strip() for run in runs for part in re.split(r"&&|;", run)
            if re.search(r"\bpip\s+install\b", part)]
    useradd = next(part.strip() for run in runs for part in re.split(r"&&|;", run)
                   if "useradd" in part)
    uid = int(re.search(r"--uid\s+(\d+)", useradd).group(1))
    user = next(args for key, args in instructions if key == "USER").split(":")[0]
    env: dict[str, str] = {}
    for key, args in instructions:
        if key == "ENV":
            for item in shlex.split(args):
                name, _, value = item.partition("=")
                env[name] = value
    health = next(args for key, args in instructions if key == "HEALTHCHECK")
    options, _, command = health.partition("CMD ")
    timeout = re.search(r"--timeout=(\d+)s", options)
    copies = []
    for key, args in instructions:
        if key == "COPY":
            words = shlex.split(args)
            copies.append((words[:-1], words[-1]))
    return Image(match.group(2), match.group(1), packages, pips, useradd, uid, user, env,
                 exec_form(command), float(timeout.group(1)) if timeout else 30.0,
                 exec_form(next(args for key, args in instructions if key == "CMD")), copies)


def test_the_dockerfile_lists_what_the_preflight_checks() -> None:
    from clbvh.service.engine.preflight import _DEBIAN_GCC

    image = read_dockerfile()
    assert image.apt_packages == ["binutils", f"libgcc-{_DEBIAN_GCC[image.release]}-dev",
                                  "libc6-dev"]
    assert image.uid == 10001 and image.pip_commands == ["pip install '.[service]'"]


# ------------------------------------------------------------------------------ layers


def _run(command: list[str], timeout: float = STEP_TIMEOUT, **kwargs) -> str:
    done = subprocess.run(command, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL, **kwargs)
    assert done.returncode == 0, (command, done.stdout[-3000:], done.stderr[-3000:])
    return done.stdout


def _key(*parts: object) -> str:
    return hashlib.sha256(json.dumps(parts).encode()).hexdigest()[:16]


def _unpack(tarball: Path, root: Path) -> None:
    root.mkdir(parents=True)
    _run(["tar", "-xpf", str(tarball), "-C", str(root), "--numeric-owner"])


def _pack(root: Path, tarball: Path) -> None:
    """Write the layer's tarball atomically (another run may read the cache meanwhile)."""
    tarball.parent.mkdir(parents=True, exist_ok=True)
    partial = tarball.with_suffix(f".partial-{os.getpid()}")
    _run(["tar", "-cpf", str(partial), "-C", str(root), "--numeric-owner", "."])
    partial.replace(tarball)


def host_ca_bundle() -> Path:
    """The CA roots this machine's pip trusts (a proxy's own CA included)."""
    for candidate in (os.environ.get("PIP_CERT"), os.environ.get("SSL_CERT_FILE"),
                      ssl.get_default_verify_paths().cafile):
        if candidate and Path(candidate).is_file():
            return Path(candidate)
    raise AssertionError("no CA bundle on this machine for pip in the chroot")


def chroot_script(root: Path, command: str, *, userspec: str | None = None,
                  env: dict[str, str], binds: dict[Path, str] | None = None) -> list[str]:
    """``command`` run by sh in ``root``, in a private mount namespace (its mounts vanish
    with it) with /dev, /proc, /sys and ``binds`` (host folder -> path in root)."""
    mounts = [f"mount --rbind /{name} {shlex.quote(str(root / name))}"
              for name in ("dev", "proc", "sys")]
    for host, inside in (binds or {}).items():
        target = root / inside.lstrip("/")
        target.mkdir(parents=True, exist_ok=True)
        mounts.append(f"mount --bind {shlex.quote(str(host))} {shlex.quote(str(target))}")
    user = ["--userspec", userspec] if userspec else []
    environment = [f"{k}={v}" for k, v in env.items()]
    inner = shlex.join(["chroot", *user, str(root), "/usr/bin/env", "-i", *environment,
                        "/bin/sh", "-c", command])
    return ["unshare", "--mount", "--fork", "/bin/sh", "-c",
            " && ".join([*mounts, "exec " + inner])]


def base_layer(image: Image, work: Path) -> Path:
    tarball = CACHE / f"base-{image.release}-{_key(image.release, MIRROR, BASE_PACKAGES)}.tar"
    if not tarball.is_file():
        root = work / "base-build"
        _run(["debootstrap", "--variant=minbase", f"--include={','.join(BASE_PACKAGES)}",
              image.release, str(root), MIRROR])
        # python:3.11-slim has python and pip in /usr/local/bin: a venv there has the same.
        _run(["chroot", str(root), "/usr/bin/python3", "-m", "venv", "/usr/local"])
        shutil.rmtree(root / "var/cache/apt/archives", ignore_errors=True)
        (root / "var/cache/apt/archives/partial").mkdir(parents=True)
        _pack(root, tarball)
        shutil.rmtree(root)
    return tarball


def apt_layer(image: Image, base: Path, work: Path) -> Path:
    tarball = CACHE / f"apt-{image.release}-{_key(base.name, image.apt_packages)}.tar"
    if not tarball.is_file():
        root = work / "apt-build"
        _unpack(base, root)
        shutil.copy("/etc/resolv.conf", root / "etc/resolv.conf")
        env = {"PATH": IMAGE_PATH, "DEBIAN_FRONTEND": "noninteractive"}
        packages = shlex.join(image.apt_packages)
        _run(chroot_script(root, "apt-get update -q && apt-get install -y -q "
                           f"--no-install-recommends {packages} && rm -rf /var/lib/apt/lists/*"
                           " /var/cache/apt/archives/*.deb", env=env))
        _pack(root, tarball)
        shutil.rmtree(root)
    return tarball


def probe_toolchain(root: Path) -> list[str]:
    """The packages the repository's preflight finds missing in ``root`` (its modules run
    by the root's own python, standing alone)."""
    probe = root / "tmp/preflight"
    probe.mkdir(parents=True, exist_ok=True)
    engine = REPO / "service" / "engine"
    (probe / "__init__.py").write_text("")
    for name in ("errors.py", "preflight.py"):
        shutil.copy(engine / name, probe / name)
    out = _run(chroot_script(root, "cd /tmp && python -c 'import json, preflight.preflight as p;"
                             " print(json.dumps(p.missing_packages()))'",
                             env={"PATH": IMAGE_PATH}))
    shutil.rmtree(probe)
    return json.loads(out.strip().splitlines()[-1])


def install_service(image: Image, root: Path) -> None:
    """The Dockerfile's COPY into /src, its pip install (pip's downloads cached), its user."""
    src = root / "src"
    src.mkdir()
    for sources, _ in image.copies:
        for name in sources:
            source = REPO / name
            if source.is_dir():
                shutil.copytree(source, src / name,
                                ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
            else:
                shutil.copy(source, src / name)
    shutil.copy("/etc/resolv.conf", root / "etc/resolv.conf")
    shutil.copy(host_ca_bundle(), root / "etc/host-ca.crt")
    pip_cache = CACHE / "pip"
    pip_cache.mkdir(parents=True, exist_ok=True)
    env = {**image.env, "PATH": IMAGE_PATH, "HOME": "/root", "PIP_NO_CACHE_DIR": "",
           "PIP_CACHE_DIR": "/var/cache/pip", "PIP_CERT": "/etc/host-ca.crt"}
    env.pop("PIP_NO_CACHE_DIR")  # the image keeps no cache; the test reuses downloads
    steps = [*image.pip_commands, "rm -rf /src/build /src/*.egg-info", image.useradd]
    _run(chroot_script(root, "cd /src && " + " && ".join(f"({step})" for step in steps),
                       env=env, binds={pip_cache: "/var/cache/pip"}))


@pytest.fixture(scope="module")
def image() -> Image:
    return read_dockerfile()


@dataclass
class Rootfs:
    path: Path
    #: What the preflight found missing in the base layer, before the Dockerfile's apt.
    missing_bare: list[str]


@pytest.fixture(scope="module")
def rootfs(image: Image, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rootfs]:
    work = tmp_path_factory.mktemp("image")
    base = base_layer(image, work)
    bare = work / "bare"
    _unpack(base, bare)
    missing_bare = probe_toolchain(bare)
    shutil.rmtree(bare)
    root = work / "root"
    _unpack(apt_layer(image, base, work), root)
    install_service(image, root)
    yield Rootfs(root, missing_bare)
    shutil.rmtree(root, ignore_errors=True)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def home_of(root: Path, user: str) -> str:
    """The user's home folder inside ``root``, as its ``useradd`` made it (etc/passwd)."""
    for line in (root / "etc" / "passwd").read_text().splitlines():
        fields = line.split(":")
        if fields[0] == user:
            return fields[5]
    raise AssertionError(f"no user {user} in the image")


def _user_env(image: Image, root: Path) -> dict[str, str]:
    return {**image.env, "PATH": IMAGE_PATH, "HOME": home_of(root, image.user)}


@contextlib.contextmanager
def serving(image: Image, root: Path) -> Iterator[str]:
    """The image's CMD, as its user, on a free loopback port (not 0.0.0.0:8000 here)."""
    port = _free_port()
    command = list(image.cmd)
    command[command.index("--host") + 1] = "127.0.0.1"
    command[command.index("--port") + 1] = str(port)
    log = root / "tmp/serve.log"
    with open(log, "wb") as out:
        process = subprocess.Popen(
            chroot_script(root, f"cd {home_of(root, image.user)} && exec "
                          f"{shlex.join(command)}", userspec=f"{image.uid}:{image.uid}",
                          env=_user_env(image, root)),
            stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT
        while True:
            assert process.poll() is None, log.read_text()[-3000:]
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{url}/ready", timeout=2.0).status_code == 200:
                    break
            assert time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.5)
        yield url
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=20)


def test_the_image_serves_as_its_user(image: Image, rootfs: Rootfs) -> None:
    # The bare base lacks exactly what the Dockerfile installs; the image lacks nothing.
    assert rootfs.missing_bare == image.apt_packages
    root = rootfs.path
    assert probe_toolchain(root) == []
    python = _run(chroot_script(root, "python -c 'import sys; print(sys.version)'",
                                env={"PATH": IMAGE_PATH}))
    assert python.startswith(image.python + "."), python
    with serving(image, root) as url:
        ready = httpx.get(f"{url}/ready", timeout=10.0)
        assert ready.status_code == 200, ready.text
        triangles = sphere_triangles(3)
        with Client(url, timeout=120.0) as client:
            bvh = client.build(triangles)
        from clbvh.service.engine import build
        from clbvh.service.engine.options import BuildOptions
        from clbvh.service.input.meshio import load_triangles

        local = build(load_triangles(triangles), BuildOptions())
        for name in ARRAY_NAMES:
            assert np.asarray(getattr(bvh, name)).tobytes() == getattr(local, name).tobytes()
        port = url.rsplit(":", 1)[1]
        health = [arg.replace(":8000", f":{port}") for arg in image.healthcheck]
        assert health != image.healthcheck  # the probe names the port it checks
        done = subprocess.run(
            chroot_script(root, shlex.join(health), userspec=f"{image.uid}:{image.uid}",
                          env=_user_env(image, root)),
            capture_output=True, text=True, timeout=image.healthcheck_timeout + 10)
        assert done.returncode == 0, done.stderr
        # The kernels were linked (PoCL's .so files) and cached in the user's own home.
        home = root / home_of(root, image.user).lstrip("/")
        assert any((home / ".cache").rglob("*.so"))
