"""Shard objects of the shard-owned arrays: the zarr array an ArraySpec defines (its codecs), a shard's stored
bytes encoded from its frames and decoded back, the CRC-32C of the bytes, and the test that features are finite.

Shared by the writer (cache.shard_writer), store creation (cache.create) and verify (which decodes the very
bytes it checksummed).
"""

from __future__ import annotations

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec
from zarr.core.buffer import default_buffer_prototype
from zarr.storage import MemoryStore

from cache import schema
from cache.checksum import crc32c, crc32c_hex
from cache.errors import CacheLayoutError


def create_array(group: zarr.Group, spec: schema.ArraySpec) -> zarr.Array:
    """Array ``spec`` in ``group``: the codecs and chunking every store, encoder and decoder of its shards use."""
    if spec.compressor != "none" and spec.zstd_level is None:
        raise CacheLayoutError(f"array {spec.name!r} is zstd-compressed but has no zstd level")
    compressors: list = [] if spec.compressor == "none" or spec.zstd_level is None else [ZstdCodec(level=spec.zstd_level)]
    if spec.checksum:
        # Last: the CRC-32C covers the bytes as stored. For a sharded array these are the inner chunks' codecs,
        # so every frame has its own checksum and a read of a few frames checks just those.
        compressors.append(Crc32cCodec())
    return group.create_array(
        spec.name,
        shape=spec.shape,
        dtype=spec.dtype,
        chunks=spec.chunks,
        shards=spec.shards,
        compressors=compressors or None,
        fill_value=spec.fill_value,
        dimension_names=spec.dimension_names,
        config={"write_empty_chunks": True},  # (runtime only; CacheWriter sets it again when it opens)
    )


def finite_frames(features: np.ndarray, block: int = 1 << 16) -> np.ndarray:
    """(n,) bool: frame i of ``features`` (n, ...) has no NaN/inf. float16 via the exponent bits (an all-ones
    exponent is inf or NaN), ~3x faster than np.isfinite, which converts every value; tested ``block``
    values at a time into two reused scratch arrays that stay in cache (whole-frame temporaries would
    be 2-3x the frame's size and go through main memory)."""
    n = len(features)
    if features.dtype != np.float16:
        return np.isfinite(features.reshape(n, -1)).all(axis=1)
    bits = np.ascontiguousarray(features).view(np.uint16).reshape(n, -1)
    out = np.ones(n, bool)
    exp, hit = np.empty(block, np.uint16), np.empty(block, bool)
    for i in range(n):
        row = bits[i]
        for s in range(0, row.size, block):
            c = row[s : s + block]
            e, h = exp[: c.size], hit[: c.size]
            np.bitwise_and(c, 0x7C00, out=e)
            np.equal(e, 0x7C00, out=h)
            if h.any():
                out[i] = False
                break
    return out


def encode_shard(specs: dict[str, schema.ArraySpec], shard: int, start: int, stop: int,
                 data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The stored bytes of shard ``[start, stop)`` of each shard-owned array, encoded by zarr with the store's
    own array definitions in an in-memory store: ``{array name: uint8 array of the shard object}``.

    One assignment per array into an empty store: no read-modify-write of an old object (zarr 3.1.6 merges
    a sharded write into an existing shard object even when it covers it whole), and the bytes depend only
    on the data."""
    mem: dict = {}
    group = zarr.open_group(store=MemoryStore(store_dict=mem), mode="w", zarr_format=3)
    out = {}
    for name, arr in data.items():
        spec = specs[name]
        z = create_array(group, spec).with_config({"write_empty_chunks": True})
        z[start:stop] = arr
        key = schema.shard_chunk_key(spec, shard)
        out[name] = mem[key].as_numpy_array().view(np.uint8).reshape(-1)
    return out


def decode_shard(spec: schema.ArraySpec, shard: int, start: int, stop: int, data: bytes) -> np.ndarray:
    """Frames ``[start, stop)`` of a shard-owned array decoded from its stored shard object ``data`` (the
    inverse of the writer's encoding; verify decodes the very bytes it checksummed, reading each object once)."""
    mem: dict = {}
    group = zarr.open_group(store=MemoryStore(store_dict=mem), mode="w", zarr_format=3)
    z = create_array(group, spec)
    mem[schema.shard_chunk_key(spec, shard)] = default_buffer_prototype().buffer.from_bytes(data)
    return np.asarray(z[start:stop])


def crc32c_buffers(buffers: list) -> str:
    """CRC-32C of the concatenation of ``buffers`` (the object as stored) as 8 hex digits."""
    crc = 0
    for b in buffers:
        crc = crc32c(memoryview(b).cast("B"), crc)
    return crc32c_hex(crc)
