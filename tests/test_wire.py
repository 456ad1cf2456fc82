"""The wire format (client/wire/, docs/FORMAT.md): exact round trips and every rejection."""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest
from clbvh.client import BVH, FormatError, wire

# ---------------------------------------------------------------------------------------
# small trees built by hand: median split on the longest centroid axis


def random_triangles(count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centers = rng.random((count, 1, 3))
    return (centers + 0.05 * rng.standard_normal((count, 3, 3))).astype(np.float32)


def median_split_tree(
    triangles: np.ndarray, max_leaf_size: int, depth_first: bool = False
) -> dict[str, np.ndarray]:
    """The engine's seven arrays for a median-split tree (siblings adjacent, children after
    their parent; breadth-first order, or depth-first to exercise other valid orders)."""
    centroids = triangles.mean(axis=1)
    order = np.arange(len(triangles))
    ranges = [(0, len(triangles))]
    left, right, first, count = [-1], [-1], [0], [0]
    pending = [0]
    while pending:
        node = pending.pop() if depth_first else pending.pop(0)
        start, end = ranges[node]
        if end - start <= max_leaf_size:
            first[node], count[node] = start, end - start
            continue
        span = centroids[order[start:end]]
        axis = int(np.argmax(span.max(axis=0) - span.min(axis=0)))
        order[start:end] = order[start:end][np.argsort(span[:, axis], kind="stable")]
        middle = (start + end) // 2
        child = len(ranges)
        ranges += [(start, middle), (middle, end)]
        left += [-1, -1]
        right += [-1, -1]
        first += [0, 0]
        count += [0, 0]
        left[node], right[node], first[node], count[node] = child, child + 1, start, 0
        pending += [child, child + 1]
    boxes = [triangles[order[s:e]].reshape(-1, 3) for s, e in ranges]
    return {
        "node_min": np.array([b.min(axis=0) for b in boxes], dtype=np.float32),
        "node_max": np.array([b.max(axis=0) for b in boxes], dtype=np.float32),
        "left": np.array(left, dtype=np.int32),
        "right": np.array(right, dtype=np.int32),
        "first": np.array(first, dtype=np.int32),
        "count": np.array(count, dtype=np.int32),
        "prim_index": order.astype(np.int32),
    }


def small_tree(seed: int = 0, triangles: int = 40, max_leaf_size: int = 3):
    return median_split_tree(random_triangles(triangles, seed), max_leaf_size)


def assert_identical(decoded: dict[str, np.ndarray], original: dict[str, np.ndarray]) -> None:
    assert set(decoded) == set(wire.ARRAY_NAMES)
    for name in wire.ARRAY_NAMES:
        assert decoded[name].dtype == original[name].dtype, name
        assert decoded[name].shape == original[name].shape, name
        assert decoded[name].tobytes() == original[name].tobytes(), name


def with_checksum(blob: bytes | bytearray) -> bytes:
    """``blob`` with its checksum recomputed, to reach the checks behind the CRC."""
    body = bytes(blob[:-4])
    return body + struct.pack("<I", zlib.crc32(body))


def patched(blob: bytes, offset: int, fmt: str, value: object, fix_crc: bool = True) -> bytes:
    data = bytearray(blob)
    struct.pack_into(fmt, data, offset, value)
    return with_checksum(data) if fix_crc else bytes(data)


# ---------------------------------------------------------------------------------------
# round trips


@pytest.mark.parametrize("depth_first", [False, True])
@pytest.mark.parametrize(("seed", "triangles", "max_leaf_size"),
                         [(0, 1, 1), (1, 2, 1), (2, 17, 1), (3, 50, 4), (4, 200, 8), (5, 9, 16)])
def test_round_trip_is_byte_identical(seed, triangles, max_leaf_size, depth_first):
    arrays = median_split_tree(random_triangles(triangles, seed), max_leaf_size, depth_first)
    stats = {"sah_cost": 12.5, "depth": 7, "name": "soup", "histogram": [1, 2, 3]}
    blob = wire.encode(arrays, stats)
    decoded, decoded_stats = wire.decode(blob)
    assert_identical(decoded, arrays)
    assert_traversable(decoded, triangles)
    assert decoded_stats == stats
    # one tree, one encoding: re-encoding the decoded tree gives the same bytes
    assert wire.encode(decoded, decoded_stats) == blob
    # skipping the whole-tree walk (the service, for the engine's own output) changes nothing
    assert wire.encode(arrays, stats, check_tree=False) == blob


def test_single_leaf_tree_has_no_interior_section():
    arrays = small_tree(triangles=3, max_leaf_size=8)
    assert arrays["left"].tolist() == [-1]
    blob = wire.encode(arrays, {})
    header = wire.read_header(blob)
    assert (header.node_count, header.interior_count, header.prim_count) == (1, 0, 3)
    assert_identical(wire.decode(blob)[0], arrays)


@pytest.mark.parametrize("stats", [
    {},
    {"histogram": list(range(20000)), "label": "ünïcödé ✓", "nested": {"a": [1.5, None, True]}},
])
def test_empty_and_big_statistics(stats):
    arrays = small_tree()
    blob = wire.encode(arrays, stats)
    decoded, decoded_stats = wire.decode(blob)
    assert decoded_stats == stats
    assert_identical(decoded, arrays)
    header = wire.read_header(blob)
    assert header.stats_length == len(json.dumps(stats, ensure_ascii=False,
                                                 separators=(",", ":")).encode())


def test_numpy_scalars_in_statistics_become_plain_json():
    blob = wire.encode(small_tree(), {"depth": np.int64(9), "cost": np.float32(0.5),
                                      "per_level": np.arange(3)})
    assert wire.decode(blob)[1] == {"depth": 9, "cost": 0.5, "per_level": [0, 1, 2]}


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), object()])
def test_statistics_must_be_strict_json(bad):
    with pytest.raises(FormatError, match="strict JSON"):
        wire.encode(small_tree(), {"value": bad})


