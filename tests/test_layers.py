"""The layers import downward only (docs/ARCHITECTURE.md).

Every import of every module under service/ and client/ is read from its source, function
level imports included: cli and http above input, input above the engine, the engine below
everything of the service; the client imports nothing of the service, and the engine takes
from the client only its two leaf modules, the host allocator and the protocol's names.
Also: no module imports another's private name, and the test oracle (``engine/twin.py``)
is imported by tests only.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
#: Source folder -> installed package (pyproject.toml's package-dir).
ROOTS = {"service": "clbvh.service", "client": "clbvh.client", "kernels": "clbvh.kernels"}

#: What each layer may import (besides itself). ``facade`` is clbvh.service's documented
#: re-export modules (``meshio``, ``options``): nothing inside the service imports them.
ALLOWED = {
    "cli": {"http", "input", "engine", "client", "shared"},
    "http": {"input", "engine", "client", "shared"},
    "input": {"engine", "client", "shared"},
    "engine": {"shared"},
    "facade": {"input", "engine"},
    "client": {"shared"},
    "shared": set(),
    "kernels": set(),
}
FACADES = {"clbvh.service", "clbvh.service.meshio", "clbvh.service.options"}
#: The client's leaf modules that both sides use: the host allocator, and the names both
#: sides agree on (media types, node arrays, the raw triangle size). They import nothing.
SHARED = {"clbvh.client.memory", "clbvh.client.protocol"}


def module_name(path: Path) -> str:
    folder = path.relative_to(REPO).parts[0]
    parts = list(path.relative_to(REPO / folder).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join([ROOTS[folder], *parts])


def layer(module: str) -> str | None:
    """The layer of a clbvh module; None for anything outside the project."""
    if module in SHARED:
        return "shared"
    if module in FACADES:
        return "facade"
    for prefix, name in (("clbvh.service.cli", "cli"), ("clbvh.service.http", "http"),
                         ("clbvh.service.input", "input"), ("clbvh.service.engine", "engine"),
                         ("clbvh.client", "client"), ("clbvh.kernels", "kernels")):
        if module == prefix or module.startswith(prefix + "."):
            return name
    return None


def sources() -> list[Path]:
    return sorted(p for folder in ROOTS for p in (REPO / folder).rglob("*.py")
                  if "__pycache__" not in p.parts)


def imports(path: Path) -> list[tuple[int, str, list[str]]]:
    """(line, absolute module, imported names) of every import statement in ``path``."""
    module = module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = [alias.name for alias in node.names]
            if node.module is None:  # from . import x: each name is a module
                found += [(node.lineno, f"{target}.{name}", []) for name in names]
            else:
                found.append((node.lineno, target, names))
    return found


def test_the_scan_sees_every_layer() -> None:
    """The rules below must have something to check: each layer has modules."""
    layers = {layer(module_name(p)) for p in sources()}
    assert {"cli", "http", "input", "engine", "client", "shared", "kernels"} <= layers


@pytest.mark.parametrize("path", sources(), ids=lambda p: str(p.relative_to(REPO)))
def test_imports_run_downward(path: Path) -> None:
    here = layer(module_name(path))
    wrong = []
    for line, target, _ in imports(path):
        there = layer(target)
        if there is None or there == here:
            continue
        if there not in ALLOWED[here]:
            wrong.append(f"line {line}: {here} imports {target} ({there})")
        elif there == "facade":
            wrong.append(f"line {line}: imports the re-export {target}; import the layer")
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize("path", sources(), ids=lambda p: str(p.relative_to(REPO)))
def test_no_private_names_cross_modules(path: Path) -> None:
    me = module_name(path)
    crossing = [f"line {line}: {name} from {target}" for line, target, names in imports(path)
                if layer(target) is not None and target != me
                for name in names if name.startswith("_") and not name.startswith("__")]
    assert not crossing, "\n".join(crossing)


#: The engine's numpy twins of its kernels, the tests' oracles.
TWINS = {"clbvh.service.engine.twin", "clbvh.service.engine.optimize_twin"}


def test_the_twins_are_for_tests_only() -> None:
    users = [str(p.relative_to(REPO)) for p in sources() if module_name(p) not in TWINS
             and any(target in TWINS for _, target, _ in imports(p))]
    assert all((REPO / "service" / "engine" / f"{t.rpartition('.')[2]}.py").exists()
               for t in TWINS)
    assert not users, users


def test_refit_and_store_do_not_import_each_other() -> None:
    refit = REPO / "service" / "engine" / "refit.py"
    store = REPO / "service" / "http" / "store.py"
    assert not any(t.endswith(".store") for _, t, _ in imports(refit))
    assert not any(t.endswith(".refit") for _, t, _ in imports(store))


def test_a_wrong_import_is_caught(tmp_path: Path) -> None:
    """The checker itself: an engine module importing the http layer, through a relative
    import inside a function, is reported."""
    fake = REPO / "service" / "engine" / "_layer_probe.py"
    fake.write_text("def f():\n    from ..http import app\n", encoding="utf-8")
    try:
        with pytest.raises(AssertionError, match=r"engine imports clbvh\.service\.http"):
            test_imports_run_downward(fake)
    finally:
        fake.unlink()
