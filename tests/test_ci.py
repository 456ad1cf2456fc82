"""The README's test command and .ci/run's must stay the same command."""

from __future__ import annotations

import re

from conftest import REPO


def _readme_commands() -> list[str]:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    return re.findall(r"```sh\n(python3 -m venv[^\n]*)\n```", text)


def test_ci_runs_the_readme_test_command() -> None:
    commands = _readme_commands()
    test_commands = [c for c in commands if "pytest" in c]
    assert len(test_commands) == 1, commands
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8")
    assert test_commands[0] in ci.splitlines()


def test_readme_serve_command_starts_the_service() -> None:
    serve = [c for c in _readme_commands() if "clbvh serve" in c]
    assert len(serve) == 1
    assert "'.[service]'" in serve[0]


def test_ci_fails_when_no_test_ran() -> None:
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8")
    assert re.search(r'if \[ "\$rc" -eq 5 \]; then', ci)
    assert "exit 1" in ci
