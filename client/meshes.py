"""In-memory meshes as the (T,3,3) float32 triangles the client sends and traverses."""

from __future__ import annotations

import numpy as np

from .errors import MeshInputError


def mesh_triangles(mesh: object) -> np.ndarray:
    """An in-memory mesh as contiguous little-endian float32 (T,3,3) triangles.

    Accepts an object with ``.vertices`` (V,3) and ``.faces`` (F,3) (e.g. ``trimesh.Trimesh``,
    duck-typed so trimesh is never imported), a ``(vertices, faces)`` tuple, or anything
    array-like of shape (T,3,3). Raises :class:`MeshInputError` before anything is sent.
    """
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        return _indexed_triangles(mesh.vertices, mesh.faces)
    if isinstance(mesh, tuple) and len(mesh) == 2:
        return _indexed_triangles(*mesh)
    try:
        array = np.asarray(mesh)
    except (TypeError, ValueError) as exc:
        raise MeshInputError(f"cannot read {type(mesh).__name__} as triangles: {exc}") from exc
    if array.dtype.kind not in "iuf" or array.ndim != 3 or array.shape[1:] != (3, 3):
        raise MeshInputError(
            f"triangles must be a numeric (T, 3, 3) array, got shape {array.shape} of "
            f"{array.dtype}; pass indexed meshes as a (vertices, faces) tuple"
        )
    return np.ascontiguousarray(array, dtype="<f4")


def _indexed_triangles(vertices: object, faces: object) -> np.ndarray:
    vertex_array = np.asarray(vertices)
    face_array = np.asarray(faces)
    if vertex_array.dtype.kind not in "iuf" or vertex_array.ndim != 2 or (
        vertex_array.shape[1] != 3
    ):
        raise MeshInputError(f"vertices must be numeric (V, 3), got {vertex_array.shape} of "
                             f"{vertex_array.dtype}")
    if face_array.dtype.kind not in "iu" or face_array.ndim != 2 or face_array.shape[1] != 3:
        raise MeshInputError(f"faces must be integer (F, 3), got {face_array.shape} of "
                             f"{face_array.dtype}")
    if face_array.size and (face_array.min() < 0 or face_array.max() >= len(vertex_array)):
        # Checked here because numpy would wrap negative indices around silently.
        raise MeshInputError(
            f"face indices must lie in [0, {len(vertex_array)}), got "
            f"[{face_array.min()}, {face_array.max()}]"
        )
    return np.ascontiguousarray(vertex_array[face_array], dtype="<f4")
