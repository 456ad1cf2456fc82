"""CRC-32 of the wire format (docs/FORMAT.md): zlib's polynomial and values, computed by
ISA-L when it is installed.

Every blob's bytes pass through a CRC twice, in the writer and in the reader: 60 MB for a
1M-triangle tree. zlib 1.2's ``crc32`` does ~3.4 GB/s here (17.7 ms for 60 MB); ISA-L's
(the ``isal`` package, folded CLMUL) does ~11 GB/s (5.4 ms), the same values. The service
installs ``isal`` (the ``service`` extra); a client alone uses it when present
(``pip install 'clbvh[fast]'``) and zlib otherwise. Both release the GIL on large buffers.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable

_Crc32 = Callable[..., int]


def _fastest() -> tuple[_Crc32, str]:
    try:
        from isal import isal_zlib
    except ImportError:  # optional: zlib gives the same values, ~3x slower
        return zlib.crc32, "zlib"
    return isal_zlib.crc32, "isal"


_crc32, IMPLEMENTATION = _fastest()
"""``"isal"`` or ``"zlib"``: which library computes :func:`crc32`."""


def crc32(data: bytes | bytearray | memoryview, value: int = 0) -> int:
    """``zlib.crc32(data, value)``: the CRC-32 of ``data`` continuing from ``value``."""
    return _crc32(data, value)
