"""The HTTP layer's house rules, read from its source: no private name crosses a module
line, media types come from the wire format, HTTP errors are not the engine's, every error
has a status, and the engine's refit does not reach into the HTTP layer."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import clbvh.service.engine.errors as engine_errors
import clbvh.service.engine.refit as engine_refit
import clbvh.service.http as http_package
from clbvh.service.engine.errors import ClbvhError
from clbvh.service.http import errors as http_errors
from clbvh.service.http.errors import HTTPError, status_of_class

HTTP = Path(http_package.__file__).parent


def _modules() -> list[tuple[Path, ast.Module]]:
    return [(path, ast.parse(path.read_text(encoding="utf-8")))
            for path in sorted(HTTP.rglob("*.py"))]


def test_no_private_name_is_imported_across_modules() -> None:
    crossing = [f"{path.relative_to(HTTP)}: {node.module} {alias.name}"
                for path, tree in _modules() for node in ast.walk(tree)
                if isinstance(node, ast.ImportFrom)
                for alias in node.names if alias.name.startswith("_")]
    assert crossing == []


def test_media_types_are_not_redefined() -> None:
    """``clbvh.client.wire`` defines them; the HTTP layer imports them."""
    literals = [f"{path.relative_to(HTTP)}:{node.lineno}" for path, tree in _modules()
                for node in ast.walk(tree)
                if isinstance(node, ast.Constant) and isinstance(node.value, str)
                and "application/x-clbvh-" in node.value]
    assert literals == []


def test_http_errors_have_their_own_base_and_every_error_a_status() -> None:
    http_classes = [c for _, c in inspect.getmembers(http_errors, inspect.isclass)
                    if issubclass(c, HTTPError)]
    assert len(http_classes) >= 6
    assert not [c for c in http_classes if issubclass(c, ClbvhError)]
    engine_classes = [c for _, c in inspect.getmembers(engine_errors, inspect.isclass)
                      if issubclass(c, ClbvhError)]
    # Only a bug is a 500: every error class raised on purpose maps to a 4xx or 503.
    for error in [*http_classes, *engine_classes]:
        status = status_of_class(error)
        assert status != 500 or error is http_errors.InternalError, error
        assert 400 <= status < 600, error


def test_the_engine_refit_does_not_import_the_http_layer() -> None:
    tree = ast.parse(Path(engine_refit.__file__).read_text(encoding="utf-8"))
    modules = [node.module or "" for node in ast.walk(tree)
               if isinstance(node, ast.ImportFrom)]
    modules += [alias.name for node in ast.walk(tree) if isinstance(node, ast.Import)
                for alias in node.names]
    assert not [m for m in modules if "http" in m], modules