def test_lossless_dtype_conversion_is_accepted_lossy_is_refused():
    arrays = small_tree()
    widened = {**arrays, "node_min": arrays["node_min"].astype(np.float64),
               "left": arrays["left"].astype(np.int64)}
    assert wire.encode(widened, {}) == wire.encode(arrays, {})
    lossy = {**arrays, "node_min": arrays["node_min"].astype(np.float64) + 1e-12}
    with pytest.raises(FormatError, match="without loss"):
        wire.encode(lossy, {})


# ---------------------------------------------------------------------------------------
# zero copy and alignment


def test_decoding_bytes_is_zero_copy_for_records_and_prim_index():
    blob = wire.encode(small_tree(), {"x": 1})
    blob_memory = np.frombuffer(blob, dtype=np.uint8)
    decoded, _ = wire.decode(blob)
    for name in ("node_min", "node_max", "count", "prim_index"):
        assert np.shares_memory(decoded[name], blob_memory), name
        assert not decoded[name].flags.writeable, name  # views on immutable bytes
    for name in ("left", "right", "first"):  # derived, so new arrays
        assert not np.shares_memory(decoded[name], blob_memory), name
        assert decoded[name].flags.c_contiguous, name


def test_decoding_a_bytearray_or_memoryview_gives_the_same_arrays():
    arrays = small_tree(seed=3)
    blob = wire.encode(arrays, {})
    assert_identical(wire.decode(bytearray(blob))[0], arrays)
    assert_identical(wire.decode(memoryview(blob))[0], arrays)
    with pytest.raises(FormatError, match="contiguous"):
        wire.decode(memoryview(blob + blob)[::2])


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("stats_length", [0, 1, 15, 16, 17, 100])
@pytest.mark.parametrize(("nodes", "interior"), [(1, 0), (3, 1), (7, 3), (9, 4)])
def test_array_sections_start_on_16_byte_boundaries(stats_length, nodes, interior, version):
    layout = wire.section_layout(nodes, interior, 5, stats_length, version)
    for offset in (layout.nodes_offset, layout.interior_first_offset, layout.prim_index_offset,
                   layout.stats_offset):
        assert offset % 16 == 0
    assert layout.arrays_end == layout.prim_index_offset + 4 * 5
    if version == 1:  # statistics, arrays, checksum
        assert layout.nodes_offset >= wire.HEADER_SIZE + stats_length
        assert layout.total_length == layout.arrays_end + 4
    else:  # arrays, statistics, 16-byte trailer ending in the checksum
        assert layout.nodes_offset == wire.HEADER_SIZE
        assert layout.arrays_end <= layout.stats_offset < layout.arrays_end + 16
        assert layout.trailer_offset == (layout.stats_offset + stats_length + 15) // 16 * 16
        assert layout.total_length == layout.trailer_offset + 16
    assert layout.checksum_offset == layout.total_length - 4


def test_decoded_views_sit_at_aligned_offsets_of_the_blob():
    blob = wire.encode(small_tree(), {"abc": 1})  # stats length 9: needs padding
    base = np.frombuffer(blob, dtype=np.uint8).ctypes.data
    decoded, _ = wire.decode(blob)
    for name in ("node_min", "prim_index"):
        assert (decoded[name].ctypes.data - base) % 16 == 0, name
    header = wire.read_header(blob)
    layout = wire.section_layout(header.node_count, header.interior_count,
                                 header.prim_count, header.stats_length)
    assert decoded["node_min"].ctypes.data - base == layout.nodes_offset
    assert decoded["prim_index"].ctypes.data - base == layout.prim_index_offset


