"""Reading frames of the frame-sharded arrays (images, features) straight from their shard objects: the
readers behind ``CacheReader`` (cache.reader) for the layout cache.shard_format describes.

``LocalFrameReader`` (a local store) reads a batch's runs of frames with ``os.preadv`` straight into the
caller's batch array, at byte ranges taken from the shard index (page cache first, the rest announced to the
kernel before it is read).

``FrameRangeReader`` (object storage): zarr-python 3.1's sharding codec reads a partial shard with one request
for the shard index and then one request per inner chunk, awaited one after another: a sample's 4 frames from
S3 cost 5 sequential round trips per array. In this format a frame is one inner chunk and zarr stores a
shard's chunks in frame order, so a contiguous run of frames is one contiguous byte range of its shard object
(docs/design.md "Shards"). ``FrameRangeReader`` reads each run (split at shard boundaries) with **one** ranged
GET, issues all of a batch's GETs concurrently (fsspec ``cat_ranges``), and keeps the decoded shard indexes
(16 bytes per frame) for the life of the reader: a finished store never changes.

Both handle exactly the codecs this format writes (cache.shard_format.frame_codec); for any other array
metadata ``supports`` is False and CacheReader slices through zarr instead.

With the inner ``crc32c`` codec (schema version 2) every frame's chunk ends with the CRC-32C of its stored
bytes; both readers check it for each chunk they read (``cache.checksum``: the CPU's CRC instruction) and raise
CacheDamagedError naming the array, shard and frame. A shard object missing from a finished store, or one
whose index has no chunk for a frame, is damage too: never the fill value (black images, NaN features).
"""

from __future__ import annotations

import errno
import os
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from cache._io import IOV_MAX
from cache.checksum import crc32c
from cache.errors import CacheDamagedError, CacheStorageError
from cache.location import CacheLocation
from cache.shard_format import CRC_NBYTES, EMPTY_ENTRY, FrameCodec, frame_codec, parse_shard_index, shard_index_nbytes


def check_chunk_crc(body: memoryview | bytes, trailer: memoryview | bytes, *, store: str, array: str,
                    shard: int, frame: int, key: str) -> None:
    """Raise CacheDamagedError unless ``trailer`` is the CRC-32C of ``body`` (one frame's stored chunk)."""
    got = crc32c(body)
    want = int.from_bytes(bytes(trailer), "little")
    if got != want:
        raise CacheDamagedError("chunk checksum mismatch", path=store, array=array, shard=shard, frame=frame,
                                file=key, expected=f"crc32c {want:08x}", actual=f"crc32c {got:08x}")


def missing_shard(store: str, array: str, shard: int, key: str, frames: list[int]) -> CacheDamagedError:
    """The error for a shard object that is not in a finished store (zarr would hand out its fill value)."""
    return CacheDamagedError(f"shard object is missing (frames {frames[0]}-{frames[-1]} read)", path=store,
                             array=array, shard=shard, frame=frames[0], file=key)


def missing_chunk(store: str, array: str, shard: int, key: str, frame: int) -> CacheDamagedError:
    return CacheDamagedError("the shard index has no chunk for this frame", path=store, array=array, shard=shard,
                             frame=frame, file=key)


def zstd_content_size(frame: memoryview | bytes) -> int | None:
    """The decompressed size a zstd frame's header declares (RFC 8878 §3.1.1.1), or None when the header
    declares none or is not a zstd frame header."""
    b = bytes(frame[:18])
    if len(b) < 6 or b[:4] != b"\x28\xb5\x2f\xfd":
        return None
    fhd = b[4]
    fcs_flag, single_segment, dict_flag = fhd >> 6, (fhd >> 5) & 1, fhd & 3
    pos = 5 + (0 if single_segment else 1) + (0, 1, 2, 4)[dict_flag]
    width = (1 if single_segment else 0, 2, 4, 8)[fcs_flag]
    if width == 0 or len(b) < pos + width:
        return None
    size = int.from_bytes(b[pos : pos + width], "little")
    return size + 256 if width == 2 else size


def shard_segments(runs: list[tuple[int, int]], frames_per_shard: int):
    """(shard, a, b) pieces of the frame runs ``[a, b)`` split at shard boundaries, in order."""
    for a, b in runs:
        s = a
        while s < b:
            k = s // frames_per_shard
            e = min(b, (k + 1) * frames_per_shard)
            yield k, s, e
            s = e


