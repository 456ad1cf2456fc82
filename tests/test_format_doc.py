"""docs/FORMAT.md is enough to read a blob: a decoder written from its tables alone.

The header, node record and trailer layouts are parsed out of the document's own tables
(offsets, sizes, types), the section offsets are the document's formulas (asserted to be
in its text), and nothing here imports ``clbvh.client.wire`` but the fixtures that make
the blobs. The decoder's arrays, statistics and T must equal the reference decoder's and
the engine's, for blobs of both versions; a cut blob (a chunked answer that failed after
its 200) must be refused by both.
"""

from __future__ import annotations

import ast
import json
import re
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import trimesh

DOC = (Path(__file__).resolve().parents[1] / "docs" / "FORMAT.md").read_text(encoding="utf-8")

#: The document's type names, as struct codes and numpy dtypes.
STRUCT_CODES = {"u16": "H", "u32": "I", "u64": "Q"}
NUMPY_TYPES = {"i32": ("<i4", ()), "3×f32": ("<f4", (3,)), "u32": ("<u4", ())}
#: The document's formulas for where the sections start, as it writes them.
FORMULAS = [
    "`nodes = 64`", "`interior_first = nodes + 32·N`",
    "`prim_index = align16(interior_first + 4·I)`", "`stats = align16(prim_index + 4·M)`",
    "`trailer = align16(stats + S)`", "L = `trailer + 16`",
    "`nodes = align16(64 + S)`", "`L − 4 = prim_index + 4·M`",
    "Header bytes 40–55 hold `stats_length` S (u64) and `total_length` L (u64)",
    "the CRC-32 of bytes `[0, L − 4)`",
]


class Refused(Exception):
    """The document's decoder refuses a blob."""


def doc_table(heading: str) -> list[dict[str, str]]:
    """The first table after the line ``heading``, as one dict per row (column -> cell)."""
    lines = DOC.splitlines()
    rows: list[list[str]] = []
    for line in lines[lines.index(heading) + 1:]:
        if line.startswith("|"):
            rows.append([cell.strip() for cell in line.strip().strip("|").split("|")])
        elif rows:
            break
    names, body = rows[0], rows[2:]  # rows[1] is the |---| line
    return [dict(zip(names, row, strict=True)) for row in body]


def field_name(cell: str) -> str:
    return cell.strip("`")


def literal(cell: str, pattern: str) -> bytes:
    """A byte value the document writes in a cell: hex pairs or a Python bytes literal."""
    found = re.search(pattern, cell)
    assert found, (cell, pattern)
    text = found.group(1)
    return ast.literal_eval(text) if text.startswith("b") else bytes.fromhex(text)


def header_struct() -> tuple[struct.Struct, list[str], dict[str, str]]:
    """The 64-byte header as the document's table lays it out."""
    rows = doc_table("## Header (64 bytes)")
    codes, names, values, at = ["<"], [], {}, 0
    for row in rows:
        offset, size = int(row["offset"]), int(row["size"])
        assert offset == at, f"the header table skips or overlaps bytes at {offset}"
        kind = row["type"]
        codes.append(f"{size}s" if kind == "bytes" else STRUCT_CODES[kind])
        name = field_name(row["field"])
        if name == "reserved":
            name = f"reserved_{offset}"
        names.append(name)
        values[name] = row["value / meaning"]
        at += size
    assert at == 64
    layout = struct.Struct("".join(codes))
    assert layout.size == 64
    return layout, names, values


def node_dtype() -> np.dtype:
    rows = doc_table("## Node record, layout `bvh2` (32 bytes)")
    fields, at = [], 0
    for row in rows:
        assert int(row["offset"]) == at
        base, shape = NUMPY_TYPES[row["type"]]
        fields.append((field_name(row["field"]), base, shape))
        at += int(row["size"])
    dtype = np.dtype(fields)
    assert dtype.itemsize == at == 32
    return dtype


def trailer_struct() -> tuple[struct.Struct, list[str]]:
    rows = doc_table("### Trailer (16 bytes, the blob's last)")
    assert [row["offset"] for row in rows] == ["L − 16", "L − 8", "L − 4"]
    layout = struct.Struct("<" + "".join(STRUCT_CODES[row["type"]] for row in rows))
    assert layout.size == 16
    return layout, [field_name(row["field"]) for row in rows]


def align16(x: int) -> int:
    return (x + 15) // 16 * 16


def zero(blob: bytes, start: int, end: int) -> None:
    if any(blob[start:end]):
        raise Refused(f"padding [{start}, {end}) is not zero")


