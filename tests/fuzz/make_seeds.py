"""Write the fuzz targets' seeds: a few small valid inputs per target.

    python -m tests.fuzz.make_seeds      # from the repository root; rewrites tests/fuzz/seeds/

Made here from tiny generated meshes (never corpus meshes), so every seed is a few hundred
bytes to a few kilobytes and the same on every run (but for the build timings in the
instanced container's statistics).
"""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import trimesh

SEEDS = Path(__file__).resolve().parent / "seeds"


def _triangles(count: int = 6, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.random((count, 1, 3)) + 0.2 * rng.standard_normal((count, 3, 3))).astype(
        np.float32)


def _mesh(triangles: np.ndarray) -> trimesh.Trimesh:
    return trimesh.Trimesh(triangles.reshape(-1, 3), np.arange(triangles.size // 3)
                           .reshape(-1, 3), process=False)


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def _scene(instanced: bool) -> trimesh.Scene:
    scene = trimesh.Scene()
    box = trimesh.creation.box()
    scene.add_geometry(box, geom_name="box", node_name="a")
    if instanced:
        moved = np.eye(4)
        moved[:3, 3] = (3.0, 0.0, 0.0)
        scene.add_geometry(box, geom_name="box", node_name="b", transform=moved)
    scene.add_geometry(_mesh(_triangles(4, 2)), geom_name="soup", node_name="c")
    return scene


def _gltf(scene: trimesh.Scene) -> bytes:
    files = scene.export(file_type="gltf", embed_buffers=True)
    return files["model.gltf"]


def mesh_seeds() -> dict[str, dict[str, bytes]]:
    tri = _triangles()
    mesh = _mesh(tri)
    quads = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]],
                            process=False)
    ascii_obj = b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\nf 1 3 4\n"
    seeds = {
        "ply": {"binary.ply": mesh.export(file_type="ply"),
                "ascii.ply": mesh.export(file_type="ply", encoding="ascii"),
                "big-endian.ply": _big_endian_ply(tri)},
        "obj": {"mesh.obj": mesh.export(file_type="obj").encode(), "quads.obj": ascii_obj},
        "stl": {"binary.stl": mesh.export(file_type="stl"),
                "ascii.stl": mesh.export(file_type="stl_ascii").encode()},
        "off": {"mesh.off": mesh.export(file_type="off").encode(),
                "quads.off": quads.export(file_type="off").encode()},
        "glb": {"mesh.glb": _scene(False).export(file_type="glb"),
                "instanced.glb": _scene(True).export(file_type="glb")},
        "gltf": {"mesh.gltf": _gltf(_scene(False)), "instanced.gltf": _gltf(_scene(True))},
        "npy": {"float32.npy": _npy(tri), "float16.npy": _npy(tri.astype(np.float16)),
                "big-endian-float64.npy": _npy(tri.astype(">f8")),
                "int16.npy": _npy((tri * 100).astype(np.int16))},
        "raw": {"triangles.raw": tri.astype("<f4").tobytes()},
    }
    seeds["sniff"] = {name: data for group in seeds.values() for name, data in group.items()}
    return seeds


def _big_endian_ply(tri: np.ndarray) -> bytes:
    count = tri.shape[0]
    header = (f"ply\nformat binary_big_endian 1.0\nelement vertex {3 * count}\n"
              "property float x\nproperty float y\nproperty float z\n"
              f"element face {count}\nproperty list uchar int vertex_indices\nend_header\n")
    faces = np.zeros(count, [("n", "u1"), ("i", ">i4", (3,))])
    faces["n"] = 3
    faces["i"] = np.arange(3 * count).reshape(-1, 3)
    return header.encode() + tri.astype(">f4").tobytes() + faces.tobytes()


def wire_seeds() -> dict[str, bytes]:
    from clbvh.client.wire import encode
    from clbvh.service.engine import build

    result = build(_triangles(9, 3))
    arrays = {name: getattr(result, name) for name in ("node_min", "node_max", "left", "right",
                                                       "first", "count", "prim_index")}
    stats = {"triangles": 9, "note": "seed"}
    return {"v2.bvh": encode(arrays, stats, triangle_count=9),
            "v1.bvh": encode(arrays, stats, triangle_count=9, version=1),
            "leaf.bvh": encode({**_leaf_arrays()}, {}, triangle_count=1)}


def _leaf_arrays() -> dict[str, np.ndarray]:
    return {"node_min": np.zeros((1, 3), np.float32), "node_max": np.ones((1, 3), np.float32),
            "left": np.full(1, -1, np.int32), "right": np.full(1, -1, np.int32),
            "first": np.zeros(1, np.int32), "count": np.ones(1, np.int32),
            "prim_index": np.zeros(1, np.int32)}


def instanced_seeds() -> dict[str, bytes]:
    from clbvh.service.input.scenes import build_instanced

    return {"scene.inst": build_instanced(_scene(True).export(file_type="glb")).to_bytes()}


def refit_seeds() -> dict[str, bytes]:
    from .targets import _refit_topology

    count = _refit_topology().triangle_count
    moved = _triangles(count, 0) + np.float32(0.5)
    return {"moved.raw": moved.astype("<f4").tobytes(),
            "zeros.raw": bytes(36 * count)}


def main() -> None:
    groups = {f"mesh-{fmt}": files for fmt, files in mesh_seeds().items()}
    groups["scene"] = {name: data for name, data in groups["mesh-sniff"].items()
                       if name.endswith((".glb", ".gltf"))}
    groups["wire"] = wire_seeds()
    groups["instanced"] = instanced_seeds()
    groups["refit"] = refit_seeds()
    shutil.rmtree(SEEDS, ignore_errors=True)
    for target, files in groups.items():
        folder = SEEDS / target
        folder.mkdir(parents=True)
        for name, data in files.items():
            (folder / name).write_bytes(data)
    sizes = {t: sum(len(d) for d in f.values()) for t, f in groups.items()}
    print(json.dumps(sizes))


if __name__ == "__main__":
    main()
