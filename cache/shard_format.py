"""The shard objects of the shard-owned arrays: their bytes, for the writer and the readers alike.

* The zarr array an ArraySpec defines (``create_array``: its codecs and chunking) and a shard object encoded
  and decoded by zarr itself with those definitions (``encode_shard``, ``decode_shard``: the arrays other
  than images and features, and verify's decoding of the very bytes it checksummed).
* The layout of a **frame-sharded** array's shard object (images, features: one inner chunk per frame;
  docs/design.md "Shards"): the frames' chunks back to back in frame order, each (``bytes`` [+ ``zstd``])
  followed by its CRC-32C when the inner codecs end with ``crc32c`` (``CRC_NBYTES``, ``crc32c_trailer``), then
  the index: one little-endian uint64 (offset, nbytes) pair per frame (``EMPTY_ENTRY`` for a chunk not
  stored) and the CRC-32C of those pairs (``encode_shard_index``, ``parse_shard_index``). ``frame_codec``
  reads what of an array's zarr.json this layout depends on (a ``FrameCodec``; None for any other layout,
  which then goes through zarr); ``frame_shard_buffers`` lays out a shard object from its frames, the bytes
  zarr-python writes, without copying uncompressed frames.
* The CRC-32C of a whole stored object (``crc32c_buffers``: done markers, verify) and the test that features
  are finite (``finite_frames``: the writer's and verify's).

Used by the writer (cache.shard_writer), store creation (cache.create), the frame readers (cache.frame_reads)
and verify.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec
from zarr.core.buffer import default_buffer_prototype
from zarr.storage import MemoryStore

from cache import schema
from cache.checksum import crc32c, crc32c_hex
from cache.errors import CacheDamagedError, CacheLayoutError

EMPTY_ENTRY = np.uint64(2**64 - 1)  # the (offset, nbytes) values of a chunk that is not stored
CRC_NBYTES = 4  # the crc32c codec's trailer: little-endian uint32


# -- zarr's own arrays and shard objects ---------------------------------------------------------------------
def create_array(group: zarr.Group, spec: schema.ArraySpec) -> zarr.Array:
    """Array ``spec`` in ``group``: the codecs and chunking every store, encoder and decoder of its shards use."""
    if spec.compressor != "none" and spec.zstd_level is None:
        raise CacheLayoutError(f"array {spec.name!r} is zstd-compressed but has no zstd level")
    compressors: list = ([] if spec.compressor == "none" or spec.zstd_level is None
                         else [ZstdCodec(level=spec.zstd_level)])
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


# -- checksums -----------------------------------------------------------------------------------------------
def crc32c_buffers(buffers: list) -> str:
    """CRC-32C of the concatenation of ``buffers`` (the object as stored) as 8 hex digits."""
    crc = 0
    for b in buffers:
        crc = crc32c(memoryview(b).cast("B"), crc)
    return crc32c_hex(crc)


def crc32c_trailer(data: memoryview | bytes) -> bytes:
    """The 4 bytes zarr's ``crc32c`` codec appends to ``data``."""
    return crc32c(data).to_bytes(CRC_NBYTES, "little")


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


# -- the shard index -----------------------------------------------------------------------------------------
def shard_index_nbytes(frames_per_shard: int) -> int:
    """Size of the index at the end of a shard object: (offset, nbytes) uint64 pairs + CRC-32C."""
    return frames_per_shard * 16 + CRC_NBYTES


def parse_shard_index(data: bytes, frames_per_shard: int, shard: int, where: str) -> np.ndarray:
    """The (P, 2) uint64 (offset, nbytes) table of a shard from its index bytes, checksum checked."""
    if len(data) != shard_index_nbytes(frames_per_shard):
        raise CacheDamagedError("the shard object is shorter than its index", path=where, shard=shard)
    body, crc = data[:-CRC_NBYTES], int.from_bytes(data[-CRC_NBYTES:], "little")
    if crc32c(body) != crc:
        raise CacheDamagedError("shard index checksum mismatch (corrupted object)", path=where, shard=shard)
    return np.frombuffer(body, "<u8").reshape(frames_per_shard, 2)


def encode_shard_index(entries: np.ndarray) -> bytes:
    """The index bytes of a shard object from its (P, 2) (offset, nbytes) table: little-endian uint64 pairs
    followed by their CRC-32C (the ``bytes`` + ``crc32c`` index codecs)."""
    body = np.ascontiguousarray(entries, "<u8").tobytes()
    return body + crc32c_trailer(body)


