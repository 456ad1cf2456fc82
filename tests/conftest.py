"""Shared test fixtures: corpus meshes (read by path, never copied) and small generated meshes."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent


def corpus_dir() -> Path:
    """``CLBVH_MESHES`` or ``<repo>/../shared/meshes``."""
    return Path(os.environ.get("CLBVH_MESHES", REPO.parent / "shared" / "meshes")).resolve()


def corpus_files() -> list[Path]:
    folder = corpus_dir()
    return sorted(folder.glob("*.ply")) if folder.is_dir() else []


def load_corpus_triangles(path: Path) -> np.ndarray:
    """(T,3,3) float32 triangles of a corpus mesh, exactly as stored (no vertex merging)."""
    import trimesh

    mesh = trimesh.load(path, force="mesh", process=False)
    return np.ascontiguousarray(mesh.vertices[mesh.faces], dtype=np.float32)


@pytest.fixture(scope="session")
def corpus() -> Path:
    folder = corpus_dir()
    if not folder.is_dir():
        pytest.skip(f"corpus folder {folder} not found (set CLBVH_MESHES)")
    return folder


def sphere_triangles(subdivisions: int = 3) -> np.ndarray:
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.ascontiguousarray(mesh.vertices[mesh.faces], dtype=np.float32)


def random_soup(count: int, seed: int = 0, size: float = 0.05) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centers = rng.random((count, 1, 3))
    return (centers + size * rng.standard_normal((count, 3, 3))).astype(np.float32)


def flat_grid(n: int = 16) -> np.ndarray:
    """2·n² triangles of a unit grid in the plane z = 0."""
    xs, ys = np.meshgrid(np.arange(n, dtype=np.float32), np.arange(n, dtype=np.float32))
    x0, y0 = xs.ravel(), ys.ravel()
    z = np.zeros_like(x0)
    a = np.stack([x0, y0, z], -1)
    b = np.stack([x0 + 1, y0, z], -1)
    c = np.stack([x0 + 1, y0 + 1, z], -1)
    d = np.stack([x0, y0 + 1, z], -1)
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.float32)
