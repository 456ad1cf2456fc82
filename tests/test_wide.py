"""Wide layouts end to end: the SAH collapse (service/engine/collapse.py), its wire format
(client/wire/wide.py), ``WideBVH.intersect`` against the binary tree, the CLI and a real
server answering ``layout=bvh4|bvh8`` to the real client."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from clbvh.client import BVH, Client, FormatError, OptionRejected, WideBVH, wire
from clbvh.client.wire.layout import HEADER_SIZE
from clbvh.service.engine import build
from clbvh.service.engine.collapse import collapse, node_areas
from clbvh.service.engine.errors import OptionError
from clbvh.service.engine.options import BuildOptions
from clbvh.service.engine.stats import node_depths
from conftest import corpus_files, flat_grid, load_corpus_triangles, random_soup, sphere_triangles
from test_service import running_server

SMALL_MESHES = {
    "sphere": lambda: sphere_triangles(3),
    "soup": lambda: random_soup(3000, seed=4),
    "grid": lambda: flat_grid(24),
    "one": lambda: random_soup(1, seed=2),
    "few": lambda: random_soup(9, seed=3),
}


def _rays(triangles: np.ndarray, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Rays from around the mesh's box towards points inside it (most of them hit)."""
    rng = np.random.default_rng(seed)
    points = triangles.reshape(-1, 3).astype(np.float64)
    lo, hi = points.min(axis=0), points.max(axis=0)
    extent = np.maximum(hi - lo, 1e-3)
    origins = rng.uniform(lo - extent, hi + extent, (count, 3))
    targets = rng.uniform(lo, hi, (count, 3))
    # A third aimed at triangle centroids: hits on every mesh, flat ones included.
    aimed = rng.integers(0, triangles.shape[0], count // 3)
    targets[: aimed.size] = triangles[aimed].astype(np.float64).mean(axis=1)
    return origins, targets - origins


def _check_collapse(binary, wide, width: int, triangles: np.ndarray) -> None:
    """The wide tree is a valid tree over the binary one's leaves and boxes."""
    assert wire.check_wide(wide.arrays(), triangles.shape[0]) == width
    leaf = wide.count > 0
    # Every triangle in exactly one leaf.
    slots = np.concatenate([np.arange(f, f + c) for f, c in zip(wide.first[leaf],
                                                               wide.count[leaf], strict=True)])
    assert np.array_equal(np.sort(wide.prim_index[slots]), np.arange(triangles.shape[0]))
    # Leaf boxes contain their triangles, exactly in float32.
    for f, c, lo, hi in zip(wide.first[leaf], wide.count[leaf], wide.node_min[leaf],
                            wide.node_max[leaf], strict=True):
        points = triangles[binary.prim_index[f:f + c]].reshape(-1, 3)
        assert (points >= lo).all() and (points <= hi).all()
    # Children inside their parents (exact float32), 2..W children per interior node.
    present = wide.children >= 0
    parent = np.repeat(np.arange(wide.node_count), present.sum(axis=1))
    child = wide.children[present]
    assert (wide.node_min[child] >= wide.node_min[parent]).all()
    assert (wide.node_max[child] <= wide.node_max[parent]).all()
    assert (present.sum(axis=1)[~leaf] >= 2).all() and present.sum(axis=1).max() <= width
    # The wide tree is no deeper than the binary one and its leaves are the binary leaves.
    assert wide.stats["wide_depth"] <= int(node_depths(binary.left).max())
    assert wide.stats["wide_leaf_count"] == int(np.count_nonzero(binary.left < 0))
    assert wide.stats["wide_sah_cost"] == pytest.approx(wide.stats["wide_sah_cost_programme"],
                                                        rel=1e-12)


def _greedy_cost(binary, width: int, c_trav: float, c_isect: float) -> float:
    """An independent collapse to compare with: each wide node opens its child of largest
    area until it has W children (the greedy rule the optimal programme must not lose to)."""
    area = node_areas(binary.node_min, binary.node_max)
    cost, stack = 0.0, [0]
    while stack:
        node = stack.pop()
        if binary.left[node] < 0:
            cost += c_isect * area[node] * binary.count[node]
            continue
        cost += c_trav * area[node]
        slots = [int(binary.left[node]), int(binary.right[node])]
        while len(slots) < width:
            inner = [s for s in slots if binary.left[s] >= 0]
            if not inner:
                break
            largest = max(inner, key=lambda s: area[s])
            at = slots.index(largest)
            slots[at:at + 1] = [int(binary.left[largest]), int(binary.right[largest])]
        stack.extend(slots)
    return cost


# ------------------------------------------------------------------------------ the collapse


@pytest.mark.parametrize("width", [4, 8])
@pytest.mark.parametrize("name", sorted(SMALL_MESHES))
def test_collapse_is_a_valid_tree_cheaper_than_greedy(name: str, width: int) -> None:
    triangles = SMALL_MESHES[name]()
    options = BuildOptions(max_leaf_size=4)
    binary = build(triangles, options)
    wide = collapse(binary, width, options.c_trav, options.c_isect)
    _check_collapse(binary, wide, width, triangles)
    greedy = _greedy_cost(binary, width, options.c_trav, options.c_isect)
    assert wide.stats["wide_sah_cost"] <= greedy * (1 + 1e-12)
    assert wide.stats["wide_sah_cost"] <= binary.stats["sah_cost"] * (1 + 1e-12)


def test_collapse_to_two_is_the_binary_tree_and_wider_is_cheaper() -> None:
    triangles = random_soup(5000, seed=9)
    options = BuildOptions()
    binary = build(triangles, options)
    two = collapse(binary, 2, options.c_trav, options.c_isect)
    assert two.node_count == binary.node_count
    assert two.stats["wide_sah_cost"] == pytest.approx(binary.stats["sah_cost"], rel=1e-12)
    four = collapse(binary, 4, options.c_trav, options.c_isect)
    eight = collapse(binary, 8, options.c_trav, options.c_isect)
    assert eight.stats["wide_sah_cost"] <= four.stats["wide_sah_cost"] < two.stats[
        "wide_sah_cost"]
    assert eight.node_count < four.node_count < two.node_count


def test_build_with_a_layout_is_deterministic_and_reports_the_wide_cost() -> None:
    triangles = sphere_triangles(4)
    options = BuildOptions(layout="bvh8", method="sweep")
    first, second = build(triangles, options), build(triangles, options)
    blobs = [wire.encode_wide(r.wide.arrays(), {}, triangle_count=triangles.shape[0])
             for r in (first, second)]
    assert blobs[0] == blobs[1]
    stats = first.stats
    assert stats["layout"] == "bvh8" and stats["options"]["layout"] == "bvh8"
    assert stats["wide_node_count"] == first.wide.node_count
    assert 0 < stats["wide_sah_cost"] < stats["sah_cost"]
    assert build(triangles, BuildOptions()).wide is None


def test_layout_option_is_validated() -> None:
    with pytest.raises(OptionError, match="layout"):
        BuildOptions(layout="bvh3")  # type: ignore[arg-type]


# ------------------------------------------------------------------------------ closest hits


def _assert_same_hits(binary_hits: dict, wide_hits: dict, triangles: np.ndarray,
                      origins: np.ndarray, directions: np.ndarray) -> None:
    assert np.array_equal(binary_hits["t"], wide_hits["t"])
    differ = np.flatnonzero(binary_hits["prim"] != wide_hits["prim"])
    # Another triangle at exactly the same distance (a shared edge or vertex) is the only
    # allowed difference: both are hits at that t.
    from clbvh.client.intersect import brute_force_closest_hit

    for ray in differ:
        for prim in (binary_hits["prim"][ray], wide_hits["prim"][ray]):
            alone = brute_force_closest_hit(triangles[prim:prim + 1], origins[ray:ray + 1],
                                            directions[ray:ray + 1])
            assert alone["t"][0] == binary_hits["t"][ray]
    assert differ.size <= max(3, origins.shape[0] // 500)


@pytest.mark.parametrize("width", [4, 8])
@pytest.mark.parametrize("name", ["sphere", "soup", "grid", "few"])
def test_wide_closest_hits_equal_the_binary_trees(name: str, width: int) -> None:
    triangles = SMALL_MESHES[name]()
    binary = build(triangles, BuildOptions(max_leaf_size=2))
    wide = collapse(binary, width)
    origins, directions = _rays(triangles, 3000, seed=width)
    expected = BVH(binary.arrays(), binary.stats).intersect(origins, directions, triangles)
    got = WideBVH(wide.arrays(), wide.stats).intersect(origins, directions, triangles)
    assert np.isfinite(expected["t"]).mean() > 0.2
    _assert_same_hits(expected, got, triangles, origins, directions)
    # Fewer wide nodes are entered than binary ones (W boxes per step).
    assert got["tri_tests"].sum() <= expected["tri_tests"].sum() * 1.05


@pytest.mark.slow
@pytest.mark.parametrize("path", corpus_files(), ids=lambda p: p.stem)
def test_wide_closest_hits_equal_the_binary_trees_on_the_corpus(path: Path) -> None:
    triangles = load_corpus_triangles(path)
    binary = build(triangles, BuildOptions())
    origins, directions = _rays(triangles, 3000, seed=1)
    expected = BVH(binary.arrays(), binary.stats).intersect(origins, directions, triangles)
    assert np.isfinite(expected["t"]).mean() > 0.2
    for width in (4, 8):
        wide = collapse(binary, width)
        assert wire.check_wide(wide.arrays(), triangles.shape[0]) == width
        got = WideBVH(wide.arrays(), wide.stats, check=False).intersect(origins, directions,
                                                                       triangles)
        _assert_same_hits(expected, got, triangles, origins, directions)


# ------------------------------------------------------------------------------ wire format


@pytest.fixture(scope="module")
def wide_blob() -> tuple[bytes, np.ndarray]:
    triangles = random_soup(600, seed=5)
    result = build(triangles, BuildOptions(layout="bvh4", max_leaf_size=3))
    return (wire.encode_wide(result.wide.arrays(), result.stats,
                             triangle_count=triangles.shape[0]), triangles)


def test_wire_round_trip_is_exact(wide_blob, tmp_path: Path) -> None:
    blob, triangles = wide_blob
    bvh = WideBVH.from_bytes(blob)
    assert bvh.width == 4 and bvh.triangle_count == triangles.shape[0]
    assert bvh.to_bytes() == blob
    bvh.save(tmp_path / "tree.clbvh")
    loaded = WideBVH.load(tmp_path / "tree.clbvh")
    for name, array in bvh.arrays().items():
        assert np.array_equal(getattr(loaded, name), array)
    layout, arrays, stats = wire.decode_any(blob)
    assert layout == "bvh4" and stats == bvh.stats
    assert np.array_equal(arrays["children"], bvh.children)
    bvh.to_npz(tmp_path / "tree.npz")
    with np.load(tmp_path / "tree.npz") as npz:
        assert npz["children"].dtype == np.int32 and npz["children"].shape == (
            bvh.node_count, 4)
        assert (npz["children"][npz["count"] > 0] == -1).all()
        for name in wire.WIDE_ARRAY_NAMES:
            assert np.array_equal(npz[name], getattr(bvh, name))
    assert wire.peek_layout(blob) == wire.LAYOUT_BVH4


def test_a_bvh2_reader_names_the_wide_reader(wide_blob) -> None:
    with pytest.raises(FormatError, match="decode_wide"):
        wire.decode(wide_blob[0])
    binary = build(random_soup(50), BuildOptions())
    plain = wire.encode(binary.arrays(), {}, triangle_count=50)
    assert wire.decode_any(plain)[0] == "bvh2"
    with pytest.raises(FormatError, match="not a wide tree"):
        wire.decode_wide(plain)


def _reencoded(blob: bytes, change) -> bytes:
    """The blob's arrays changed by ``change`` and written again (a valid checksum)."""
    decoded = wire.decode_wide(blob)
    arrays = {name: np.array(array) for name, array in decoded.arrays.items()}
    change(arrays)
    return wire.encode_wide(arrays, decoded.stats, triangle_count=decoded.triangle_count,
                            check_tree=False)


def _interior(arrays) -> int:
    return int(np.flatnonzero(arrays["count"] == 0)[0])


DAMAGES = {
    "child out of range": (lambda a: a["children"].__setitem__((0, 0), 10**6), "outside"),
    "child below -1": (lambda a: a["children"].__setitem__((0, 1), -5), "outside"),
    "child reached twice": (lambda a: a["children"].__setitem__((0, 1), a["children"][0, 0]),
                            "reached"),
    "child before parent": (lambda a: a["children"].__setitem__(
        (int(a["children"][0, 0]), 0), 0) if a["count"][a["children"][0, 0]] == 0 else
        a["children"].__setitem__((0, 0), 0), "after it"),
    "gap in children": (lambda a: a["children"].__setitem__((0, 0), -1), "after a -1"),
    "nan box": (lambda a: a["node_min"].__setitem__((3, 1), np.nan), "not finite"),
    "inverted box": (lambda a: a["node_max"].__setitem__((2, 0), a["node_min"][2, 0] - 1),
                     "min > max"),
    "child box outside": (lambda a: a["node_max"].__setitem__(
        (int(a["children"][0, 1]), 2), a["node_max"][0, 2] + 1), "inside its parent"),
    "leaves overlap": (lambda a: a["first"].__setitem__(
        int(np.flatnonzero(a["count"] > 0)[1]), a["first"][np.flatnonzero(a["count"] > 0)[0]]),
        "tile|first"),
    "leaf with children": (lambda a: a["count"].__setitem__(0, 1), "leaf|hold"),
    "prim out of range": (lambda a: a["prim_index"].__setitem__(0, 10**6), "outside"),
    "prim twice": (lambda a: a["prim_index"].__setitem__(1, a["prim_index"][0]),
                   "more than once"),
}


@pytest.mark.parametrize("damage", sorted(DAMAGES))
def test_damaged_trees_are_refused(wide_blob, damage: str) -> None:
    change, message = DAMAGES[damage]
    bad = _reencoded(wide_blob[0], change)
    with pytest.raises(FormatError, match=message):
        WideBVH.from_bytes(bad)


def test_damaged_bytes_are_refused(wide_blob) -> None:
    blob = wide_blob[0]
    for offset in (HEADER_SIZE + 5, len(blob) // 2, len(blob) - 6):
        flipped = bytearray(blob)
        flipped[offset] ^= 0x40
        with pytest.raises(FormatError, match="checksum"):
            WideBVH.from_bytes(bytes(flipped))
    with pytest.raises(FormatError, match="truncated"):
        WideBVH.from_bytes(blob[:-1])
    with pytest.raises(FormatError, match="trailing"):
        WideBVH.from_bytes(blob + b"\0")
    with pytest.raises(FormatError):
        WideBVH.from_bytes(blob[:40])
    tag = bytearray(blob)
    tag[16:24] = b"bvh6\0\0\0\0"
    with pytest.raises(FormatError, match="layout"):
        wire.decode_any(bytes(tag))


# ------------------------------------------------------------------------------ CLI, service


def test_cli_writes_a_wide_npz(tmp_path: Path) -> None:
    import trimesh

    mesh_path = tmp_path / "sphere.ply"
    trimesh.creation.icosphere(subdivisions=3).export(mesh_path)
    out = tmp_path / "sphere.npz"
    done = subprocess.run([sys.executable, "-m", "clbvh.service.cli", "build", str(mesh_path),
                           "--layout", "bvh8", "-o", str(out)], capture_output=True,
                          text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert done.returncode == 0, done.stderr
    assert "wide sah cost" in done.stdout
    with np.load(out) as npz:
        assert npz["children"].shape[1] == 8
        wire.check_wide({name: npz[name] for name in wire.WIDE_ARRAY_NAMES})


@pytest.mark.slow
def test_a_server_answers_wide_layouts_to_the_client() -> None:
    small = sphere_triangles(3)
    # Above the streaming threshold (65,536 triangles): a wide answer is still whole.
    large = random_soup(70_000, seed=8, size=0.003)
    with running_server() as server, Client(server.url, timeout=300.0) as client:
        for layout, width in (("bvh4", 4), ("bvh8", 8)):
            local = build(small, BuildOptions(layout=layout))
            bvh = client.build(small, layout=layout)
            assert isinstance(bvh, WideBVH) and bvh.width == width
            for name, array in local.wide.arrays().items():
                assert np.array_equal(getattr(bvh, name), array), name
            assert bvh.stats["wide_sah_cost"] == local.stats["wide_sah_cost"]
            again = client.build(small, layout=layout)  # from the cache: the same tree
            assert again.to_bytes() == bvh.to_bytes()
        stats = client.stats(small, layout="bvh8")
        assert stats["layout"] == "bvh8" and stats["wide_node_count"] > 0
        assert isinstance(client.build(small), BVH)  # the default stays bvh2
        big = client.build(large, layout="bvh8")
        assert isinstance(big, WideBVH) and big.triangle_count == large.shape[0]
        origins, directions = _rays(large, 500)
        expected = client.build(large).intersect(origins, directions, large)
        _assert_same_hits(expected, big.intersect(origins, directions, large), large,
                          origins, directions)
        with pytest.raises(OptionRejected, match="layout"):
            client.build(small, layout="bvh16")


# ------------------------------------------------------------------------------ the document


def _doc_tables() -> dict[str, list[dict[str, str]]]:
    """The tables of docs/FORMAT.md's "Wide trees" section, by the heading above each."""
    doc = (Path(__file__).resolve().parents[1] / "docs" / "FORMAT.md").read_text("utf-8")
    section = doc[doc.index("## Wide trees"): doc.index("## Versioning")]
    tables: dict[str, list[dict[str, str]]] = {}
    heading, rows = "", []
    for line in [*section.splitlines(), ""]:
        if line.startswith("#"):
            heading = line.lstrip("# ").split(" (")[0]
        elif line.startswith("|"):
            rows.append([cell.strip() for cell in line.strip().strip("|").split("|")])
        elif rows:
            tables[heading] = [dict(zip(rows[0], row, strict=True)) for row in rows[2:]]
            rows = []
    return tables


def test_the_document_is_enough_to_decode_a_wide_blob(wide_blob) -> None:
    """A decoder from the tables of docs/FORMAT.md alone (struct, zlib, numpy), without
    clbvh.client.wire, gives the reference decoder's arrays."""
    import json
    import struct
    import zlib

    blob, _ = wide_blob
    tables = _doc_tables()
    codes = {"u16": "H", "u32": "I", "u64": "Q", "bytes": "s"}
    header = {}
    for row in tables["Header"]:
        offset, size, kind = int(row["offset"]), int(row["size"]), row["type"]
        code = f"{size}s" if kind == "bytes" else codes[kind]
        header[row["field"].strip("`")] = struct.unpack_from("<" + code, blob, offset)[0]
    assert header["magic"] == b"\x89BVH\r\n\x1a\n" and header["layout"] == b"bvh4\0\0\0\0"
    width = 4
    assert header["total_length"] == len(blob)
    assert zlib.crc32(blob[:-4]) == int.from_bytes(blob[-4:], "little")
    fields = []
    for row in tables["Wide node record"]:
        kind = row["type"]
        shape = (3,) if kind == "3×f32" else (width,) if kind == "W×i32" else ()
        fields.append((row["field"].strip("`"), "<f4" if "f32" in kind else "<i4", shape))
    record = np.dtype(fields)
    assert record.itemsize == 32 + 4 * width
    stats_length, n, m = header["stats_length"], header["node_count"], header["prim_count"]
    nodes_at = (64 + stats_length + 15) // 16 * 16
    records = np.frombuffer(blob, record, n, nodes_at)
    prim_index = np.frombuffer(blob, "<i4", m, nodes_at + record.itemsize * n)
    assert nodes_at + record.itemsize * n + 4 * m == len(blob) - 4
    stats = json.loads(blob[64: 64 + stats_length])
    reference = wire.decode_wide(blob)
    assert stats == reference.stats
    for ours, theirs in (("min", "node_min"), ("max", "node_max"), ("first", "first"),
                         ("count", "count"), ("children", "children")):
        assert np.array_equal(records[ours], reference.arrays[theirs])
    assert np.array_equal(prim_index, reference.arrays["prim_index"])
