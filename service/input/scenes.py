"""Instanced scenes stay instanced: one BLAS per distinct mesh, one TLAS over the instances.

A glTF/GLB (or trimesh ``Scene``) that places one mesh many times is built as a two-level
structure instead of being flattened into every copy:

1. :func:`scene_instances` walks the scene graph (``graph.nodes_geometry``, the order in
   which ``meshio`` flattens, so instance *k* is the *k*-th block of the flattened mesh):
   each node gives a geometry name and a float64 4×4 world transform. Meshes are distinct
   by geometry name, or with ``dedupe="content"`` also by a hash of their float32
   triangles (two names for the same data share a BLAS). Each distinct mesh is validated
   by ``meshio`` like any mesh (range, NaN, ``drop_invalid``, ``max_triangles``).
2. One ``engine.build`` per distinct mesh (the BLAS), over its object-space float32
   triangles.
3. :func:`world_boxes`: each instance's world box is the box of the 8 transformed corners
   of its BLAS root box, computed in float64, widened by a bound on the float64 rounding
   error of the transform, then rounded outward to float32 (``np.nextafter`` toward
   −inf/+inf where the nearest float32 is not already outside). A box that contains the
   object-space vertices contains their affine images (convexity), so the world box
   contains every transformed vertex, whether evaluated exactly, in float64, or in float64
   and rounded to float32 (what flattening stores), by exact comparison.
4. The TLAS is an ordinary engine build over **one degenerate triangle per instance**,
   ``(min, max, max)``: the engine's primitive box is the min/max of a triangle's vertices,
   so that triangle's box *is* the world box, bit for bit, and its centroid is the box
   centre. One triangle rather than two keeps ``prim_index`` an instance index (no /2) and
   the SAH counting one primitive per instance; no dedicated box path is needed, so the
   TLAS gets every property of the engine (determinism, statistics, devices). The TLAS is
   built with the request's options except ``c_isect``, which is set to the mean cost of
   entering an instance (two box tests and, with the probability that a ray through its
   world box enters its BLAS root, its BLAS's SAH cost; :func:`tlas_options`): entering an
   instance costs a BLAS traversal, not a triangle test, and that is what the TLAS's leaf
   decisions must weigh (it gives leaves of about one instance).

Instances whose 3×3 part is singular or badly conditioned (condition number above
:data:`MAX_CONDITION`, e.g. a zero scale that squashes a mesh flat) cannot map rays into
object space; such an instance is *baked*: its world-space triangles (computed as
flattening computes them) become a BLAS of their own with the identity transform.

Defaults: ``instancing="auto"`` keeps a scene instanced when some mesh is placed more than
once (repeated geometry) and flattens it otherwise; ``"keep"`` always builds two levels,
``"flatten"`` never (the usual single BVH, ``meshio.load_triangles``). ``dedupe="name"``.

The result (:class:`InstancedBVH`) encodes as the "inst" container of docs/FORMAT.md
(``clbvh.client.wire.encode_instanced``); ``clbvh.client.instanced.InstancedBVH`` decodes
it and intersects rays.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ..engine.errors import (
    CoordinateOutOfRange,
    EmptyMesh,
    MeshError,
    MeshTooLarge,
    NonFiniteCoordinates,
    OptionError,
    UnreadableMesh,
)
from ..engine.geometry import area_scale, half_area
from ..engine.options import BuildOptions
from ..engine.result import BuildResult
from ..engine.stats import plain_json
from .meshio import (
    MAX_ABS_COORDINATE,
    Triangles,
    load_scene,
    load_triangles,
    normalize_format,
    scene_triangles,
)

Instancing = Literal["auto", "keep", "flatten"]
Dedupe = Literal["name", "content"]
INSTANCING_MODES: tuple[str, ...] = ("auto", "keep", "flatten")
DEDUPE_MODES: tuple[str, ...] = ("name", "content")
#: ``auto``: two levels when some mesh is placed more than once, else flattened.
DEFAULT_INSTANCING: Instancing = "auto"
DEFAULT_DEDUPE: Dedupe = "name"
#: Formats that carry a scene graph (instances); every other input is a single mesh.
SCENE_FORMATS = ("glb", "gltf")
#: Instances whose 3×3 part has a larger condition number are baked into world space.
MAX_CONDITION = 1e6

# Bound on the float64 rounding error of one coordinate of A·p + t (3 products, 3 sums):
# gamma(4) = 4u/(1 - 4u) times sum |a_ij p_j| + |t_i| (Higham, Theorem 3.5). Doubled, so
# that it also covers a caller evaluating the same vertex in float64 in another order.
_GAMMA4_F64 = 4.0 * 2.0**-53 / (1.0 - 4.0 * 2.0**-53)


# ------------------------------------------------------------------------------ the scene


@dataclass
class SceneInstances:
    """A scene's distinct meshes and its instances (one per geometry node)."""

    #: Distinct meshes, validated: object-space float32 triangles (world space if baked).
    meshes: list[Triangles]
    #: Geometry names of each distinct mesh (several with ``dedupe="content"``; a baked
    #: mesh is ``"<geometry>@<node>"``).
    names: list[list[str]]
    #: Per distinct mesh: True if it is a baked (world-space) instance.
    baked: list[bool]
    #: (K,) int32: the distinct mesh of every instance.
    mesh_of: np.ndarray
    #: (K, 4, 4) float64 object → world transforms (identity for baked instances).
    transforms: np.ndarray
    #: Scene-graph node name of every instance.
    nodes: list[str]
    dedupe: str = DEFAULT_DEDUPE

    @property
    def instance_count(self) -> int:
        return int(self.mesh_of.shape[0])

    @property
    def repeated(self) -> bool:
        """Some mesh is placed more than once (the scene has repeated geometry)."""
        return bool(np.bincount(self.mesh_of).max() > 1)

    @property
    def triangles_total(self) -> int:
        """Triangles a flattened build would hold (every copy, invalid ones included)."""
        per_mesh = np.array([m.source_triangles for m in self.meshes], dtype=np.int64)
        return int(per_mesh[self.mesh_of].sum())

    @property
    def triangles_stored(self) -> int:
        return int(sum(m.count for m in self.meshes))