@pytest.mark.parametrize("version", [1, 2])
def test_header_fields_sit_at_the_documented_offsets(version):
    arrays = small_tree(triangles=10, max_leaf_size=2)
    blob = wire.encode(arrays, {"k": 1}, triangle_count=12, version=version)
    assert blob[:8] == b"\x89BVH\r\n\x1a\n"
    assert struct.unpack_from("<H", blob, 8) == (version,)
    assert blob[10:12] == b"\xff\xfe"
    assert blob[16:24] == b"bvh2\0\0\0\0"
    n = len(arrays["left"])
    assert struct.unpack_from("<IIII", blob, 24) == (n, (n - 1) // 2, 10, 12)
    assert struct.unpack_from("<I", blob, len(blob) - 4) == (zlib.crc32(blob[:-4]),)
    if version == 1:
        assert struct.unpack_from("<QQQ", blob, 40) == (7, len(blob), 0)
        nodes = 80  # align16(64 + 7)
        assert blob[64:71] == b'{"k":1}'
    else:
        assert struct.unpack_from("<QQQ", blob, 40) == (0, 0, 0)  # lengths: in the trailer
        nodes = 64
        assert struct.unpack_from("<QI", blob, len(blob) - 16) == (7, 0)
        prim_end = ((nodes + 32 * n + 4 * ((n - 1) // 2) + 15) // 16 * 16) + 4 * 10
        stats_at = (prim_end + 15) // 16 * 16
        assert blob[stats_at: stats_at + 7] == b'{"k":1}'
        assert len(blob) == (stats_at + 7 + 15) // 16 * 16 + 16
    record = np.frombuffer(blob, wire.NODE_DTYPE, 1, nodes)[0]
    assert record["right_or_first"] == arrays["right"][0] and record["count"] == 0


def test_version_1_blobs_still_decode_to_the_same_tree():
    arrays = small_tree(seed=3, triangles=40, max_leaf_size=3)
    old = wire.encode(arrays, {"sah": 1.5}, version=1)
    new = wire.encode(arrays, {"sah": 1.5})
    assert wire.read_header(old).version == 1 and wire.read_header(new).version == 2
    for blob in (old, new):
        decoded, stats = wire.decode(blob)
        assert_identical(decoded, arrays)
        assert stats == {"sah": 1.5}
    assert wire.encode(wire.decode(old)[0], {"sah": 1.5}) == new


def test_arrays_first_then_statistics_gives_the_same_bytes():
    """The service's order (the arrays sent before the statistics exist) writes the very
    blob that ``encode`` writes, whatever the statistics' size."""
    arrays = small_tree(seed=4, triangles=60, max_leaf_size=2)
    for stats in ({"a": 1}, {"big": list(range(30000))}):  # the second outgrows the room
        writer = wire.BlobWriter(arrays, None, chunk_nodes=7)
        assert writer.total_length is None
        ends: list[int] = []
        writer.write_arrays(ends.append)
        assert ends[-1] == writer.layout.arrays_end
        blob = writer.finish(stats)
        assert ends == sorted(ends) and ends[-1] == len(blob) == writer.total_length
        assert bytes(blob) == wire.encode(arrays, stats)


def fed(blob: bytes, pieces: int, seed: int = 0, limit: int | None = None) -> wire.LinkDecoder:
    """A LinkDecoder fed ``blob`` (up to ``limit`` bytes) in ``pieces`` random pieces, as a
    receive buffer fills."""
    links = wire.LinkDecoder.start(blob[: wire.HEADER_SIZE])
    assert links is not None
    limit = len(blob) if limit is None else limit
    cuts = np.sort(np.random.default_rng(seed).integers(0, limit, pieces - 1))
    for end in [*cuts.tolist(), limit]:
        links.feed(memoryview(blob), end)
    return links


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("step", [1, 5, 1 << 16])
def test_links_derived_while_arriving_are_the_decoders(version, step, monkeypatch):
    """``LinkDecoder`` (what the client derives while an answer arrives) gives decode's
    left/right/first, whatever the pieces and steps; decode uses them when complete."""
    monkeypatch.setattr(wire.LinkDecoder, "STEP_NODES", step)
    monkeypatch.setattr(wire.LinkDecoder, "MIN_NODES", 1)
    for seed, triangles in ((1, 1), (2, 60), (3, 333)):
        arrays = small_tree(seed=seed, triangles=triangles, max_leaf_size=2)
        blob = wire.encode(arrays, {"s": seed}, version=version)
        for pieces in (1, 7, 50):
            links = fed(blob, pieces, seed)
            assert links.complete
            decoded, stats = wire.decode(blob, check_tree=False, links=links)
            assert_identical(decoded, arrays)
            assert decoded["left"] is links.left and stats == {"s": seed}
        half = fed(blob, 3, seed, limit=len(blob) // 2 if triangles > 1 else 70)
        assert not half.complete and half.arrays() is None
        assert_identical(wire.decode(blob, check_tree=False, links=half)[0], arrays)


def test_links_of_a_damaged_blob_are_not_used(blob, monkeypatch):
    """Records whose interior count disagrees with the header never complete, so decode
    derives (and refuses) as it would without them; with check_tree the walk runs."""
    monkeypatch.setattr(wire.LinkDecoder, "MIN_NODES", 1)
    arrays, _ = wire.decode(blob)
    leaf = int(np.flatnonzero(arrays["left"] == -1)[0])
    damaged = patched(blob, node_offset(blob, leaf, 28), "<i", 0)  # a leaf turned interior
    links = fed(damaged, 5)
    assert not links.complete
    with pytest.raises(FormatError, match="interior"):
        wire.decode(damaged, check_tree=False, links=links)
    good = fed(blob, 5)
    assert good.complete
    with pytest.raises(FormatError, match="interior"):
        wire.decode(damaged, check_tree=True, links=good)  # never taken with check_tree


def test_link_decoder_starts_only_for_large_bvh2_blobs(blob, monkeypatch):
    assert wire.read_header(blob).node_count < wire.LinkDecoder.MIN_NODES
    assert wire.LinkDecoder.start(blob[:64]) is None  # small: left to decode
    monkeypatch.setattr(wire.LinkDecoder, "MIN_NODES", 1)
    assert wire.LinkDecoder.start(blob[:64]) is not None
    assert wire.LinkDecoder.start(b"PK\x03\x04" + blob[4:64]) is None
    assert wire.LinkDecoder.start(patched(blob, 28, "<I", 1)[:64]) is None  # N != 2I + 1
    assert wire.LinkDecoder.start(patched(blob, 16, "8s", wire.LAYOUT_INSTANCED)[:64]) is None


# ---------------------------------------------------------------------------------------
# rejections


@pytest.fixture(scope="module")
def blob() -> bytes:
    return wire.encode(small_tree(seed=7, triangles=24, max_leaf_size=3), {"sah": 3.25})


def test_wrong_magic_is_refused(blob):
    with pytest.raises(FormatError, match="not a clbvh BVH blob"):
        wire.decode(b"PK\x03\x04" + blob[4:])
    with pytest.raises(FormatError, match="JSON"):
        wire.decode(b'{"error": "busy", "message": "come back later"}' + bytes(64))


def test_text_mode_damage_is_named(blob):
    with pytest.raises(FormatError, match="text-mode"):
        wire.decode(blob.replace(b"\r\n", b"\n", 1))


def test_unknown_version_is_refused(blob):
    with pytest.raises(FormatError, match="version 3 is not supported"):
        wire.decode(patched(blob, 8, "<H", 3))


def test_big_endian_and_unknown_byte_order_marks_are_refused(blob):
    with pytest.raises(FormatError, match="big-endian"):
        wire.decode(patched(blob, 10, "2s", b"\xfe\xff"))
    with pytest.raises(FormatError, match="byte-order mark"):
        wire.decode(patched(blob, 10, "2s", b"\x00\x00"))


def test_unknown_layout_tag_is_refused(blob):
    with pytest.raises(FormatError, match="unknown node layout"):
        wire.decode(patched(blob, 16, "8s", b"bvh4\0\0\0\0"))


@pytest.mark.parametrize(("offset", "fmt"), [(12, "<I"), (56, "<Q")])
def test_reserved_fields_must_be_zero(blob, offset, fmt):
    with pytest.raises(FormatError, match="reserved"):
        wire.decode(patched(blob, offset, fmt, 1))


def test_truncated_blobs_are_refused_at_every_cut(blob):
    for cut in sorted({0, 1, 7, 8, 12, 63, 64, 65, 100, len(blob) // 2, len(blob) - 4,
                       len(blob) - 1}):
        with pytest.raises(FormatError, match="truncated"):
            wire.decode(blob[:cut])


def test_trailing_bytes_are_refused(blob):
    with pytest.raises(FormatError, match="trailing bytes"):
        wire.decode(blob + b"\0")


@pytest.mark.parametrize("mask", [0x01, 0x80, 0xFF])
def test_any_flipped_byte_is_detected(blob, mask):
    for offset in range(len(blob)):
        damaged = bytearray(blob)
        damaged[offset] ^= mask
        with pytest.raises(FormatError):
            wire.decode(bytes(damaged))


def assert_traversable(arrays: dict[str, np.ndarray], triangle_count: int) -> None:
    """Walk the tree from the root: every node once, every index in range, every slot of
    prim_index in one leaf, every triangle at most once, finite boxes with min <= max."""
    seen = np.zeros(len(arrays["left"]), dtype=int)
    slots = np.zeros(len(arrays["prim_index"]), dtype=int)
    stack = [0]
    while stack:
        node = stack.pop()
        seen[node] += 1
        if arrays["left"][node] == -1:
            start, length = arrays["first"][node], arrays["count"][node]
            assert length >= 1 and start >= 0 and start + length <= len(arrays["prim_index"])
            slots[start: start + length] += 1
        else:
            assert arrays["right"][node] == arrays["left"][node] + 1 > node + 1
            stack += [int(arrays["left"][node]), int(arrays["right"][node])]
    assert (seen == 1).all()
    assert (slots == 1).all()
    assert ((arrays["prim_index"] >= 0) & (arrays["prim_index"] < triangle_count)).all()
    assert np.unique(arrays["prim_index"]).size == len(arrays["prim_index"])
    lo, hi = np.asarray(arrays["node_min"]), np.asarray(arrays["node_max"])
    assert np.isfinite(lo).all() and np.isfinite(hi).all() and (lo <= hi).all()


def test_without_checksum_damaged_structure_never_escapes_as_another_exception(blob):
    """The structure checks alone keep index damage from turning into crashes or bad trees."""
    header = wire.read_header(blob)
    layout = wire.section_layout(header.node_count, header.interior_count,
                                 header.prim_count, header.stats_length)
    refused = 0
    for offset in range(layout.nodes_offset, layout.checksum_offset):
        if offset < layout.interior_first_offset and (offset - layout.nodes_offset) % 32 < 24:
            continue  # box coordinates: any float is a valid (if wrong) box
        damaged = bytearray(blob)
        damaged[offset] ^= 0x40
        try:
            arrays, _ = wire.decode(bytes(damaged), verify_checksum=False)
        except FormatError:
            refused += 1
            continue
        assert_traversable(arrays, header.triangle_count)
    assert refused > 0


def test_checksum_mismatch_is_named(blob):
    with pytest.raises(FormatError, match="checksum mismatch"):
        wire.decode(blob[:-1] + bytes([blob[-1] ^ 1]))


def test_inconsistent_counts_are_refused(blob):
    header = wire.read_header(blob)
    with pytest.raises(FormatError, match="inconsistent counts"):
        wire.decode(patched(blob, 24, "<I", header.node_count - 2))
    with pytest.raises(FormatError, match="inconsistent counts"):
        wire.decode(patched(blob, 32, "<I", header.prim_count + 1))
    with pytest.raises(FormatError, match=r"count \d+ exceeds"):
        wire.decode(patched(blob, 24, "<I", 2**31))


def test_triangle_count_below_a_prim_index_is_refused(blob):
    with pytest.raises(FormatError, match="prim_index has values outside"):
        wire.decode(patched(blob, 36, "<I", 5))


def node_offset(blob: bytes, node: int, field_offset: int) -> int:
    header = wire.read_header(blob)
    layout = wire.section_layout(header.node_count, header.interior_count,
                                 header.prim_count, header.stats_length)
    return layout.nodes_offset + 32 * node + field_offset


def test_structural_damage_behind_a_valid_checksum_is_refused(blob):
    arrays, _ = wire.decode(blob)
    leaf = int(np.flatnonzero(arrays["left"] == -1)[0])
    with pytest.raises(FormatError, match="interior"):  # a leaf turned interior
        wire.decode(patched(blob, node_offset(blob, leaf, 28), "<i", 0))
    with pytest.raises(FormatError, match="children outside"):  # root as its own child
        wire.decode(patched(blob, node_offset(blob, 0, 24), "<i", 1))
    interior = np.flatnonzero(arrays["left"] != -1)
    thief, victim = int(interior[1]), int(interior[-1])  # thief < victim < victim's children
    with pytest.raises(FormatError, match="no parent"):  # two parents share children
        wire.decode(patched(blob, node_offset(blob, thief, 24), "<i",
                            int(arrays["right"][victim])))
    with pytest.raises(FormatError, match="primitive range"):
        wire.decode(patched(blob, node_offset(blob, leaf, 24), "<i", 10**6))
    with pytest.raises(FormatError, match="negative count"):
        wire.decode(patched(blob, node_offset(blob, leaf, 28), "<i", -1))


@pytest.mark.parametrize("version", [1, 2])
def test_the_tree_checks_refuse_overlapping_leaves_repeated_triangles_and_bad_boxes(version):
    """Damage only the whole-tree checks see (everything else about the blob is right, the
    checksum included): refused by decode and check_arrays with the checks, decoded as
    written without them, and refused by encode."""
    arrays = small_tree(seed=3, triangles=24, max_leaf_size=1)  # one slot per leaf
    blob = wire.encode(arrays, {"n": 1}, version=version)
    header = wire.read_header(blob)
    layout = wire.section_layout(header.node_count, header.interior_count, header.prim_count,
                                 header.stats_length, header.version)
    a, b = (int(n) for n in np.flatnonzero(arrays["left"] == -1)[:2])

    def field(node: int, offset: int) -> int:
        return layout.nodes_offset + 32 * node + offset

    damaged = [
        # leaf b takes leaf a's slot: the counts still add up, every range is in bounds
        ("do not tile prim_index", patched(blob, field(b, 24), "<i", int(arrays["first"][a]))),
        ("triangle .* more than once", patched(blob, layout.prim_index_offset + 4, "<i",
                                               int(arrays["prim_index"][0]))),
        ("box that is not finite", patched(blob, field(a, 4), "<f", float("inf"))),
        ("box that is not finite", patched(blob, field(a, 0), "<f", float("nan"))),
        ("box with min > max", patched(blob, field(a, 12), "<f",
                                       float(arrays["node_min"][a, 0]) - 1.0)),
    ]
    for message, data in damaged:
        with pytest.raises(FormatError, match=message):
            wire.decode(data)
        decoded, _ = wire.decode(data, check_tree=False)  # the CRC says: as written
        with pytest.raises(FormatError, match=message):
            wire.check_arrays(decoded, header.triangle_count)
        with pytest.raises(FormatError, match=message):
            wire.encode(decoded, {}, triangle_count=header.triangle_count)
    # a finite box wider than float32's range (its extent overflows) is still a box
    wide = {**arrays, "node_min": np.full_like(arrays["node_min"], -3e38),
            "node_max": np.full_like(arrays["node_max"], 3e38)}
    wire.check_arrays(wide, header.triangle_count)
    # prim_index far sparser than its triangles (T > 4M): the repeat is found by sorting
    wire.check_arrays(arrays, 10**6)
    repeated, _ = wire.decode(damaged[1][1], check_tree=False)
    with pytest.raises(FormatError, match="more than once"):
        wire.check_arrays(repeated, 10**6)
        assert wire.encode(decoded, {"n": 1}, triangle_count=header.triangle_count,
                           check_tree=False, version=version) == data


@pytest.mark.parametrize("version", [1, 2])
def test_bad_statistics_and_padding_behind_a_valid_checksum_are_refused(version):
    arrays = small_tree()
    blob = wire.encode(arrays, {"a": 1}, version=version)  # '{"a":1}' is 7 bytes
    header = wire.read_header(blob)
    start = wire.section_layout(header.node_count, header.interior_count, header.prim_count,
                                7, version).stats_offset
    assert blob[start : start + 7] == b'{"a":1}'
    not_object = with_checksum(blob[:start] + b"[1,2,3]" + blob[start + 7 :])
    with pytest.raises(FormatError, match="JSON object"):
        wire.decode(not_object)
    not_utf8 = with_checksum(blob[:start] + b'{"a":"\xff"}'[:7] + blob[start + 7 :])
    with pytest.raises(FormatError, match="UTF-8 JSON"):
        wire.decode(not_utf8)
    dirty_padding = with_checksum(blob[: start + 7] + b"\x01" + blob[start + 8 :])
    with pytest.raises(FormatError, match="padding"):
        wire.decode(dirty_padding)
    nine = wire.encode(arrays, {"a": 123}, version=version)  # '{"a":123}': NaN's length
    at = wire.section_layout(header.node_count, header.interior_count, header.prim_count,
                             9, version).stats_offset
    assert nine[at: at + 9] == b'{"a":123}'
    not_strict = with_checksum(nine[:at] + b'{"a":NaN}' + nine[at + 9:])  # Python reads it
    with pytest.raises(FormatError, match="NaN or Infinity"):
        wire.decode(not_strict)


#: Per-node damage to a tree's arrays and the error naming it (the writer's own checks).
NODE_DAMAGE = [
    (lambda a: a.update(right=np.where(a["left"] >= 0, a["left"] + 2, -1).astype(np.int32)),
     "siblings not adjacent"),
    (lambda a: a["count"].__setitem__(np.flatnonzero(a["left"] == -1)[0], 0), "count is < 1"),
    (lambda a: a["count"].__setitem__(0, 3), "interior but its count"),
    (lambda a: a["right"].__setitem__(np.flatnonzero(a["left"] == -1)[0], 4), "right != -1"),
]


@pytest.mark.parametrize(("change", "message"), [
    *NODE_DAMAGE,
    (lambda a: a.pop("first"), "missing array 'first'"),
    (lambda a: a.update(node_max=a["node_max"][:-1]), "shape"),
    (lambda a: a.update(prim_index=a["prim_index"].astype(np.float32)), "dtype"),
    (lambda a: a["prim_index"].__setitem__(0, -1), "prim_index has values outside"),
])
def test_encode_refuses_arrays_that_are_not_a_bvh2_tree(change, message):
    arrays = {name: value.copy() for name, value in small_tree().items()}
    change(arrays)
    with pytest.raises(FormatError, match=message):
        wire.encode(arrays, {})


@pytest.mark.parametrize("check_tree", [False, True])
@pytest.mark.parametrize(("change", "message"), [
    *NODE_DAMAGE,
    (lambda a: a.update({name: a[name][:-1] for name in wire.ARRAY_NAMES[:6]}),
     "not a binary tree"),
])
def test_the_writer_checks_before_its_first_byte(change, message, check_tree):
    """The constructor only lays the blob out (the service starts its answer right after
    it); the checks run when writing starts, before any byte is reported final."""
    arrays = {name: value.copy() for name, value in small_tree().items()}
    change(arrays)
    writer = wire.BlobWriter(arrays, None, check_tree=check_tree, chunk_nodes=3)
    ends: list[int] = []
    with pytest.raises(FormatError, match=message):
        writer.write_arrays(ends.append)
    assert ends == []
    with pytest.raises(FormatError, match=message):
        writer.check()


def test_encode_refuses_an_empty_tree():
    empty = {name: np.zeros((0, 3) if name.startswith("node_") else 0,
                            np.float32 if name.startswith("node_") else np.int32)
             for name in wire.ARRAY_NAMES}
    with pytest.raises(FormatError, match="at least one node"):
        wire.encode(empty, {})


# ---------------------------------------------------------------------------------------
# raw triangles and BVH files


def test_raw_triangles_are_little_endian_float32_36_bytes_each():
    triangles = random_triangles(5, seed=1).astype(np.float64)
    body = wire.triangles_to_bytes(triangles)
    assert len(body) == 5 * 36
    assert body[:4] == struct.pack("<f", np.float32(triangles[0, 0, 0]))
    np.testing.assert_array_equal(wire.triangles_from_bytes(body),
                                  triangles.astype(np.float32))
    with pytest.raises(FormatError, match="36 bytes"):
        wire.triangles_from_bytes(body[:-1])


def test_bvh_save_load_and_npz(tmp_path):
    arrays = small_tree(seed=11)
    bvh = BVH(arrays, {"sah_cost": 2.0}, triangle_count=45)
    path = tmp_path / "tree.clbvh"
    bvh.save(path)
    loaded = BVH.load(path)
    assert_identical(loaded.arrays(), arrays)
    assert loaded.stats == {"sah_cost": 2.0}
    assert loaded.triangle_count == 45
    assert loaded.node_count == len(arrays["left"])
    assert loaded.to_bytes() == path.read_bytes()
    assert f"nodes={loaded.node_count}" in repr(loaded)

    bvh.to_npz(tmp_path / "tree.npz")
    with np.load(tmp_path / "tree.npz") as npz:
        assert set(npz.files) == {*wire.ARRAY_NAMES, "stats"}
        assert_identical({name: npz[name] for name in wire.ARRAY_NAMES}, arrays)
        assert json.loads(str(npz["stats"])) == {"sah_cost": 2.0}


def test_bvh_load_refuses_a_damaged_file(tmp_path):
    path = tmp_path / "tree.clbvh"
    path.write_bytes(wire.encode(small_tree(), {})[:-10])
    with pytest.raises(FormatError, match="truncated"):
        BVH.load(path)


# ---------------------------------------------------------------------------------------
# the fast paths: one-buffer encode, decode without the tree walk, a precomputed checksum


@pytest.mark.parametrize(("seed", "triangles", "max_leaf_size"), [(0, 1, 1), (3, 50, 4),
                                                                  (4, 200, 8)])
def test_encode_buffer_is_encode_without_the_copy(seed, triangles, max_leaf_size):
    arrays = median_split_tree(random_triangles(triangles, seed), max_leaf_size)
    stats = {"abc": 1}  # 9 bytes of JSON: the nodes need padding
    blob = wire.encode(arrays, stats)
    buffer = wire.encode_buffer(arrays, stats)
    assert isinstance(buffer, memoryview) and buffer.readonly
    assert bytes(buffer) == blob
    # the padding is zero, whatever buffer the blob was written into
    header = wire.read_header(blob)
    layout = wire.section_layout(header.node_count, header.interior_count,
                                 header.prim_count, header.stats_length)
    assert not any(buffer[wire.HEADER_SIZE + 9: layout.nodes_offset])
    assert_identical(wire.decode(buffer)[0], arrays)


def test_decode_without_the_tree_walk_gives_the_same_arrays(blob):
    full, stats = wire.decode(blob)
    fast, fast_stats = wire.decode(blob, check_tree=False)
    assert_identical(fast, full)
    assert fast_stats == stats
    with_crc, _ = wire.decode(blob, checksum=zlib.crc32(blob[:-4]), check_tree=False)
    assert_identical(with_crc, full)


def test_a_precomputed_checksum_is_compared_not_trusted(blob):
    with pytest.raises(FormatError, match="checksum mismatch"):
        wire.decode(blob, checksum=zlib.crc32(blob[:-4]) ^ 1)
    damaged = bytearray(blob)
    damaged[200] ^= 1
    with pytest.raises(FormatError, match="checksum mismatch"):  # the stored one is wrong
        wire.decode(bytes(damaged), checksum=zlib.crc32(damaged[:-4]), check_tree=False)


def test_without_the_tree_walk_every_non_structural_rejection_remains(blob):
    """Magic, version, length, counts, checksum, padding and statistics are checked with
    ``check_tree=False`` too; only the walk over the tree is left out."""
    cases = [
        (b"PK\x03\x04" + blob[4:], "not a clbvh BVH blob"),
        (patched(blob, 8, "<H", 3), "version 3"),
        (blob[:-1], "truncated"),
        (blob + b"\0", "trailing bytes"),
        (blob[:-1] + bytes([blob[-1] ^ 1]), "checksum mismatch"),
        (patched(blob, 24, "<I", wire.read_header(blob).node_count - 2), "inconsistent counts"),
        (patched(blob, 12, "<I", 1), "reserved"),
    ]
    for data, message in cases:
        with pytest.raises(FormatError, match=message):
            wire.decode(data, check_tree=False)


def test_structural_damage_is_left_to_check_arrays_without_the_walk(blob):
    arrays, _ = wire.decode(blob)
    # the root's second child moved onto itself: a cycle a traversal would not leave
    cyclic = patched(blob, node_offset(blob, 0, 24), "<i", 1)
    with pytest.raises(FormatError, match="children outside"):
        wire.decode(cyclic)
    decoded, _ = wire.decode(cyclic, check_tree=False)  # the CRC says: as written
    with pytest.raises(FormatError, match="children outside"):
        wire.check_arrays(decoded, wire.read_header(cyclic).triangle_count)
    tree = BVH.from_bytes(cyclic, check_tree=False)
    assert not tree.tree_checked
    with pytest.raises(FormatError, match="children outside"):
        tree.intersect(np.zeros((1, 3)), np.ones((1, 3)), random_triangles(24, seed=7))
    # a leaf turned interior changes the interior count: refused even without the walk
    leaf = int(np.flatnonzero(arrays["left"] == -1)[0])
    with pytest.raises(FormatError, match="interior"):
        wire.decode(patched(blob, node_offset(blob, leaf, 28), "<i", 0), check_tree=False)


def test_check_arrays_accepts_every_valid_tree_and_the_decoder_marks_checked_trees(blob):
    for seed, triangles, leaf_size in [(0, 1, 1), (2, 17, 1), (4, 200, 8)]:
        for depth_first in (False, True):
            arrays = median_split_tree(random_triangles(triangles, seed), leaf_size,
                                       depth_first)
            wire.check_arrays(arrays, triangles)
            shifted = {**arrays, "prim_index": arrays["prim_index"] + 1}
            with pytest.raises(FormatError, match="prim_index has values outside"):
                wire.check_arrays(shifted, triangles)
    assert BVH.from_bytes(blob).tree_checked
    unchecked = BVH.from_bytes(blob, check_tree=False)
    assert unchecked.check() is unchecked and unchecked.tree_checked


def test_a_large_answer_gets_its_links_on_the_way_with_the_defaults():
    """Through the client's BlobSink, with the default MIN_NODES and STEP_NODES: a tree of
    more than MIN_NODES nodes has its links derived while it arrives, the same arrays."""
    from clbvh.client._base import BlobSink

    arrays = median_split_tree(random_triangles(40_000, 9), 1)
    assert arrays["left"].shape[0] >= wire.LinkDecoder.MIN_NODES
    blob = wire.encode(arrays, {"n": 1})
    for length in (len(blob), None):  # with a Content-Length, and streamed
        sink = BlobSink(length)
        for start in range(0, len(blob), 1 << 20):
            sink.write(blob[start: start + (1 << 20)])
        assert sink.links is not None and sink.links.complete
        decoded, _ = wire.decode(sink.result(), check_tree=False, checksum=sink.crc,
                                 links=sink.links)
        assert decoded["first"] is sink.links.first
        assert_identical(decoded, arrays)