def doc_decode(blob: bytes) -> tuple[dict[str, np.ndarray], dict[str, object], int]:
    """The seven engine arrays, the statistics and T of a blob, by the document alone."""
    header, names, values = header_struct()
    if len(blob) < header.size:
        raise Refused("shorter than a header")
    h = dict(zip(names, header.unpack_from(blob, 0), strict=True))
    if h["magic"] != literal(values["magic"], r"`([0-9A-F ]+)`"):
        raise Refused("magic")
    mark = re.search(r"`0x([0-9A-F]{4})`", values["byte_order"])  # a u16, as the doc says
    if mark is None or h["byte_order"] != int(mark.group(1), 16):
        raise Refused("byte order")
    if h["layout"] != literal(values["layout"], r'`(b"bvh2[^`]*")`'):
        raise Refused("layout")
    version = h["version"]
    n, i, m, t = h["node_count"], h["interior_count"], h["prim_count"], h["triangle_count"]
    if version not in (1, 2) or n != 2 * i + 1:
        raise Refused("version or counts")

    # Version 1 keeps S and L in bytes 40-55, which version 2 reserves.
    reserved = [k for k in h if k.startswith("reserved_")
                and (version == 2 or k not in ("reserved_40", "reserved_48"))]
    if any(h[k] for k in reserved):
        raise Refused("reserved header fields")
    if version == 2:
        trailer, trailer_names = trailer_struct()
        if len(blob) < 64 + 32 * n + trailer.size:
            raise Refused("truncated")
        fields = dict(zip(trailer_names, trailer.unpack_from(blob, len(blob) - 16),
                          strict=True))
        s = fields["stats_length"]
        nodes = 64
        interior_first = nodes + 32 * n
        prim_index = align16(interior_first + 4 * i)
        stats = align16(prim_index + 4 * m)
        trailer_at = align16(stats + s)
        length = trailer_at + 16
        if length != len(blob) or fields["reserved"] != 0:
            raise Refused("the counts and S do not give the blob's length")
        zero(blob, prim_index + 4 * m, stats)
        zero(blob, stats + s, trailer_at)
    else:
        s, length = struct.unpack_from("<QQ", blob, 40)
        stats = 64
        nodes = align16(64 + s)
        interior_first = nodes + 32 * n
        prim_index = align16(interior_first + 4 * i)
        if prim_index + 4 * m + 4 != length or length != len(blob):
            raise Refused("the counts and S do not give the blob's length")
        zero(blob, 64 + s, nodes)
    zero(blob, interior_first + 4 * i, prim_index)
    if zlib.crc32(blob[: length - 4]) != struct.unpack_from("<I", blob, length - 4)[0]:
        raise Refused("checksum")

    records = np.frombuffer(blob, node_dtype(), n, nodes)
    leaf = records["count"] != 0
    link = records["right_or_first"]
    # "Reading the engine's arrays back"
    right = np.where(leaf, -1, link).astype(np.int32)
    left = np.where(leaf, -1, link - 1).astype(np.int32)
    first = link.astype(np.int32)
    first[~leaf] = np.frombuffer(blob, "<i4", i, interior_first)
    arrays = {
        "node_min": np.array(records["min"]), "node_max": np.array(records["max"]),
        "left": left, "right": right, "first": first,
        "count": np.array(records["count"]),
        "prim_index": np.frombuffer(blob, "<i4", m, prim_index).copy(),
    }
    statistics = json.loads(blob[stats: stats + s].decode("utf-8"))
    return arrays, statistics, t


def documented_statistics_keys() -> set[str]:
    keys: set[str] = set()
    for row in doc_table("## Statistics of a bvh2 tree"):
        keys.update(re.findall(r"`([a-z_]+)`", row["key"]))
    return keys


# ---------------------------------------------------------------------------------------
# blobs from the engine (the only place the reference writer is used)


MESHES = {
    "box": lambda: trimesh.creation.box(),
    "icosphere": lambda: trimesh.creation.icosphere(subdivisions=2),
    "capsule": lambda: trimesh.creation.capsule(count=(8, 12)),
}


@pytest.fixture(scope="module")
def built() -> list[tuple[str, dict[str, np.ndarray], dict[str, object], int]]:
    from clbvh.service.engine import build
    from clbvh.service.options import BuildOptions

    trees = []
    for name, make in MESHES.items():
        triangles = np.asarray(make().triangles, dtype=np.float32)
        for options in (BuildOptions(), BuildOptions(max_leaf_size=1, method="sweep")):
            result = build(triangles, options)
            # T > M as after drop_invalid: prim_index refers to more input triangles
            extra = 5 if name == "capsule" else 0
            trees.append((name, result.arrays(), result.stats, triangles.shape[0] + extra))
    return trees


def test_the_document_states_the_layouts_it_is_read_by() -> None:
    for formula in FORMULAS:
        assert formula in DOC, formula
    header_struct()
    node_dtype()
    trailer_struct()


@pytest.mark.parametrize("version", [1, 2])
def test_a_decoder_from_the_document_reads_every_blob_as_the_reference_does(built, version):
    from clbvh.client import decode
    from clbvh.client.wire import encode

    documented = documented_statistics_keys()
    for name, arrays, stats, triangle_count in built:
        blob = encode(arrays, stats, triangle_count=triangle_count, version=version)
        ours, our_stats, t = doc_decode(blob)
        theirs, their_stats = decode(blob)
        assert t == triangle_count, name
        assert our_stats == their_stats == json.loads(json.dumps(their_stats)), name
        for key, array in arrays.items():
            for got in (ours[key], theirs[key]):
                assert got.dtype == array.dtype and got.shape == array.shape, (name, key)
                assert np.array_equal(got, array), (name, key)
        # every key the engine writes is in the document's statistics table
        assert set(stats) <= documented, (name, set(stats) - documented)


@pytest.mark.parametrize("version", [1, 2])
def test_a_cut_blob_is_refused_by_the_document_and_the_reference(built, version):
    """A chunked answer that failed after its 200 arrives cut: no length short of the
    whole blob decodes, by the document's rules or the reference's."""
    from clbvh.client import FormatError, decode
    from clbvh.client.wire import encode

    _, arrays, stats, triangle_count = built[0]
    blob = encode(arrays, stats, triangle_count=triangle_count, version=version)
    for cut in range(len(blob)):
        with pytest.raises(Refused):
            doc_decode(blob[:cut])
        with pytest.raises(FormatError):
            decode(blob[:cut])
    damaged = bytearray(blob)
    damaged[len(blob) // 2] ^= 1
    with pytest.raises(Refused, match="checksum"):
        doc_decode(bytes(damaged))