def keep_instanced(mode: str, instances: SceneInstances) -> bool:
    """Whether ``mode`` builds this scene as two levels (``auto``: repeated geometry)."""
    check_mode(mode)
    return mode == "keep" or (mode == "auto" and instances.repeated)


def check_mode(mode: str | None = None, dedupe: str | None = None) -> None:
    """Refuse (``OptionError``) an unknown ``instancing`` or ``dedupe`` value."""
    if mode is not None and mode not in INSTANCING_MODES:
        raise OptionError(f"instancing must be one of {', '.join(INSTANCING_MODES)}",
                          option="instancing", value=mode)
    if dedupe is not None and dedupe not in DEDUPE_MODES:
        raise OptionError(f"dedupe must be one of {', '.join(DEDUPE_MODES)}",
                          option="dedupe", value=dedupe)


def scene_instances(source: Any, format: str | None = None, *, dedupe: str = DEFAULT_DEDUPE,
                    drop_invalid: bool = False,
                    max_triangles: int | None = None) -> SceneInstances:
    """The distinct meshes and instances of a scene (a ``trimesh.Scene``, or glb/gltf bytes
    or a path, read with ``meshio.load_scene``).

    ``max_triangles`` limits what is *stored*: every distinct mesh, their sum, and the
    instance count (the TLAS's primitives); a scene that would be huge flattened but is
    small instanced is accepted. Raises a ``MeshError`` for every problem with the scene.
    """
    check_mode(dedupe=dedupe)
    format = normalize_format(format) if format is not None else None
    scene = load_scene(source, format)
    entries = _geometry_nodes(scene, format, drop_invalid, max_triangles)
    invertible = _invertible_transforms(entries, format)
    distinct = _DistinctMeshes(dedupe)
    mesh_of: list[int] = []
    transforms: list[np.ndarray] = []
    for entry, keep in zip(entries, invertible, strict=True):
        if keep:
            mesh_of.append(distinct.by_name(entry, format, drop_invalid, max_triangles))
            transforms.append(entry.transform)
        else:  # baked: world-space triangles exactly as flattening computes them
            mesh_of.append(distinct.baked(entry, format, drop_invalid, max_triangles))
            transforms.append(np.eye(4))
    stored = sum(m.count for m in distinct.meshes)
    if max_triangles is not None and stored > max_triangles:
        raise MeshTooLarge(f"the scene's distinct meshes have {stored} triangles, more than "
                           f"the limit of {max_triangles}", triangles=int(stored),
                           max_triangles=int(max_triangles))
    return SceneInstances(distinct.meshes, distinct.names, distinct.is_baked,
                          np.array(mesh_of, dtype=np.int32), np.stack(transforms),
                          [e.node for e in entries], dedupe)


