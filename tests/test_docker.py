"""The container files, checked without a Docker engine: they must agree with the code.

The Dockerfile's port, health probe, user and install step, and compose/nginx wiring, are
compared with ``Settings``, the routes of ``create_app`` and the README's install step, so
a change on one side that forgets the other fails here.
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path
from typing import Any

import pytest
from clbvh.service.http.app import create_app
from clbvh.service.http.settings import Settings

REPO = Path(__file__).resolve().parent.parent
DOCKER = REPO / "docker"


def dockerfile_instructions(text: str) -> list[tuple[str, str]]:
    """``(INSTRUCTION, arguments)`` pairs, continuation lines joined, comments dropped."""
    joined: list[str] = []
    current = ""
    for line in text.splitlines():
        stripped = line.strip()
        if not current and (not stripped or stripped.startswith("#")):
            continue
        if current and stripped.startswith("#"):
            continue
        if stripped.endswith("\\"):
            current += stripped[:-1] + " "
            continue
        joined.append(current + stripped)
        current = ""
    if current:
        joined.append(current)
    pairs = []
    for item in joined:
        keyword, _, rest = item.partition(" ")
        pairs.append((keyword.upper(), rest.strip()))
    return pairs


def exec_form(arguments: str) -> list[str]:
    """A JSON exec-form command (``["a", "b"]``); shell form is refused on purpose."""
    value = json.loads(arguments)
    assert isinstance(value, list) and all(isinstance(v, str) for v in value), arguments
    return value


@pytest.fixture(scope="module")
def instructions() -> list[tuple[str, str]]:
    return dockerfile_instructions((DOCKER / "Dockerfile").read_text())


def _one(instructions: list[tuple[str, str]], keyword: str) -> str:
    found = [args for key, args in instructions if key == keyword]
    assert len(found) == 1, f"expected exactly one {keyword}, got {found}"
    return found[0]


def test_base_image_is_slim_python_311(instructions) -> None:
    assert re.fullmatch(r"python:3\.11(\.\d+)?-slim(-\w+)?", _one(instructions, "FROM"))


def test_cmd_serves_on_the_default_port_which_is_exposed(instructions) -> None:
    command = exec_form(_one(instructions, "CMD"))
    assert command[:2] == ["clbvh", "serve"]
    port = command[command.index("--port") + 1]
    assert command[command.index("--host") + 1] == "0.0.0.0"
    assert int(port) == Settings().port == Settings.model_fields["port"].default
    assert _one(instructions, "EXPOSE").split() == [port]


def test_healthcheck_probes_an_existing_route_with_python(instructions) -> None:
    arguments = _one(instructions, "HEALTHCHECK")
    options, _, command_text = arguments.partition("CMD ")
    command = exec_form(command_text)
    assert command[0] == "python" and "curl" not in arguments
    match = re.search(r"http://(127\.0\.0\.1|localhost):(\d+)(/[\w/-]*)", " ".join(command))
    assert match, command
    assert int(match.group(2)) == Settings().port
    routes = create_app(Settings()).openapi()["paths"]  # routers nest: not all in app.routes
    assert match.group(3) in routes, (match.group(3), sorted(routes))
    assert match.group(3) == "/health"  # the cheap, always-open probe, not /ready
    assert "--timeout=" in options and "--interval=" in options


def test_runs_as_a_non_root_user_created_in_the_image(instructions) -> None:
    keywords = [key for key, _ in instructions]
    user = _one(instructions, "USER").split(":")[0]
    assert user not in ("root", "0", "")
    assert keywords.index("USER") < keywords.index("CMD")
    runs = " ".join(args for key, args in instructions if key == "RUN")
    assert re.search(rf"useradd\b[^&;]*\b{re.escape(user)}\b", runs), runs


def _pip_install_targets(command: str) -> list[str]:
    """The positional targets of every ``pip install`` in a shell command line."""
    targets: list[str] = []
    for part in re.split(r"&&|;|\|\|", command):
        words = shlex.split(part)
        while words and Path(words[0]).name in ("python", "python3", "-m"):
            words = words[1:]
        if words and Path(words[0]).name in ("pip", "pip3") and words[1:2] == ["install"]:
            targets += [w for w in words[2:] if not w.startswith("-")]
    return targets


def test_install_step_is_pip_install_of_the_service_extra(instructions) -> None:
    targets = [t for key, args in instructions if key == "RUN"
               for t in _pip_install_targets(args)]
    assert targets == [".[service]"], targets
    copied = " ".join(args for key, args in instructions if key == "COPY")
    for needed in ("pyproject.toml", "service", "client", "kernels"):
        assert needed in copied, needed  # every subpackage pyproject maps is in the image


def test_install_step_matches_the_readme(instructions) -> None:
    readme = REPO / "README.md"
    if not readme.is_file():
        pytest.skip("README.md not written yet")
    # Shell commands only: the lines of fenced code blocks and inline code spans (prose
    # around them may hold apostrophes that are no shell quotes).
    text = readme.read_text()
    fenced = [line for block in re.findall(r"^```[^\n]*\n(.*?)^```", text, re.M | re.S)
              for line in block.splitlines()]
    commands = [line.strip().lstrip("$ ").strip()
                for line in fenced + re.findall(r"`([^`\n]+)`", text)]
    readme_targets = [t for line in commands if "pip install" in line
                      for t in _pip_install_targets(line) if "[service]" in t]
    assert readme_targets, "the README has no pip install of the service extra"
    ours = [t for key, args in instructions if key == "RUN" for t in _pip_install_targets(args)]
    # The README installs from the source tree (".[service]") or names the package; the
    # image always installs the tree it was built from, with the same extra.
    assert {t.split("[")[1] for t in readme_targets} >= {t.split("[")[1] for t in ours}
    assert ".[service]" in readme_targets or any(t.startswith("clbvh[") for t in readme_targets)


# ------------------------------------------------------------------------------ compose


def load_yaml(text: str) -> Any:
    """PyYAML if installed, else a parser for the block subset compose.yaml uses (mappings,
    lists, quoted/plain scalars, comments): enough to check the file without a new
    dependency."""
    try:
        import yaml
    except ImportError:
        return _mini_yaml(text)
    return yaml.safe_load(text)


def _scalar(text: str) -> Any:
    text = text.strip()
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
        return text[1:-1]
    if re.fullmatch(r"-?\d+", text):
        return int(text)
    return {"true": True, "false": False, "null": None, "~": None}.get(text, text)


def _mini_yaml(text: str) -> Any:
    rows = []
    for raw in text.splitlines():
        line = re.sub(r"(^|\s)#.*$", "", raw).rstrip()
        if line.strip():
            rows.append((len(line) - len(line.lstrip()), line.strip()))

    def block(i: int, indent: int) -> tuple[Any, int]:
        if rows[i][1].startswith("- "):
            items = []
            while i < len(rows) and rows[i][0] == indent and rows[i][1].startswith("- "):
                items.append(_scalar(rows[i][1][2:]))
                i += 1
            return items, i
        mapping: dict[str, Any] = {}
        while i < len(rows) and rows[i][0] == indent:
            key, _, rest = rows[i][1].partition(":")
            i += 1
            if rest.strip():
                mapping[key.strip()] = _scalar(rest)
            elif i < len(rows) and rows[i][0] > indent:
                mapping[key.strip()], i = block(i, rows[i][0])
            else:
                mapping[key.strip()] = None
        return mapping, i

    return block(0, 0)[0] if rows else None


@pytest.fixture(scope="module")
def compose() -> dict:
    return load_yaml((DOCKER / "compose.yaml").read_text())


def test_compose_runs_configurable_replicas_behind_nginx(compose: dict) -> None:
    services = compose["services"]
    app = services["clbvh"]
    assert app["build"]["dockerfile"] == "docker/Dockerfile"
    assert (DOCKER / app["build"]["context"] / app["build"]["dockerfile"]).is_file()
    replicas = str(app["deploy"]["replicas"])
    assert re.fullmatch(r"\$\{CLBVH_REPLICAS:-\d+\}", replicas), replicas
    assert "ports" not in app  # replicas cannot share a host port: only nginx publishes
    assert [str(p) for p in app["expose"]] == [str(Settings().port)]
    for name in app["environment"]:
        field = name.removeprefix("CLBVH_").lower()
        assert field in Settings.model_fields, name  # no misspelt setting
    lb = services["lb"]
    assert lb["image"].startswith("nginx")
    assert lb["depends_on"]["clbvh"]["condition"] == "service_healthy"
    mount = next(v for v in lb["volumes"] if "nginx.conf" in v)
    assert (DOCKER / mount.split(":")[0]).resolve() == (DOCKER / "nginx.conf").resolve()
    assert any(str(p).endswith(":80") for p in lb["ports"])


def test_nginx_forwards_to_the_service_port_and_allows_its_body_size() -> None:
    conf = (DOCKER / "nginx.conf").read_text()
    upstream = re.search(r"upstream\s+(\w+)\s*\{([^}]*)\}", conf)
    assert upstream, "no upstream block"
    assert re.search(rf"server\s+clbvh:{Settings().port}\s*;", upstream.group(2))
    assert f"proxy_pass http://{upstream.group(1)};" in conf
    size = re.search(r"client_max_body_size\s+(\d+)([kmg]?)\s*;", conf, re.I)
    assert size, "client_max_body_size missing"
    factor = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30}[size.group(2).lower()]
    assert int(size.group(1)) * factor >= Settings().max_body_bytes
    assert re.search(r"proxy_request_buffering\s+off\s*;", conf)
    assert conf.count("{") == conf.count("}")


def test_docker_readme_says_how_to_run() -> None:
    text = (DOCKER / "README.md").read_text()
    assert "docker build -f docker/Dockerfile" in text
    assert "docker compose up" in text and "CLBVH_REPLICAS" in text
    documented = set(re.findall(r"`(CLBVH_[A-Z_]+)`", text))
    settings = {f"CLBVH_{name.upper()}" for name in Settings.model_fields}
    assert settings - {"CLBVH_HOST", "CLBVH_PORT"} <= documented, settings - documented


def test_mini_yaml_agrees_with_the_subset_it_claims() -> None:
    parsed = _mini_yaml('a:\n  b: "x:y"  # c\n  c:\n    - "1"\n    - two\n  d: 3\ne: ${V:-2}\n')
    assert parsed == {"a": {"b": "x:y", "c": ["1", "two"], "d": 3}, "e": "${V:-2}"}