def _supported(codec: FrameCodec | None, name: str) -> FrameCodec:
    """``codec`` of a reader whose ``supports`` is true; reading through one that is not is a caller's bug."""
    if codec is None:
        raise AssertionError(f"{name}: not a layout this reader handles (check .supports first)")
    return codec


class FrameRangeReader:
    """Frames ``[a, b)`` of one frame-sharded array of a remote store, one ranged GET per run and shard."""

    def __init__(self, location: CacheLocation, name: str, metadata: dict[str, Any], num_frames: int,
                 frames_per_shard: int):
        self.location, self.name = location, name
        self.F, self.P = num_frames, frames_per_shard
        self.codec = frame_codec(metadata, frames_per_shard)
        self.index: dict[int, np.ndarray | None] = {}  # shard -> (P, 2) uint64 (offset, nbytes); None: absent
        self.requests = 0  # ranged GETs issued (index + data), for tests and benchmarks

    @property
    def supports(self) -> bool:
        return self.codec is not None

    def _relkey(self, shard: int) -> str:
        tail = "/".join(["0"] * len(_supported(self.codec, self.name).chunk_shape))
        return f"{self.name}/c/{shard}/{tail}"

    def _key(self, shard: int) -> str:
        return self.location.key(self._relkey(shard))

    def _fetch(self, keys: list[str], starts: list[int], ends: list[int | None]) -> list[bytes | None]:
        if not keys:
            return []
        self.requests += len(keys)
        got = self.location.fs.cat_ranges(keys, starts, ends, on_error="return")
        out: list[bytes | None] = []
        for key, g in zip(keys, got):
            if isinstance(g, FileNotFoundError):
                out.append(None)
            elif isinstance(g, BaseException):
                raise CacheStorageError(f"cannot read ({type(g).__name__}: {g})",
                                        path=f"{self.location.protocol}://{key}")
            else:
                out.append(g)
        return out

    def _load_indexes(self, shards: list[int]) -> None:
        need = [k for k in sorted(set(shards)) if k not in self.index]
        n = shard_index_nbytes(self.P)
        got = self._fetch([self._key(k) for k in need], [-n] * len(need), [None] * len(need))
        for k, data in zip(need, got):
            self.index[k] = None if data is None else parse_shard_index(data, self.P, k, self._key(k))

    def read(self, runs: list[tuple[int, int]]) -> list[np.ndarray]:
        """One array ``(b - a, *chunk_shape)`` per run ``(a, b)``."""
        codec = _supported(self.codec, self.name)
        segments = [(r, k, a, b) for r, run in enumerate(runs) for k, a, b in shard_segments([run], self.P)]
        self._load_indexes([k for _, k, _, _ in segments])
        keys: list[str] = []
        starts: list[int] = []
        ends: list[int | None] = []
        spans: list[tuple[int, int] | None] = []  # per segment: (index in keys, first byte offset), or None
        for _run, k, a, b in segments:
            idx = self.index[k]
            if idx is None:
                spans.append(None)
                continue
            ent = idx[a - k * self.P : b - k * self.P]  # (n, 2)
            present = ent[:, 0] != EMPTY_ENTRY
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
        out = [np.empty((b - a, *codec.chunk_shape), codec.dtype.newbyteorder("=")) for a, b in runs]
        if codec.zstd:
            from numcodecs import Zstd

            zstd = Zstd()
        store = self.location.display()
        for (r, k, a, b), span in zip(segments, spans):
            dst = out[r][a - runs[r][0] : b - runs[r][0]]
            blob = None if span is None else blobs[span[0]]
            idx = self.index[k]
            if idx is None or (span is not None and blob is None):  # gone from a finished store: damage
                raise missing_shard(store, self.name, k, self._relkey(k), list(range(a, b)))
            ent = idx[a - k * self.P : b - k * self.P]
            if span is None or blob is None or (ent[:, 0] == EMPTY_ENTRY).any():
                raise missing_chunk(store, self.name, k, self._relkey(k),
                                    a + int(np.flatnonzero(ent[:, 0] == EMPTY_ENTRY)[0]))
            lo = span[1]
            for j, (off, nbytes) in enumerate(ent):
                raw = memoryview(blob)[int(off) - lo : int(off) - lo + int(nbytes)]
                if codec.crc:
                    check_chunk_crc(raw[:-CRC_NBYTES], raw[-CRC_NBYTES:], store=store, array=self.name, shard=k,
                                    frame=a + j, key=self._relkey(k))
                    raw = raw[:-CRC_NBYTES]
                if codec.zstd:
                    raw = zstd.decode(raw)
                dst[j] = np.frombuffer(raw, codec.dtype).reshape(codec.chunk_shape)
        return out


