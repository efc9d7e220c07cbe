"""replay.io.mcap.crc: the CRC-32 the MCAP readers and writers use is zlib's, value for value."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from replay.io.mcap import crc as C


@pytest.mark.parametrize("n", [0, 1, 7, 4096, 1 << 20])
def test_crc32_equals_zlib(n: int) -> None:
    data = np.random.default_rng(n).integers(0, 256, n, dtype=np.uint8).tobytes()
    assert C.crc32(data) == zlib.crc32(data)
    assert C.crc32(data, 0xDEADBEEF) == zlib.crc32(data, 0xDEADBEEF)  # a running CRC, as the data section's
    assert C.crc32(memoryview(data)[n // 3 :]) == zlib.crc32(data[n // 3 :])
    half = n // 2
    assert C.crc32(data[half:], C.crc32(data[:half])) == zlib.crc32(data)


def test_crc32_is_isal_when_installed() -> None:
    isal_zlib = pytest.importorskip("isal.isal_zlib")
    assert C.crc32 is isal_zlib.crc32
