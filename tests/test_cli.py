"""``clbvh build`` / ``clbvh devices`` as a user runs them: a subprocess, exit codes, output."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from clbvh.service.engine.result import ARRAY_NAMES
from conftest import random_soup, sphere_triangles


def clbvh(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    """Run ``clbvh ARGS`` the way the console script does (``python -m`` the same main)."""
    return subprocess.run([sys.executable, "-m", "clbvh.service.cli", *args],
                          capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


@pytest.fixture(scope="module")
def mesh_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    triangles = sphere_triangles(3)
    mesh = trimesh.Trimesh(triangles.reshape(-1, 3),
                           np.arange(len(triangles) * 3).reshape(-1, 3), process=False)
    path = tmp_path_factory.mktemp("cli") / "sphere.ply"
    path.write_bytes(mesh.export(file_type="ply"))
    return path


def test_build_writes_the_seven_arrays_and_json_stats(mesh_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "tree.npz"
    done = clbvh("build", str(mesh_file), "-o", str(out), "--bins", "8",
                 "--max-leaf-size", "4", "--c-trav", "0.75", "--json")
    assert done.returncode == 0, done.stderr
    stats = json.loads(done.stdout)  # exactly one JSON object on stdout
    assert stats["triangles"] == 1280
    assert stats["options"]["bins"] == 8 and stats["options"]["max_leaf_size"] == 4
    assert stats["options"]["c_trav"] == 0.75
    with np.load(out) as data:
        assert set(ARRAY_NAMES) <= set(data.files)
        assert json.loads(str(data["stats"]))["sah_cost"] == stats["sah_cost"]
        counts = data["count"]
        assert counts.max() <= 4 and counts.sum() == 1280
        assert sorted(data["prim_index"].tolist()) == list(range(1280))

    # The same build in-process gives the same tree.
    from clbvh.service.engine import build
    from clbvh.service.engine.options import BuildOptions
    from clbvh.service.input.meshio import load_triangles

    reference = build(load_triangles(mesh_file),
                      BuildOptions(bins=8, max_leaf_size=4, c_trav=0.75))
    with np.load(out) as data:
        for name in ARRAY_NAMES:
            np.testing.assert_array_equal(data[name], getattr(reference, name), err_msg=name)


def test_build_prints_a_human_summary_without_json(mesh_file: Path) -> None:
    done = clbvh("build", str(mesh_file))
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("sphere.ply:") and "triangles: 1280" in done.stdout
    assert not done.stderr.strip().startswith("Traceback")


@pytest.mark.parametrize(("content", "args", "words"), [
    (b"this is not a mesh at all", (), "unsupported_format"),
    (b"ply\nformat ascii 1.0\nelement vertex 3\n", ("--format", "ply"), "unreadable_mesh"),
    (None, (), "no such mesh file"),
    (b"", ("--bins", "1"), "bins must be an integer"),
])
def test_bad_input_exits_2_with_one_line(tmp_path: Path, content: bytes | None,
                                         args: tuple[str, ...], words: str) -> None:
    path = tmp_path / "bad.mesh"
    if content is not None:
        path.write_bytes(content if content else random_soup(4).tobytes())
    done = clbvh("build", str(path), *args)
    assert done.returncode == 2, (done.stdout, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("clbvh: error:"), done.stderr
    assert words in lines[0]
    assert done.stdout == ""


def test_nan_mesh_is_bad_input_unless_dropped(tmp_path: Path) -> None:
    triangles = random_soup(40, seed=9)
    triangles[[3, 17]] = np.nan
    path = tmp_path / "soup.npy"
    np.save(path, triangles)
    refused = clbvh("build", str(path))
    assert refused.returncode == 2 and "[3, 17]" in refused.stderr
    dropped = clbvh("build", str(path), "--drop-invalid", "--json")
    assert dropped.returncode == 0, dropped.stderr
    stats = json.loads(dropped.stdout)
    assert stats["triangles"] == 38 and stats["dropped_triangles"] == 2


def test_devices_json_and_bad_spec() -> None:
    done = clbvh("devices", "--json")
    assert done.returncode == 0, done.stderr
    devices = json.loads(done.stdout)
    assert devices and set(devices[0]) == {"index", "name", "compute_units", "sub_device"}
    assert devices[0]["index"] == 0 and devices[0]["compute_units"] >= 1
    text = clbvh("devices")
    assert text.returncode == 0 and devices[0]["name"] in text.stdout
    bad = clbvh("devices", "--devices", "zero")
    assert bad.returncode == 2 and bad.stderr.startswith("clbvh: error:")
    assert len(bad.stderr.strip().splitlines()) == 1


def test_build_through_the_service_matches_local(mesh_file: Path, tmp_path: Path) -> None:
    from test_service import running_server

    local_out, remote_out = tmp_path / "local.npz", tmp_path / "remote.npz"
    local = clbvh("build", str(mesh_file), "-o", str(local_out), "--json")
    assert local.returncode == 0, local.stderr
    with running_server() as server:
        remote = clbvh("build", str(mesh_file), "-o", str(remote_out), "--json",
                       "--server", server.url)
        assert remote.returncode == 0, remote.stderr
        refused = clbvh("build", str(mesh_file), "--bins", "999", "--server", server.url)
    assert refused.returncode == 2 and "bins" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1
    ours, theirs = json.loads(local.stdout), json.loads(remote.stdout)
    assert theirs["sah_cost"] == ours["sah_cost"] and theirs["triangles"] == 1280
    with np.load(local_out) as a, np.load(remote_out) as b:
        for name in ARRAY_NAMES:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    unreachable = clbvh("build", str(mesh_file), "--server", "http://127.0.0.1:9")
    assert unreachable.returncode == 1 and unreachable.stderr.startswith("clbvh: error:")
