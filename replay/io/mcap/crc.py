"""The CRC-32 of MCAP's records (zlib's polynomial), by ISA-L where the ``isal`` package is installed.

Every chunk of a log is CRC-checked when read and again when copied, and the writers CRC their own chunks: zlib's
``crc32`` does about 2.8 GB/s here, ISA-L's (``isal.isal_zlib.crc32``, same function, same values) about 18 GB/s
(``benchmarks/bench_mcap.py`` and ``docs/performance.md``). Without ``isal`` (the ``fast`` extra) zlib's is used.
"""

from __future__ import annotations

import zlib

try:
    from isal.isal_zlib import crc32 as _isal_crc32
except ImportError:  # the ``fast`` extra is not installed
    _isal_crc32 = None

crc32 = _isal_crc32 if _isal_crc32 is not None else zlib.crc32
"""``crc32(data, value=0)``: as :func:`zlib.crc32`."""

__all__ = ["crc32"]