class LocalFrameReader:
    """Frames of one frame-sharded array of a **local** store read straight into the caller's batch array.

    zarr's sharded read decodes each run into a fresh block that the reader then gathers into the batch: two
    copies of every byte plus per-chunk overhead. Here a run's frames (split at shard boundaries) that lie
    back to back in the shard file are read with one ``os.preadv`` whose buffers are the destination slots
    of the (B, T, ...) output, so uncompressed bytes are copied once, by the kernel. A frame used by several
    samples of a batch is read once and then copied. ``zstd`` inner chunks (``image_codec: zstd``) are read
    with one read per run and decoded chunk by chunk into their slots. Each batch is read from the page cache
    alone first (``RWF_NOWAIT``); what is not cached is announced to the kernel in one go
    (``POSIX_FADV_WILLNEED``) and then read, so a cold batch waits for the disk about once. Shard indexes are
    read once per shard and kept (a finished store never changes; the reader is reopened in each process).
    """

    def __init__(self, root, name: str, metadata: dict[str, Any], num_frames: int, frames_per_shard: int):
        from pathlib import Path

        self.root, self.name = Path(root), name
        self.F, self.P = num_frames, frames_per_shard
        self.codec = frame_codec(metadata, frames_per_shard)
        if self.codec is not None:
            dt = self.codec.dtype
            if (not dt.isnative and dt.itemsize > 1) or not hasattr(os, "preadv"):
                self.codec = None  # other byte order (zarr's path swaps it) or no preadv (Windows): zarr
        if self.codec is not None:
            self.frame_nbytes = self.codec.frame_nbytes
            self.crc = self.codec.crc
            # Plain strings: joining pathlib parts per read cost ~1.4 ms per batch (~30 shard reads).
            tail = "/".join(["0"] * len(self.codec.chunk_shape))
            self._path_parts = (os.path.join(str(self.root), name, "c", ""), os.sep + tail)
            self._key_tail = "/" + tail
        self.index: dict[int, np.ndarray | None] = {}  # shard -> (P, 2) uint64; None: no shard object
        self.reads = 0  # preadv/pread calls issued for data (for tests and benchmarks)
        self.hints = 0  # byte ranges announced to the kernel before reading (for tests and benchmarks)
        # Page-cache-only first reads (Linux >= 4.14 buffered reads; off where the platform lacks them).
        self.nowait = hasattr(os, "RWF_NOWAIT") and hasattr(os, "posix_fadvise")
        self.runs = 0  # runs of frames filled (counted by the caller, CacheReader)
        self._checks: list[Future] = []  # this batch's checksum checks, run by the checksum thread
        self._check_pool: tuple[int, ThreadPoolExecutor] | None = None  # (pid, pool): made in the reading process

    @property
    def supports(self) -> bool:
        return self.codec is not None

    def accepts(self, out: np.ndarray) -> bool:
        """Whether ``out`` (B, T, *chunk_shape) can be filled in place."""
        return (self.codec is not None and out.flags.c_contiguous and out.dtype == self.codec.dtype
                and tuple(out.shape[2:]) == self.codec.chunk_shape)

    def _path(self, shard: int) -> str:
        head, tail = self._path_parts
        return f"{head}{shard}{tail}"

    def _key(self, shard: int) -> str:
        """The shard object's key in the store (for messages)."""
        return f"{self.name}/c/{shard}{self._key_tail}"

    def _shard_index(self, shard: int, fd: int, path: str) -> np.ndarray:
        idx = self.index.get(shard)
        if idx is None:
            n = shard_index_nbytes(self.P)
            size = os.fstat(fd).st_size
            if size < n:
                raise CacheDamagedError("the shard object is shorter than its index", path=str(self.root),
                                        array=self.name, shard=shard, file=self._key(shard))
            idx = parse_shard_index(os.pread(fd, n, size - n), self.P, shard, path)
            self.index[shard] = idx
        return idx

    def read_into(self, runs: list[tuple[int, int]], fr: np.ndarray, out: np.ndarray) -> None:
        """Set ``out[b, t] = array[fr[b, t]]`` for every ``fr[b, t]`` inside one of ``runs``; ``fr`` (B, T).

        Two passes over the batch's groups of back-to-back chunks: first each group is read only if the page
        cache holds it (``RWF_NOWAIT``: no cost when the store is warm); then the byte ranges of the groups
        that were not are announced together (``POSIX_FADV_WILLNEED``), so the kernel fetches them all at once
        instead of one blocking read after another, and read."""
        codec = _supported(self.codec, self.name)
        flat = out.reshape(-1, *codec.chunk_shape)  # (B*T, ...) view of out
        slots = fr.reshape(-1)
        used = np.flatnonzero(slots >= 0)
        frames, first = np.unique(slots[used], return_index=True)
        first_slot = dict(zip(frames.tolist(), used[first].tolist()))  # frame -> the slot it is read into
        fds: list[int] = []
        self._checks = []
        try:
            todo = []  # (fd, path, group)
            for k, a, b in shard_segments(runs, self.P):
                todo += self._open_segment(k, a, b, first_slot, flat, fds)
            pending = [t for t in todo if not self._read_group(*t, first_slot, flat, nowait=self.nowait)]
            if pending and self.nowait:
                for fd, _, g in pending:
                    os.posix_fadvise(fd, g[0][1], g[-1][1] + g[-1][2] - g[0][1], os.POSIX_FADV_WILLNEED)
                    self.hints += 1
            for t in pending:
                self._read_group(*t, first_slot, flat, nowait=False)
        finally:
            for fd in fds:
                os.close(fd)
            checks, self._checks = self._checks, []
            for c in checks:  # every check has finished before the batch is handed on (or the first failure)
                c.result()
        # Slots of frames used twice in the batch get a copy of the slot the frame was read into.
        src = used[first][np.searchsorted(frames, slots[used])]
        for d, s in zip(used[src != used].tolist(), src[src != used].tolist()):
            flat[d] = flat[s]  # one copy each (fancy indexing would gather into a temporary first)

    def _open_segment(self, k: int, a: int, b: int, first_slot: dict[int, int], flat: np.ndarray,
                      fds: list[int]) -> list[tuple[int, str, list[tuple[int, int, int]]]]:
        """Frames [a, b) of shard k (only those in ``first_slot``): fills the slots of frames with no stored
        chunk, and returns ``(fd, path, group)`` for each run of chunks that lie back to back in the shard
        file, ``group`` = [(frame, offset, nbytes), ...]; the opened file is appended to ``fds``."""
        _supported(self.codec, self.name)
        wanted = [f for f in range(a, b) if f in first_slot]
        if not wanted:
            return []
        path = self._path(k)
        try:
            fd = os.open(path, os.O_RDONLY)
        except FileNotFoundError:
            # A finished store has every shard object: a missing one is damage, not frames of fill values.
            raise missing_shard(str(self.root), self.name, k, self._key(k), wanted) from None
        fds.append(fd)
        idx = self._shard_index(k, fd, path)
        groups: list[list[tuple[int, int, int]]] = []
        for f in wanted:
            off, nbytes = (int(v) for v in idx[f - k * self.P])
            if off == int(EMPTY_ENTRY):
                raise missing_chunk(str(self.root), self.name, k, self._key(k), f)
            if groups and off == groups[-1][-1][1] + groups[-1][-1][2]:
                groups[-1].append((f, off, nbytes))
            else:
                groups.append([(f, off, nbytes)])
        return [(fd, path, g) for g in groups]

    def _preadv(self, fd: int, path: str, bufs: list, pos: int, nowait: bool) -> bool:
        """Fill ``bufs`` from ``pos``; with ``nowait`` only from the page cache: False when it does not hold
        all of it (or the file system refuses RWF_NOWAIT, which then stays off for this reader)."""
        for i in range(0, len(bufs), IOV_MAX):  # a preadv takes at most IOV_MAX buffers
            part = bufs[i : i + IOV_MAX]
            want = sum(memoryview(x).nbytes for x in part)
            self.reads += 1
            if nowait:
                try:
                    got = os.preadv(fd, part, pos, os.RWF_NOWAIT)
                except BlockingIOError:
                    return False
                except OSError as e:
                    if e.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                        raise
                    self.nowait = False
                    return False
                if got != want:  # part of it is not cached (or the file is short: the blocking read says)
                    return False
            else:
                got = os.preadv(fd, part, pos)
                if got != want:
                    raise CacheDamagedError(f"short read: {got} of {want} bytes at offset {pos} (truncated object)",
                                            path=path)
            pos += want
        return True

    def _read_group(self, fd: int, path: str, group: list[tuple[int, int, int]], first_slot: dict[int, int],
                    flat: np.ndarray, *, nowait: bool) -> bool:
        """Read one group into its slots (False: ``nowait`` and not all of it was cached; nothing decoded)."""
        codec = _supported(self.codec, self.name)
        start = group[0][1]
        total = group[-1][1] + group[-1][2] - start
        if not codec.zstd:
            return self._read_raw_group(fd, path, group, first_slot, flat, nowait=nowait)
        from numcodecs import Zstd

        blob = bytearray(total)
        if not self._preadv(fd, path, [blob], start, nowait):
            return False
        zstd, view = Zstd(), memoryview(blob)
        for f, off, nbytes in group:
            chunk = view[off - start : off - start + nbytes]
            if self.crc:
                self._check(chunk[:-CRC_NBYTES], chunk[-CRC_NBYTES:], f)
                chunk = chunk[:-CRC_NBYTES]
            # Straight into the slot when the frame header vouches for the size (numcodecs fills an
            # oversized ``out`` silently, so a chunk of the wrong size must be caught before decoding).
            size = zstd_content_size(chunk)
            if size == self.frame_nbytes:
                zstd.decode(chunk, out=memoryview(flat[first_slot[f]]).cast("B"))
                continue
            raw = zstd.decode(chunk)
            if len(raw) != self.frame_nbytes:
                raise CacheDamagedError("chunk decodes to the wrong size", path=str(self.root), array=self.name,
                                        shard=f // self.P, frame=f, file=self._key(f // self.P),
                                        expected=self.frame_nbytes, actual=len(raw))
            flat[first_slot[f]] = np.frombuffer(raw, codec.dtype).reshape(codec.chunk_shape)
        return True

    def _check(self, body: memoryview, trailer: memoryview, frame: int) -> None:
        k = frame // self.P
        check_chunk_crc(body, trailer, store=str(self.root), array=self.name, shard=k, frame=frame, key=self._key(k))

    def _read_raw_group(self, fd: int, path: str, group: list[tuple[int, int, int]], first_slot: dict[int, int],
                        flat: np.ndarray, *, nowait: bool) -> bool:
        """An uncompressed group read by one preadv straight into its slots; with chunk checksums each slot's
        buffer is followed by a 4-byte one for its CRC-32C, checked by the checksum thread while the next group
        is read (``read_into`` waits for every check before it returns)."""
        stored = self.frame_nbytes + (CRC_NBYTES if self.crc else 0)
        for f, _, nbytes in group:
            if nbytes != stored:
                raise CacheDamagedError("stored chunk has the wrong size", path=str(self.root), array=self.name,
                                        shard=f // self.P, frame=f, file=self._key(f // self.P), expected=stored,
                                        actual=nbytes)
        slots = [memoryview(flat[first_slot[f]]).cast("B") for f, _, _ in group]
        if not self.crc:
            return self._preadv(fd, path, slots, group[0][1], nowait)
        trailers = memoryview(bytearray(CRC_NBYTES * len(group)))
        crcs = [trailers[i * CRC_NBYTES : (i + 1) * CRC_NBYTES] for i in range(len(group))]
        if not self._preadv(fd, path, [b for pair in zip(slots, crcs) for b in pair], group[0][1], nowait):
            return False
        checks = [(f, body, trailer) for (f, _, _), body, trailer in zip(group, slots, crcs)]
        self._checks.append(self._checker().submit(self._check_all, checks))
        return True

    def _check_all(self, checks: list[tuple[int, memoryview, memoryview]]) -> None:
        for f, body, trailer in checks:
            self._check(body, trailer, f)

    def _checker(self) -> ThreadPoolExecutor:
        """This process's checksum thread: a group's CRC-32C is computed while the next group is read (both
        release the GIL), so on a read that waits for storage the check costs next to no time."""
        if self._check_pool is None or self._check_pool[0] != os.getpid():
            self._check_pool = (os.getpid(), ThreadPoolExecutor(1, thread_name_prefix="wam-crc32c"))
        return self._check_pool[1]
