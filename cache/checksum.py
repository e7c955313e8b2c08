"""CRC-32C, the cache's one checksum (per frame chunk, shard index, shard object, index file).

Computed with the ``crc32c`` package: the CPU's CRC instruction over three interleaved streams, ~2x
``google_crc32c`` per core (11.7 vs 5.2 GB/s on one AVX-512 Xeon core; docs/benchmarks.md "Chunk checksums"),
and it releases the GIL for buffers over 32 KiB, so a check can overlap a read in another thread. It is the
same polynomial (Castagnoli) as zarr's ``crc32c`` codec, which stays the writer of record for zarr's path.
"""

from __future__ import annotations

from crc32c import crc32c as _crc32c


def crc32c(data: bytes | bytearray | memoryview, value: int = 0) -> int:
    """CRC-32C of ``data``, continuing from ``value`` (the CRC of what came before; 0 for none)."""
    return _crc32c(data, value) & 0xFFFFFFFF


def crc32c_hex(crc: int) -> str:
    """The 8 hex digits a checksum is recorded as (manifests, shard records)."""
    return f"{crc & 0xFFFFFFFF:08x}"
