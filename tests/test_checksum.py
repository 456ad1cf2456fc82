"""The wire format's CRC-32 (clbvh.client.checksum) against zlib's, the reference."""

from __future__ import annotations

import importlib.util
import zlib

import numpy as np
import pytest
from clbvh.client import checksum


@pytest.mark.parametrize("size", [0, 1, 3, 15, 16, 17, 4095, 65536 + 7, (3 << 20) + 5])
def test_crc32_equals_zlib(size: int) -> None:
    data = np.random.default_rng(size).integers(0, 256, size, dtype=np.uint8).tobytes()
    assert checksum.crc32(data) == zlib.crc32(data)
    assert checksum.crc32(memoryview(data)) == zlib.crc32(data)


def test_crc32_continues_from_a_value() -> None:
    """Blobs are checksummed range by range as they are written and received."""
    data = np.random.default_rng(1).integers(0, 256, 1 << 20, dtype=np.uint8).tobytes()
    value = 0
    for start in range(0, len(data), 100_003):
        value = checksum.crc32(memoryview(data)[start:start + 100_003], value)
    assert value == zlib.crc32(data)
    assert checksum.crc32(b"abc", 12345) == zlib.crc32(b"abc", 12345)


def test_the_service_install_uses_isal() -> None:
    """``isal`` is a service dependency; with it installed the fast CRC must be the one in
    use (a failed import would silently fall back to zlib, 3x slower)."""
    installed = importlib.util.find_spec("isal") is not None
    assert installed, "isal is in the service extra: the test environment must have it"
    assert checksum.IMPLEMENTATION == "isal"
