"""The clbvh wire format: one self-checking binary blob per BVH (docs/FORMAT.md, which is
the specification; this package is its reference implementation).

Why a custom format rather than ``.npz``: the service streams it, the client decodes it with
``np.frombuffer`` views (no copy of the node records or the primitive index, so a 2M-node
tree decodes in milliseconds), and every field is little-endian and fixed so that non-Python
readers can map it directly.

======================  ===================================================================
module                  concern
======================  ===================================================================
``layout``              constants, header/trailer structs, ``NODE_DTYPE``, section offsets
``checks``              checks shared by writer and reader (structure, checksum, padding)
``statistics``          the statistics section (strict JSON)
``writer``              ``encode``, ``encode_buffer``, the streaming ``BlobWriter``
``header``              reading and checking a blob's header and trailer
``links``               ``LinkDecoder``: a tree's links derived while its blob arrives
``reader``              ``decode``
``container``           two-level containers (layout "inst"): ``encode_instanced`` …
``raw``                 raw triangles (request bodies)
======================  ===================================================================

Media types and array names are in ``clbvh.client.protocol``; the host buffers the blobs
are written into in ``clbvh.client.memory``.
"""

from ..memory import host_array as new_array
from ..memory import host_buffer as new_buffer
from ..memory import row_items
from ..protocol import (
    ARRAY_NAMES,
    BVH_MEDIA_TYPE,
    INSTANCED_MEDIA_TYPE,
    RAW_TRIANGLE_BYTES,
    TRIANGLES_MEDIA_TYPE,
)
from .checks import check_arrays
from .container import (
    INSTANCE_DTYPE,
    DecodedInstanced,
    DecodedTree,
    InstancedLayout,
    decode_instanced,
    encode_instanced,
    instanced_layout,
)
from .header import (
    decode_triangle_count,
    expected_length,
    peek_layout,
    read_header,
)
from .layout import (
    ALIGNMENT,
    BYTE_ORDER_MARK,
    CHECKSUM_SIZE,
    FORMAT_VERSION,
    HEADER_SIZE,
    LAYOUT_BVH2,
    LAYOUT_INSTANCED,
    MAGIC,
    NODE_DTYPE,
    READ_VERSIONS,
    TRAILER_SIZE,
    Header,
    SectionLayout,
    section_layout,
)
from .links import LinkDecoder
from .raw import triangles_from_bytes, triangles_to_bytes
from .reader import decode
from .statistics import encode_stats
from .writer import BlobWriter, encode, encode_buffer

__all__ = [
    "ALIGNMENT", "ARRAY_NAMES", "BVH_MEDIA_TYPE", "BYTE_ORDER_MARK", "CHECKSUM_SIZE",
    "FORMAT_VERSION", "HEADER_SIZE", "INSTANCED_MEDIA_TYPE", "INSTANCE_DTYPE", "LAYOUT_BVH2",
    "LAYOUT_INSTANCED", "MAGIC", "NODE_DTYPE", "RAW_TRIANGLE_BYTES", "READ_VERSIONS",
    "TRAILER_SIZE", "TRIANGLES_MEDIA_TYPE", "BlobWriter", "DecodedInstanced", "DecodedTree",
    "Header", "InstancedLayout", "LinkDecoder", "SectionLayout", "check_arrays", "decode",
    "decode_instanced", "decode_triangle_count", "encode", "encode_buffer",
    "encode_instanced", "encode_stats", "expected_length", "instanced_layout", "new_array",
    "new_buffer", "peek_layout", "read_header", "row_items", "section_layout",
    "triangles_from_bytes", "triangles_to_bytes",
]
