"""What the client and the service agree on by name: media types, the seven node arrays,
the raw triangle record. Plain constants with no imports, so any layer can use them."""

#: A bvh2 blob (docs/FORMAT.md): HTTP ``Content-Type`` of a build answer, ``Accept``.
BVH_MEDIA_TYPE = "application/x-clbvh-bvh"
#: A two-level container of blobs (docs/FORMAT.md, layout "inst").
INSTANCED_MEDIA_TYPE = "application/x-clbvh-instanced"
#: Raw triangles (request bodies): little-endian float32, T×3×3, no header.
TRIANGLES_MEDIA_TYPE = "application/x-clbvh-triangles"
#: Bytes per raw triangle: 3 vertices × 3 float32 coordinates.
RAW_TRIANGLE_BYTES = 36

#: The engine's seven node arrays (``BuildResult``), in wire order.
ARRAY_NAMES = ("node_min", "node_max", "left", "right", "first", "count", "prim_index")
