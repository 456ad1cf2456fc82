"""Real Redis and nginx servers (the Debian packages) on free loopback ports, for tests.

``.ci/run`` installs ``redis-server`` and ``nginx`` when missing; without them the tests
that need them skip. Every start waits with a deadline and every stop kills what is left.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

SBIN = os.environ.get("PATH", "") + ":/usr/sbin:/usr/local/sbin"
REDIS = shutil.which("redis-server", path=SBIN)
NGINX = shutil.which("nginx", path=SBIN)
needs_redis = pytest.mark.skipif(REDIS is None, reason="redis-server is not installed "
                                 "(.ci/run installs it)")
needs_nginx = pytest.mark.skipif(NGINX is None, reason="nginx is not installed "
                                 "(.ci/run installs it)")
START_TIMEOUT = 20.0
NGINX_CONF = Path(__file__).resolve().parent.parent / "docker" / "nginx.conf"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _wait_port(port: int, process: subprocess.Popen, log: Path) -> None:
    deadline = time.monotonic() + START_TIMEOUT
    while True:
        if process.poll() is not None:
            raise AssertionError(f"exited with {process.returncode}: {log.read_text()[-2000:]}")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.5):
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"port {port} not open in {START_TIMEOUT} s")
        time.sleep(0.05)


def _stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=5)


@dataclass
class RedisServer:
    """``redis-server`` on a loopback port, without persistence, LRU within ``maxmemory``
    (the settings docker/compose.yaml gives the official image)."""

    port: int
    maxmemory: str = "256mb"
    process: subprocess.Popen | None = None
    folder: Path | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> RedisServer:
        assert REDIS is not None
        self.folder = Path(tempfile.mkdtemp(prefix="clbvh-redis-"))
        log = self.folder / "redis.log"
        self.process = subprocess.Popen(
            [REDIS, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
             "--appendonly", "no", "--maxmemory", self.maxmemory,
             "--maxmemory-policy", "allkeys-lru", "--dir", str(self.folder),
             "--logfile", str(log)],
            stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        _wait_port(self.port, self.process, log)
        return self

    def stop(self) -> None:
        if self.process is not None:
            _stop(self.process)
            self.process = None


@contextlib.contextmanager
def running_redis(port: int | None = None, **kwargs: str) -> Iterator[RedisServer]:
    server = RedisServer(port or free_port(), **kwargs).start()
    try:
        yield server
    finally:
        server.stop()
        if server.folder is not None:
            shutil.rmtree(server.folder, ignore_errors=True)


def nginx_conf(upstreams: list[str], port: int, folder: Path,
               template: Path = NGINX_CONF) -> str:
    """docker/nginx.conf with loopback upstreams, a loopback listen port, and its files
    (pid, logs, temp) in ``folder``; every proxy setting stays as the repository has it."""
    text = template.read_text()
    servers = "".join(f"        server {address};\n" for address in upstreams)
    text, count = re.subn(r"^\s*server\s+clbvh:\d+\s*;\n", servers, text, flags=re.M)
    assert count == 1, "docker/nginx.conf has no 'server clbvh:PORT;' upstream line"
    text, count = re.subn(r"listen\s+80\s*;", f"listen 127.0.0.1:{port};", text)
    assert count == 1, "docker/nginx.conf has no 'listen 80;'"
    text = text.replace("access_log /dev/stdout json;", f"access_log {folder}/access.log json;")
    text = text.replace("worker_processes auto;", "worker_processes 1;")
    paths = f"pid {folder}/nginx.pid;\nerror_log {folder}/error.log;\n"
    if os.geteuid() == 0:  # its workers would be "nobody", who cannot write the temp folder
        paths += "user root;\n"
    temp = "".join(f"    {name}_temp_path {folder}/{name};\n"
                   for name in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi"))
    text = paths + text.replace("http {\n", "http {\n" + temp, 1)
    return text


@contextlib.contextmanager
def running_nginx(upstreams: list[str]) -> Iterator[str]:
    """nginx in front of ``upstreams`` (``127.0.0.1:PORT``), rendered from docker/nginx.conf;
    yields its URL."""
    assert NGINX is not None
    port = free_port()
    folder = Path(tempfile.mkdtemp(prefix="clbvh-nginx-"))
    conf = folder / "nginx.conf"
    conf.write_text(nginx_conf(upstreams, port, folder))
    log = folder / "error.log"
    log.touch()
    process = subprocess.Popen([NGINX, "-c", str(conf), "-p", str(folder), "-g",
                                "daemon off;"], stdout=subprocess.DEVNULL,
                               stderr=open(log, "ab"), stdin=subprocess.DEVNULL)  # noqa: SIM115
    try:
        _wait_port(port, process, log)
        yield f"http://127.0.0.1:{port}"
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGQUIT)  # graceful: finish the answers in flight
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=5)
        shutil.rmtree(folder, ignore_errors=True)