@dataclass
class _GeometryNode:
    """One node of the scene graph that places a mesh."""

    node: str
    name: str
    transform: np.ndarray  # (4, 4) float64, object -> world
    geometry: Any  # trimesh.Trimesh


def _geometry_nodes(scene: Any, format: str | None, drop_invalid: bool,
                    max_triangles: int | None) -> list[_GeometryNode]:
    """Every node that places a mesh with faces, in flattening order; an empty scene gets
    meshio's own error, too many instances ``MeshTooLarge``."""
    import trimesh

    what = f"the {format} data" if format else "the scene"
    entries: list[_GeometryNode] = []
    try:
        for node in scene.graph.nodes_geometry:
            transform, name = scene.graph[node]
            geometry = scene.geometry.get(name)
            if isinstance(geometry, trimesh.Trimesh) and len(geometry.faces):
                entries.append(_GeometryNode(str(node), str(name),
                                             np.array(transform, dtype=np.float64), geometry))
    except MeshError:
        raise
    except Exception as exc:
        raise UnreadableMesh(f"could not read {what}: {exc}", format=format) from exc
    if not entries:  # meshio's own error for the same scene (points, no meshes, no faces)
        scene_triangles(scene, format, drop_invalid=drop_invalid)
        raise EmptyMesh(f"{what} has no triangles", format=format, triangles_in_source=0)
    if max_triangles is not None and len(entries) > max_triangles:
        raise MeshTooLarge(f"the scene has {len(entries)} instances, more than the limit of "
                           f"{max_triangles}", instances=len(entries),
                           max_triangles=int(max_triangles))
    return entries


def _invertible_transforms(entries: list[_GeometryNode], format: str | None) -> np.ndarray:
    """Per node: whether its transform can map rays into object space (else it is baked).
    A non-finite transform is refused even with drop_invalid: no triangle of it is usable."""
    stack = np.stack([entry.transform for entry in entries])
    finite = np.isfinite(stack).all(axis=(1, 2))
    if not finite.all():
        node = entries[int(np.flatnonzero(~finite)[0])].node
        raise NonFiniteCoordinates(f"the transform of node {node!r} is not finite",
                                   format=format, node=node, instances=int((~finite).sum()))
    with np.errstate(divide="ignore", invalid="ignore"):
        condition = np.linalg.cond(stack[:, :3, :3])
    return np.isfinite(condition) & (condition <= MAX_CONDITION)


class _DistinctMeshes:
    """The distinct meshes found so far: by geometry name, and with ``dedupe="content"``
    also by a hash of their float32 triangles (two names for the same data share a BLAS)."""

    def __init__(self, dedupe: str) -> None:
        self.dedupe = dedupe
        self.meshes: list[Triangles] = []
        self.names: list[list[str]] = []
        self.is_baked: list[bool] = []
        self._by_name: dict[str, int] = {}
        self._by_content: dict[bytes, int] = {}

    def by_name(self, entry: _GeometryNode, format: str | None, drop_invalid: bool,
                max_triangles: int | None) -> int:
        """The mesh of an instanced node (validated once per geometry name)."""
        if entry.name not in self._by_name:
            triangles = _validated(entry.geometry.vertices, entry.geometry.faces, entry.name,
                                   format, drop_invalid, max_triangles)
            self._by_name[entry.name] = self._add(triangles, entry.name, False)
        return self._by_name[entry.name]

    def baked(self, entry: _GeometryNode, format: str | None, drop_invalid: bool,
              max_triangles: int | None) -> int:
        """A mesh of its own for a node baked into world space."""
        vertices = np.asarray(entry.geometry.vertices, dtype=np.float64)
        world = vertices @ entry.transform[:3, :3].T + entry.transform[:3, 3]
        name = f"{entry.name}@{entry.node}"
        triangles = _validated(world, entry.geometry.faces, name, format, drop_invalid,
                               max_triangles)
        return self._add(triangles, name, True)

    def _add(self, triangles: Triangles, name: str, is_baked: bool) -> int:
        if self.dedupe == "content" and not is_baked:
            digest = hashlib.blake2b(triangles.array.tobytes(), digest_size=20).digest()
            digest += np.array(triangles.array.shape, dtype=np.int64).tobytes()
            if digest in self._by_content:
                index = self._by_content[digest]
                self.names[index].append(name)
                return index
            self._by_content[digest] = len(self.meshes)
        self.meshes.append(triangles)
        self.names.append([name])
        self.is_baked.append(is_baked)
        return len(self.meshes) - 1


