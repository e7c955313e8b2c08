"""Coalesced range reads of frame-sharded arrays on object storage.

zarr-python 3.1's sharding codec reads a partial shard with one request for the shard index and then one
request per inner chunk, awaited one after another: a sample's 4 frames from S3 cost 5 sequential round
trips per array. In this format a frame is one inner chunk and zarr stores a shard's chunks in frame order,
so a contiguous run of frames is one contiguous byte range of its shard object (docs/design.md "Shards").
``FrameRangeReader`` reads each run (split at shard boundaries) with **one** ranged GET, issues all of a
batch's GETs concurrently (fsspec ``cat_ranges``), and keeps the decoded shard indexes (16 bytes per frame)
for the life of the reader: a finished store never changes.

It handles exactly the codecs this format writes (``sharding_indexed`` with chunks of one frame, index at
the end as little-endian uint64 (offset, nbytes) pairs + CRC-32C; inner ``bytes`` [+ ``zstd``]); for any
other array metadata ``FrameRangeReader.supports`` is False and the reader slices through zarr instead.
"""

from __future__ import annotations

from typing import Any

import google_crc32c
import numpy as np

from cache.errors import CacheError
from cache.location import CacheLocation

_EMPTY = np.uint64(2**64 - 1)  # index entry of a chunk that is not stored


def _codec_plan(metadata: dict[str, Any], frames_per_shard: int) -> dict[str, Any] | None:
    """What the reader needs from an array's zarr.json, or None if it is not the layout it handles."""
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
    idx = cfg.get("index_codecs", [])
    if [c.get("name") for c in idx] != ["bytes", "crc32c"] or \
            idx[0].get("configuration", {}).get("endian", "little") != "little":
        return None
    inner = cfg.get("codecs", [])
    names = [c.get("name") for c in inner]
    if names not in (["bytes"], ["bytes", "zstd"]):
        return None
    endian = inner[0].get("configuration", {}).get("endian", "little")
    dtype = np.dtype(metadata["data_type"]).newbyteorder("<" if endian == "little" else ">")
    fill = metadata.get("fill_value")
    return {"chunk_shape": tuple(chunk[1:]), "dtype": dtype, "zstd": names[-1] == "zstd",
            "fill": np.nan if fill in ("NaN", None) and dtype.kind == "f" else (fill or 0)}


class FrameRangeReader:
    """Frames ``[a, b)`` of one frame-sharded array of a remote store, one ranged GET per run and shard."""

    def __init__(self, location: CacheLocation, name: str, metadata: dict[str, Any], num_frames: int,
                 frames_per_shard: int):
        self.location, self.name = location, name
        self.F, self.P = num_frames, frames_per_shard
        self.plan = _codec_plan(metadata, frames_per_shard)
        self.index: dict[int, np.ndarray | None] = {}  # shard -> (P, 2) uint64 (offset, nbytes); None: absent
        self.requests = 0  # ranged GETs issued (index + data), for tests and benchmarks

    @property
    def supports(self) -> bool:
        return self.plan is not None

    def _key(self, shard: int) -> str:
        tail = "/".join(["0"] * len(self.plan["chunk_shape"]))
        return self.location.key(f"{self.name}/c/{shard}/{tail}")

    def _fetch(self, keys: list[str], starts: list[int], ends: list[int | None]) -> list[bytes | None]:
        if not keys:
            return []
        self.requests += len(keys)
        got = self.location.fs.cat_ranges(keys, starts, ends, on_error="return")
        out = []
        for key, g in zip(keys, got):
            if isinstance(g, FileNotFoundError):
                out.append(None)
            elif isinstance(g, BaseException):
                raise CacheError(f"cannot read ({type(g).__name__}: {g})", path=f"{self.location.protocol}://{key}")
            else:
                out.append(g)
        return out

    def _load_indexes(self, shards: list[int]) -> None:
        need = [k for k in sorted(set(shards)) if k not in self.index]
        n = self.P * 16 + 4
        got = self._fetch([self._key(k) for k in need], [-n] * len(need), [None] * len(need))
        for k, data in zip(need, got):
            if data is None:
                self.index[k] = None
                continue
            if len(data) != n:
                raise CacheError(f"shard {k} object is shorter than its index", path=self._key(k))
            body, crc = data[:-4], int.from_bytes(data[-4:], "little")
            if google_crc32c.value(body) != crc:
                raise CacheError(f"shard {k}: shard index checksum mismatch (corrupted object)", path=self._key(k))
            self.index[k] = np.frombuffer(body, "<u8").reshape(self.P, 2)

    def read(self, runs: list[tuple[int, int]]) -> list[np.ndarray]:
        """One array ``(b - a, *chunk_shape)`` per run ``(a, b)``."""
        plan = self.plan
        segments = []  # (run, shard, a, b)
        for r, (a, b) in enumerate(runs):
            s = a
            while s < b:
                k = s // self.P
                e = min(b, (k + 1) * self.P)
                segments.append((r, k, s, e))
                s = e
        self._load_indexes([k for _, k, _, _ in segments])
        keys, starts, ends, spans = [], [], [], []
        for r, k, a, b in segments:
            idx = self.index[k]
            if idx is None:
                spans.append(None)
                continue
            ent = idx[a - k * self.P : b - k * self.P]  # (n, 2)
            present = ent[:, 0] != _EMPTY
            if not present.any():
                spans.append(None)
                continue
            lo = int(ent[present, 0].min())
            hi = int((ent[present, 0] + ent[present, 1]).max())
            keys.append(self._key(k))
            starts.append(lo)
            ends.append(hi)
            spans.append((len(keys) - 1, lo))
        blobs = self._fetch(keys, starts, ends)
        out = [np.empty((b - a, *plan["chunk_shape"]), plan["dtype"].newbyteorder("=")) for a, b in runs]
        if plan["zstd"]:
            from numcodecs import Zstd

            zstd = Zstd()
        for (r, k, a, b), span in zip(segments, spans):
            dst = out[r][a - runs[r][0] : b - runs[r][0]]
            if span is None or blobs[span[0]] is None:
                dst[...] = plan["fill"]
                continue
            blob, lo = blobs[span[0]], span[1]
            ent = self.index[k][a - k * self.P : b - k * self.P]
            for j, (off, nbytes) in enumerate(ent):
                if off == _EMPTY:
                    dst[j] = plan["fill"]
                    continue
                raw = memoryview(blob)[int(off) - lo : int(off) - lo + int(nbytes)]
                if plan["zstd"]:
                    raw = zstd.decode(raw)
                dst[j] = np.frombuffer(raw, plan["dtype"]).reshape(plan["chunk_shape"])
        return out