# -- frame-sharded arrays ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FrameCodec:
    """What the frame layout depends on in a frame-sharded array's zarr.json (``frame_codec``)."""

    chunk_shape: tuple[int, ...]  # one frame: the array's shape without its frame axis
    dtype: np.dtype  # with the byte order the ``bytes`` codec stores
    zstd: bool  # inner chunks zstd-compressed
    zstd_level: int  # (the zstd codec's configuration; 0 without it)
    zstd_checksum: bool
    crc: bool  # each inner chunk followed by its CRC-32C (the ``crc32c`` codec, schema version 2 on)

    @property
    def frame_nbytes(self) -> int:
        """Bytes of one decoded frame."""
        return int(np.prod(self.chunk_shape)) * self.dtype.itemsize


def frame_codec(metadata: dict[str, Any], frames_per_shard: int) -> FrameCodec | None:
    """The FrameCodec of an array from its zarr.json ``metadata``, or None if it is not the layout this module
    lays out and the frame readers read (``sharding_indexed`` with chunks of one frame and ``frames_per_shard``
    frames per shard, the index at the end as ``bytes`` little-endian + ``crc32c``, inner ``bytes`` [+ ``zstd``]
    [+ ``crc32c``], default chunk keys with ``/``)."""
    codecs = metadata.get("codecs") or []
    if len(codecs) != 1 or codecs[0].get("name") != "sharding_indexed":
        return None
    cfg = codecs[0].get("configuration", {})
    chunk = list(cfg.get("chunk_shape", []))
    shard = list(metadata.get("chunk_grid", {}).get("configuration", {}).get("chunk_shape", []))
    if not chunk or chunk[0] != 1 or chunk[1:] != shard[1:] or shard[0] != frames_per_shard:
        return None
    if cfg.get("index_location", "end") != "end":
        return None
    cke = metadata.get("chunk_key_encoding", {"name": "default"})
    if cke.get("name") != "default" or cke.get("configuration", {}).get("separator", "/") != "/":
        return None
    idx = cfg.get("index_codecs", [])
    if [c.get("name") for c in idx] != ["bytes", "crc32c"] or \
            idx[0].get("configuration", {}).get("endian", "little") != "little":
        return None
    inner = cfg.get("codecs", [])
    names = [c.get("name") for c in inner]
    crc = names[-1:] == ["crc32c"]
    if (names[:-1] if crc else names) not in (["bytes"], ["bytes", "zstd"]):
        return None
    endian = inner[0].get("configuration", {}).get("endian", "little")
    dtype = np.dtype(metadata["data_type"]).newbyteorder("<" if endian == "little" else ">")
    zcfg: dict[str, Any] = next((c.get("configuration", {}) for c in inner if c.get("name") == "zstd"), {})
    return FrameCodec(chunk_shape=tuple(chunk[1:]), dtype=dtype, zstd="zstd" in names,
                      zstd_level=int(zcfg.get("level", 0)), zstd_checksum=bool(zcfg.get("checksum", False)), crc=crc)


def frame_shard_buffers(metadata: dict[str, Any], frames_per_shard: int, frames: np.ndarray) -> list[memoryview] | None:
    """The stored object of one shard of a frame-sharded array as a list of buffers to write back to back:
    one per frame (``frames[j]``'s bytes, zstd-compressed when the array's codecs say so, followed by their
    CRC-32C when they end with ``crc32c``) then the index.

    ``frames`` (n, *chunk_shape), n <= P, holds the shard's frames that lie inside the array (a last shard
    may be partial: its missing frames get empty index entries). The bytes are the ones zarr-python writes
    for one whole-shard assignment with ``write_empty_chunks`` (frames in order, index at the end; a test
    holds the two equal), but uncompressed frames are not copied: each buffer is a view of ``frames``.
    None if the array's metadata is not the layout this handles (the caller then encodes with zarr)."""
    codec = frame_codec(metadata, frames_per_shard)
    if codec is None or frames.shape[1:] != codec.chunk_shape or len(frames) > frames_per_shard:
        return None
    frames = np.ascontiguousarray(frames, codec.dtype)
    if codec.zstd:
        from numcodecs import Zstd

        zstd = Zstd(level=codec.zstd_level, checksum=codec.zstd_checksum)
        chunks = [memoryview(zstd.encode(f)) for f in frames]
    else:
        chunks = [memoryview(f).cast("B") for f in frames]
    entries = np.full((frames_per_shard, 2), EMPTY_ENTRY, np.uint64)
    offset = 0
    bufs: list[memoryview] = []
    for j, b in enumerate(chunks):
        stored = b.nbytes + (CRC_NBYTES if codec.crc else 0)
        entries[j] = offset, stored
        offset += stored
        bufs += [b, memoryview(crc32c_trailer(b))] if codec.crc else [b]
    return bufs + [memoryview(encode_shard_index(entries))]