def _validated(vertices: Any, faces: Any, name: str, fmt: str | None, drop_invalid: bool,
               max_triangles: int | None) -> Triangles:
    """``meshio``'s validation of one mesh, its errors naming the geometry."""
    try:
        triangles = load_triangles((np.asarray(vertices), np.asarray(faces)),
                                   drop_invalid=drop_invalid, max_triangles=max_triangles)
    except MeshError as exc:
        raise type(exc)(f"geometry {name!r}: {exc.message}",
                        **{**exc.details, "geometry": name}) from exc
    triangles.format = fmt
    return triangles


# ------------------------------------------------------------------------------ boxes


def world_boxes(lo: np.ndarray, hi: np.ndarray, transforms: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Conservative float32 world boxes of object boxes ``[lo, hi]`` (K, 3) under the
    float64 transforms (K, 4, 4): see the module docstring, step 3."""
    lo64 = np.asarray(lo, dtype=np.float64)
    hi64 = np.asarray(hi, dtype=np.float64)
    bits = (np.arange(8)[:, None] >> np.arange(3)) & 1  # (8, 3): corner selectors
    corners = np.where(bits[None].astype(bool), hi64[:, None, :], lo64[:, None, :])
    linear = transforms[:, :3, :3]
    shift = transforms[:, :3, 3]
    world = np.einsum("kij,kcj->kci", linear, corners) + shift[:, None, :]
    magnitude = np.einsum("kij,kj->ki", np.abs(linear),
                          np.maximum(np.abs(lo64), np.abs(hi64))) + np.abs(shift)
    margin = 2.0 * _GAMMA4_F64 * magnitude
    wlo = np.nextafter(world.min(axis=1) - margin, -np.inf)
    whi = np.nextafter(world.max(axis=1) + margin, np.inf)
    return _round_down(wlo), _round_up(whi)


def _round_down(values: np.ndarray) -> np.ndarray:
    """The largest float32 ≤ each float64 value."""
    with np.errstate(over="ignore"):
        out = values.astype(np.float32)
    above = out.astype(np.float64) > values
    out[above] = np.nextafter(out[above], np.float32(-np.inf))
    return out


def _round_up(values: np.ndarray) -> np.ndarray:
    """The smallest float32 ≥ each float64 value."""
    with np.errstate(over="ignore"):
        out = values.astype(np.float32)
    below = out.astype(np.float64) < values
    out[below] = np.nextafter(out[below], np.float32(np.inf))
    return out


def box_triangles(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(K, 3, 3) float32: one degenerate triangle ``(lo, hi, hi)`` per box, whose vertex
    box is exactly ``[lo, hi]`` (the TLAS's primitives)."""
    lo32 = np.asarray(lo, dtype=np.float32)
    hi32 = np.asarray(hi, dtype=np.float32)
    return np.ascontiguousarray(np.stack([lo32, hi32, hi32], axis=1))


def stored_transforms(transforms: np.ndarray) -> np.ndarray:
    """(K, 4, 4) float64 holding exactly the float32 3×4 transforms the container stores."""
    out = np.array(transforms, dtype=np.float64)
    out[:, :3, :4] = out[:, :3, :4].astype(np.float32)
    out[:, 3] = (0.0, 0.0, 0.0, 1.0)
    return out


def _checked_boxes(instances: SceneInstances, blas: Sequence[BuildResult]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """World boxes conservative for both the float64 source transforms (what flattening
    applies) and the float32 transforms stored (what a traversal applies)."""
    roots_lo = np.stack([b.node_min[0] for b in blas])[instances.mesh_of]
    roots_hi = np.stack([b.node_max[0] for b in blas])[instances.mesh_of]
    lo, hi = world_boxes(roots_lo, roots_hi, instances.transforms)
    lo32, hi32 = world_boxes(roots_lo, roots_hi, stored_transforms(instances.transforms))
    lo, hi = np.minimum(lo, lo32), np.maximum(hi, hi32)
    beyond = ~(np.abs(lo) <= MAX_ABS_COORDINATE).all(axis=1) | \
        ~(np.abs(hi) <= MAX_ABS_COORDINATE).all(axis=1)
    if beyond.any():
        where = np.flatnonzero(beyond)
        raise CoordinateOutOfRange(
            f"{where.size} instances reach beyond ±2^100 in world space (first: node "
            f"{instances.nodes[int(where[0])]!r}); instancing=flatten with drop_invalid "
            "drops such triangles one by one", instances=[int(i) for i in where[:10]],
            max_abs_coordinate=MAX_ABS_COORDINATE)
    return lo, hi


def instance_areas(instances: SceneInstances, blas: Sequence[BuildResult], lo: np.ndarray,
                   hi: np.ndarray, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Half surface areas, per instance, of its world box ``[lo, hi]`` and of its BLAS root
    box's image under its transform (a parallelepiped inside the world box), scaled by
    ``scale`` (both times ``scale**2``). Their ratio is the probability that a uniformly
    random ray through the world box also enters the BLAS root (Cauchy's formula for
    nested convex bodies), the SAH's own assumption."""

    roots_lo = np.stack([b.node_min[0] for b in blas]).astype(np.float64)[instances.mesh_of]
    roots_hi = np.stack([b.node_max[0] for b in blas]).astype(np.float64)[instances.mesh_of]
    edges = instances.transforms[:, :3, :3] * ((roots_hi - roots_lo) * scale)[:, None, :]
    a, b, c = edges[:, :, 0], edges[:, :, 1], edges[:, :, 2]
    image = sum(np.linalg.norm(np.cross(u, v), axis=1) for u, v in ((a, b), (b, c), (c, a)))
    box = half_area(np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64), scale)
    return box, np.minimum(image, box)


def _entry_costs(instances: SceneInstances, blas: Sequence[BuildResult], lo: np.ndarray,
                 hi: np.ndarray, options: BuildOptions, scale: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Per instance: SA(world box) and SA(world box)·c_trav + SA(root image)·C_BLAS, the
    area-weighted cost of an instance once its TLAS leaf is reached, less the leaf's
    own ``c_trav``·SA(leaf) for testing its world box."""
    costs = np.array([float(b.stats["sah_cost"]) for b in blas])  # type: ignore[arg-type]
    box, image = instance_areas(instances, blas, lo, hi, scale)
    return box, options.c_trav * box + image * costs[instances.mesh_of]


def tlas_options(options: BuildOptions, instances: SceneInstances,
                 blas: Sequence[BuildResult], lo: np.ndarray, hi: np.ndarray) -> BuildOptions:
    """The TLAS's options: ``options`` with ``c_isect`` = the mean over instances of what an
    instance costs in a leaf of its own: ``c_trav`` (its world box test) + ``c_trav`` (its
    BLAS root test) + P(root | world box) · its BLAS's SAH cost. Entering an instance costs
    a BLAS traversal, not a triangle test; that is what the TLAS's leaf decisions weigh."""
    box, weighted = _entry_costs(instances, blas, lo, hi, options, 1.0)
    per = options.c_trav + np.divide(weighted, box, out=np.full_like(box, options.c_trav),
                                     where=box > 0)
    mean = float(per.mean())
    if not 0.0 < mean < 1e5:  # cannot happen for finite trees; keep the options valid
        return options
    return options.replace(c_isect=mean)


# ------------------------------------------------------------------------------ result


@dataclass
class InstancedBVH:
    """A two-level BVH: one BLAS per distinct mesh, a TLAS whose leaves index instances."""

    #: One engine build per distinct mesh (``prim_index`` into that mesh's triangles).
    blas: list[BuildResult]
    #: Triangles each BLAS's ``prim_index`` refers to (the mesh's source triangles).
    blas_triangle_counts: list[int]
    #: (K,) ``clbvh.client.wire.INSTANCE_DTYPE``: ``blas``, ``transform`` (3×4 float32,
    #: object → world), ``inverse`` (3×4 float32), ``min``/``max`` (the world box).
    instances: np.ndarray
    #: The engine build over the instances' world boxes; ``prim_index`` = instance index.
    tlas: BuildResult
    #: Container statistics (docs/FORMAT.md, "inst"): counts, costs, times, per-BLAS stats.
    stats: dict[str, object] = field(default_factory=dict)

    @property
    def instance_count(self) -> int:
        return int(self.instances.shape[0])

    def to_bytes(self) -> bytes:
        """The "inst" wire container (docs/FORMAT.md)."""
        from clbvh.client import wire

        tlas = wire.encode(self.tlas.arrays(), plain_json(self.tlas.stats),
                           triangle_count=self.instance_count)
        blas = [wire.encode(b.arrays(), plain_json(b.stats), triangle_count=count)
                for b, count in zip(self.blas, self.blas_triangle_counts, strict=True)]
        return wire.encode_instanced(tlas, blas, self.instances, plain_json(self.stats))

    @property
    def nbytes(self) -> int:
        """Bytes of the node arrays, prim indices and instance records held."""
        trees = [self.tlas, *self.blas]
        return int(self.instances.nbytes + sum(a.nbytes for t in trees
                                               for a in t.arrays().values()))




def instance_records(instances: SceneInstances, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The ``INSTANCE_DTYPE`` records: the float32 transform (the float64 source rounded
    once), its inverse (computed in float64 from the float32 transform, rounded once),
    world box and BLAS index."""
    from clbvh.client.wire import INSTANCE_DTYPE

    count = instances.instance_count
    stored = stored_transforms(instances.transforms)
    linear = stored[:, :3, :3]
    shift = stored[:, :3, 3]
    inverse = np.linalg.inv(linear)
    records = np.zeros(count, INSTANCE_DTYPE)
    records["transform"] = stored[:, :3, :4].astype(np.float32)
    records["inverse"] = np.concatenate(
        [inverse, -np.einsum("kij,kj->ki", inverse, shift)[:, :, None]], axis=2
    ).astype(np.float32)
    records["min"] = lo
    records["max"] = hi
    records["blas"] = instances.mesh_of
    return records


def two_level_cost(tlas: BuildResult, instances: SceneInstances,
                   blas: Sequence[BuildResult], lo: np.ndarray, hi: np.ndarray,
                   options: BuildOptions) -> float:
    """SAH cost of the two-level tree, relative to the TLAS root's area, in the model of
    ``stats.tree_statistics``: ``c_trav``·SA(n) for every TLAS interior node, and for each
    instance i of a TLAS leaf l: ``c_trav``·SA(l) (its world box test) + ``c_trav``·SA(box_i)
    (its BLAS root test) + SA(root image_i)·C_i (C_i its BLAS's ``sah_cost``, the expected
    cost once the root is entered). Comparable with a flattened tree's ``sah_cost``; exact
    under the SAH's assumptions for rotations and uniform scales, an estimate under
    non-uniform scales (which change the BLAS's area ratios)."""

    tlo = tlas.node_min.astype(np.float64)
    thi = tlas.node_max.astype(np.float64)
    scale = area_scale(tlo[0], thi[0])
    area = half_area(tlo, thi, scale)
    if area[0] == 0.0:  # all instances on one line or point: count tests, as stats.py does
        costs = np.array([float(b.stats["sah_cost"]) for b in blas])  # type: ignore[arg-type]
        return float(options.c_trav * (tlas.left >= 0).sum()
                     + (2 * options.c_trav + costs[instances.mesh_of]).sum())
    _, weighted = _entry_costs(instances, blas, lo, hi, options, scale)
    leaf = tlas.left < 0
    slot_cost = weighted[tlas.prim_index]
    prefix = np.concatenate([[0.0], np.cumsum(slot_cost)])
    first = tlas.first[leaf].astype(np.int64)
    count = tlas.count[leaf].astype(np.int64)
    leaf_cost = prefix[first + count] - prefix[first] + options.c_trav * count * area[leaf]
    total = options.c_trav * area[~leaf].sum() + leaf_cost.sum()
    return float(total / area[0])


def assemble(instances: SceneInstances, blas: Sequence[BuildResult], tlas: BuildResult,
             lo: np.ndarray, hi: np.ndarray, options: BuildOptions, tlas_opts: BuildOptions,
             seconds: float) -> InstancedBVH:
    """The :class:`InstancedBVH` of finished builds, with its statistics."""
    counts: list[int] = []
    for mesh in instances.meshes:  # engine.build made prim_index name source triangles
        counts.append(mesh.source_triangles)
    uses = np.bincount(instances.mesh_of, minlength=len(blas))
    device_seconds = [float(b.stats.get("build_seconds", 0.0)) for b in blas]  # type: ignore[arg-type]
    tlas_seconds = float(tlas.stats.get("build_seconds", 0.0))  # type: ignore[arg-type]
    stats: dict[str, object] = {
        "layout": "instanced",
        "dedupe": instances.dedupe,
        "instance_count": instances.instance_count,
        "blas_count": len(blas),
        "baked_instances": int(sum(uses[i] for i, b in enumerate(instances.baked) if b)),
        "triangles_total": instances.triangles_total,
        "triangles_stored": instances.triangles_stored,
        "dropped_triangles": int(sum(m.dropped for m in instances.meshes)),
        "sah_cost": two_level_cost(tlas, instances, blas, lo, hi, options),
        "tlas_sah_cost": tlas.stats.get("sah_cost"),
        "tlas_c_isect": tlas_opts.c_isect,
        "tlas_node_count": tlas.node_count,
        "tlas_max_depth": tlas.stats.get("max_depth"),
        "build_seconds": sum(device_seconds) + tlas_seconds,
        "blas_seconds": sum(device_seconds),
        "tlas_seconds": tlas_seconds,
        "seconds": seconds,
        "device": tlas.stats.get("device"),
        "options": options.to_dict(),
        "blas": [
            {"names": names, "instances": int(uses[i]), "baked": instances.baked[i],
             "triangles": int(blas[i].prim_index.shape[0]),
             "sah_cost": blas[i].stats.get("sah_cost"), "node_count": blas[i].node_count,
             "max_depth": blas[i].stats.get("max_depth"),
             "build_seconds": device_seconds[i]}
            for i, names in enumerate(instances.names)
        ],
        "instance_nodes": list(instances.nodes),
    }
    return InstancedBVH(list(blas), counts, instance_records(instances, lo, hi), tlas, stats)


# ------------------------------------------------------------------------------ builds


def build_instanced(source: Any, options: BuildOptions | None = None, device: Any = None, *,
                    format: str | None = None, dedupe: str = DEFAULT_DEDUPE,
                    max_triangles: int | None = None, devices: list[Any] | None = None,
                    build: Callable[..., BuildResult] | None = None) -> InstancedBVH:
    """Build the two-level BVH of a scene (``SceneInstances``, a ``trimesh.Scene``, or
    glb/gltf bytes or path) with ``engine.build`` (or ``build``) on ``device``/``devices``."""
    if build is None:
        from ..engine.api import build as engine_build

        build = engine_build
    options = options or BuildOptions()
    instances = source if isinstance(source, SceneInstances) else scene_instances(
        source, format, dedupe=dedupe, drop_invalid=options.drop_invalid,
        max_triangles=max_triangles)
    started = time.perf_counter()
    kwargs: dict[str, Any] = {"devices": devices} if devices else {}
    blas = [build(mesh, options, device, **kwargs) for mesh in instances.meshes]
    lo, hi = _checked_boxes(instances, blas)
    top_options = tlas_options(options, instances, blas, lo, hi)
    tlas = build(box_triangles(lo, hi), top_options, device, **kwargs)
    return assemble(instances, blas, tlas, lo, hi, options, top_options,
                    time.perf_counter() - started)


async def build_instanced_async(
    instances: SceneInstances, options: BuildOptions,
    schedule: Callable[[Any, BuildOptions], Awaitable[BuildResult]],
) -> InstancedBVH:
    """:func:`build_instanced` through an async ``schedule(triangles, options)`` (the
    service's scheduler): the BLAS one after the other, then the TLAS."""
    started = time.perf_counter()
    blas = [await schedule(mesh, options) for mesh in instances.meshes]
    lo, hi = _checked_boxes(instances, blas)
    top_options = tlas_options(options, instances, blas, lo, hi)
    tlas = await schedule(box_triangles(lo, hi), top_options)
    return assemble(instances, blas, tlas, lo, hi, options, top_options,
                    time.perf_counter() - started)
