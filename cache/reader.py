"""Reading a finished cache: ``CacheReader``.

Opens lazily (the first access in each process opens the Zarr group), so a reader can be pickled into
DataLoader workers started with spawn or forkserver; zarr's I/O thread and event loop (and, for a URL,
fsspec's connections) are never shared across processes. The small per-frame arrays (calibration, ego
status, validity, sample references and targets) are loaded whole into RAM on first use; images and
features are read per batch: the union of the frames a batch needs is grouped into contiguous runs and each
run is read with one slice per array.

On a local store, runs of ``features`` and of uncompressed ``images`` are read straight into the batch
array: one ``os.preadv`` per run and shard whose buffers are the samples' slots, at byte ranges taken from
the shard index (cache.frame_reads.LocalFrameReader; page cache first, the rest announced to the kernel before it
is read); zstd ``images`` are read with one read per run and shard and decoded frame by frame. Any other
codec or dtype goes through zarr's own slicing.

Damaged data is found on every read, at the granularity read: in a store of schema version 2 each frame's
chunk carries its CRC-32C, checked for every frame read (by cache.frame_reads, or by zarr's ``crc32c`` codec on
its own path); a shard object missing from the finished store is an error too, whatever the version. Either
stops with CacheDamagedError naming the store, array, shard and frame. A version 1 store has no chunk
checksums: ``chunk_checksums`` is False and its bytes are read unchecked.

A cache on object storage (``s3://bucket/prefix/cache.zarr``; see cache.location for credentials and the
endpoint) opens from its consolidated metadata, and each run is fetched with one ranged GET per shard it
touches, all of a batch's GETs at once (cache.frame_reads.FrameRangeReader), instead of zarr's request per frame.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import zarr

from cache import schema
from cache._store import open_array, open_root, read_layout, read_whole, schema_version
from cache.errors import (CacheDamagedError, CacheIncompleteError, CacheLayoutError, CacheNoFeaturesError,
                          CacheStorageError, CacheValueError, SampleNotFoundError)
from cache.frame_reads import FrameRangeReader, LocalFrameReader, missing_shard
from cache.index import read_frames_table, read_samples_table
from cache.location import CacheLocation, as_location


def contiguous_runs(sorted_unique: np.ndarray, max_gap: int = 0) -> list[tuple[int, int]]:
    """Split sorted unique frame indices into ``[start, stop)`` runs; runs separated by at most ``max_gap``
    unneeded frames are merged (reading a few extra frames can be cheaper than another request)."""
    if len(sorted_unique) == 0:
        return []
    breaks = np.flatnonzero(np.diff(sorted_unique) > max_gap + 1)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [len(sorted_unique) - 1]])
    return [(int(sorted_unique[a]), int(sorted_unique[b]) + 1) for a, b in zip(starts, ends)]


def _sample_extent(n: int) -> str:
    """How many samples there are and the valid indices, for error messages."""
    if n == 0:
        return "the cache has no samples"
    return f"the cache has {n} sample{'s' if n != 1 else ''} ({'0' if n == 1 else f'0..{n - 1}'})"


def feature_batch_shapes(layout: schema.CacheLayout) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Per frame of a sample, the shape and dtype of each feature array a batch holds (``features``; in an
    int8 store also ``feature_scale`` and, for token_channel, ``feature_channel_scale``)."""
    specs = schema.array_specs(layout)  # a batch frame is one row of the stored array
    return {name: (specs[name].shape[1:], np.dtype(specs[name].dtype)) for name in layout.feature_arrays}


@dataclass
class FrameSource:
    """How one frame-sharded array (images or a feature array) is read: ``direct`` on a local store,
    ``ranged`` on a remote one (each None where its layout or dtype is not one it handles), else zarr's own
    slicing of ``array``."""

    array: zarr.Array
    ranged: FrameRangeReader | None = None  # remote store: one ranged GET per run and shard
    direct: LocalFrameReader | None = None  # local store: preadv straight into the batch


@dataclass
class ReaderState:
    """What an opened CacheReader holds (in each process: never pickled)."""

    group: zarr.Group
    layout: schema.CacheLayout
    attrs: dict[str, Any]
    schema_version: int
    small: dict[str, np.ndarray]  # the plan-owned arrays and frame_valid, loaded whole
    frame_valid: np.ndarray  # (F,) bool
    frames: dict[str, FrameSource]  # the frame-sharded arrays read (images, the feature arrays), by name
    present: set[str] = field(default_factory=set)  # shard keys seen present (zarr's path checks each once)
    tokens: list[str] | None = None  # loaded on first use
    frame_tokens: list[str] | None = None
    token_index: dict[str, int] | None = None


class CacheReader:
    """Read-only access to a finished cache.

    ``reader[i]`` / ``reader.get_batch(indices)`` return dicts of numpy arrays (see docs/design.md "Reader"):
    ``images`` (T, M, H, W, 3) uint8, ``features`` (T, M, S, D), ``intrinsics``, ``cam2ego``, ``ego_status``,
    ``frame_mask`` (T,), ``ego_valid`` (T,), ``trajectory`` (8, 3), ``trajectory_valid`` (), ``command``,
    ``current_index``,
    ``sample_index``; batches add a leading (B,) axis. ``images=False`` / ``features=False`` leave those keys
    out and never touch their arrays. A cache built without a teacher (``has_features`` False) is read with
    ``features=False``; a batch read with features from it raises CacheNoFeaturesError. ``max_gap`` merges
    runs separated by at most that many frames.
    ``path`` is a directory or an fsspec URL; ``storage_options`` go to fsspec for a URL (endpoint,
    credentials; by default fsspec's and the AWS SDK's environment configuration apply). ``ranged_reads=False``
    reads a remote store through zarr's own slicing instead of coalesced ranged GETs (cache.frame_reads).
    """

    def __init__(self, path: str | Path | CacheLocation, *, images: bool = True, features: bool = True,
                 max_gap: int = 0, storage_options: dict[str, Any] | None = None, ranged_reads: bool = True):
        self.location = as_location(path, storage_options)
        self.ranged_reads = ranged_reads  # False: remote runs go through zarr's own slicing (a GET per frame)
        self.path = self.location.path if self.location.is_local else self.location.url
        self.load_images = images
        self.load_features = features
        self.max_gap = max_gap
        self._state: ReaderState | None = None
        self.storage_reads = 0  # slices issued against images/features (for tests and benchmarks)

    # -- lazy open ---------------------------------------------------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        d = self.__dict__.copy()
        d["_state"] = None  # never ship zarr handles or loaded arrays to another process
        return d

    def _open(self) -> ReaderState:
        if self._state is not None:
            return self._state
        loc = self.location
        if not loc.isfile(schema.MANIFEST):
            open_root(loc)  # raises a clear error if there is no cache at all
            raise CacheIncompleteError(
                f"cache is not finalized ({schema.MANIFEST} missing); finish the build or run "
                "`wam-cache finalize`",
                path=self.path,
            )
        group = open_root(loc, mode="r")
        layout = read_layout(group)
        small = {name: read_whole(open_array(group, name, self.path), name, self.path)
                 for name in schema.PLAN_ARRAYS + (schema.FRAME_VALID,)}
        # A store without features has no array to open: asking it for features fails in get_batch.
        wanted = [schema.IMAGES] if self.load_images else []
        wanted += list(layout.feature_arrays) if self.load_features else []
        frames = {}
        for name in wanted:
            src = FrameSource(open_array(group, name, self.path))
            metadata = src.array.metadata.to_dict()
            if not loc.is_local and self.ranged_reads:
                ranged = FrameRangeReader(loc, name, metadata, layout.num_frames, layout.frames_per_shard)
                src.ranged = ranged if ranged.supports else None  # other codecs: zarr's own slicing
            if loc.is_local:
                direct = LocalFrameReader(loc.path, name, metadata, layout.num_frames, layout.frames_per_shard)
                src.direct = direct if direct.supports else None  # other codecs/dtypes: zarr's own slicing
            frames[name] = src
        self._state = ReaderState(group=group, layout=layout, attrs=group.attrs.asdict(),
                                  schema_version=schema_version(group), small=small,
                                  frame_valid=np.asarray(small[schema.FRAME_VALID], bool), frames=frames)
        return self._state

    @property
    def range_requests(self) -> int:
        """Ranged GETs issued for images and the feature arrays on a remote store (0 for a local one)."""
        st = self._state
        return sum(s.ranged.requests for s in st.frames.values() if s.ranged) if st else 0

    @property
    def schema_version(self) -> int:
        return self._open().schema_version

    @property
    def has_features(self) -> bool:
        """Whether the cache holds teacher features (False: built with ``--teacher none``)."""
        return self.layout.features

    @property
    def chunk_checksums(self) -> bool:
        """Whether every chunk read is checked against its stored CRC-32C (schema version 2 on); False for an
        older store, whose bytes are read unchecked."""
        return schema.has_chunk_checksums(self.schema_version)

    @property
    def direct_reads(self) -> dict[str, int]:
        """Runs of images/features read straight from a local store's shard files (not through zarr)."""
        frames = self._state.frames if self._state else {}
        runs = {n: s.direct.runs for n, s in frames.items() if s.direct}
        return {n: runs.get(n, 0) for n in dict.fromkeys((schema.IMAGES, schema.FEATURES, *frames))}

    # -- metadata ------------------------------------------------------------------------------------------
    @property
    def layout(self) -> schema.CacheLayout:
        return self._open().layout

    @property
    def group(self):
        """The opened root ``zarr.Group`` (read-only), for direct array access."""
        return self._open().group

    @property
    def attrs(self) -> dict[str, Any]:
        """Root group attributes: provenance (teacher, preprocessing, cameras, offsets, code version...)."""
        return self._open().attrs

    @property
    def manifest(self) -> dict[str, Any]:
        import json

        try:
            return json.loads(self.location.read_bytes(schema.MANIFEST))
        except ValueError as exc:
            raise CacheValueError(f"not valid JSON ({exc})", path=self.location.display(schema.MANIFEST)) from None

    @property
    def tokens(self) -> list[str]:
        """Sample tokens (the current frame's NAVSIM token), in sample order."""
        st = self._open()
        if st.tokens is None:
            st.tokens = read_samples_table(self.location).token
        return st.tokens

    @property
    def frame_tokens(self) -> list[str]:
        st = self._open()
        if st.frame_tokens is None:
            st.frame_tokens = read_frames_table(self.location).token
        return st.frame_tokens

    def _token_index(self) -> dict[str, int]:
        st = self._open()
        if st.token_index is None:
            st.token_index = {t: i for i, t in enumerate(self.tokens)}
        return st.token_index

    def index_of(self, token: str) -> int:
        """The index of the sample whose token is ``token``; SampleNotFoundError naming the closest tokens."""
        i = self._token_index().get(token)
        if i is None:
            # get_close_matches screens with cheap upper bounds first: 0.6-1.4 s over 100k 16-hex-digit tokens.
            closest = tuple(difflib.get_close_matches(token, self.tokens, n=3))
            hint = (f"; closest: {', '.join(closest)}" if closest else
                    f" (no similar token); {_sample_extent(len(self))}: give a token or an index")
            raise SampleNotFoundError(f"unknown sample token {token!r}{hint}", path=str(self.path), sample=token,
                                      closest=closest)
        return i

    def resolve_sample(self, sample: int | str) -> int:
        """The index (0 <= i < len) of a sample given as its token, or as an index: an int or a decimal
        string. A string that is a token of the cache is that token, even if it is also a number. Raises
        SampleNotFoundError naming the valid range (0..N-1) or the closest tokens; a negative index is out of
        that range (the indices ``inspect`` shows start at 0: -1 quietly meaning the last would contradict
        the message)."""
        if isinstance(sample, str):
            if sample in self._token_index():
                return self._token_index()[sample]
            text = sample.strip()
            if not text.removeprefix("-").isdecimal():
                return self.index_of(sample)  # raises, naming the closest tokens
            sample = int(text)
        if isinstance(sample, bool) or not isinstance(sample, (int, np.integer)):
            raise TypeError(f"a sample is an index or a token, got {type(sample).__name__}")
        n = len(self)
        if not 0 <= sample < n:
            raise SampleNotFoundError(f"sample {int(sample)} is out of range: {_sample_extent(n)}", path=str(self.path),
                                      sample=int(sample))
        return int(sample)

    def __len__(self) -> int:
        return self.layout.num_samples

    # -- data ----------------------------------------------------------------------------------------------
    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        batch = self.get_batch([index])
        return {k: v[0] for k, v in batch.items()}

    def _read_runs(self, src: FrameSource, needed: np.ndarray, fr: np.ndarray, out: np.ndarray) -> None:
        """Fill ``out[b, t]`` with ``array[fr[b, t]]`` for every ``fr >= 0``, one slice per contiguous run
        (local: read straight into ``out``; remote: one ranged GET per run and shard, all runs at once)."""
        runs = contiguous_runs(needed, self.max_gap)
        array, ranged, direct = src.array, src.ranged, src.direct
        if direct is not None and direct.accepts(out):
            direct.read_into(runs, fr, out)
            direct.runs += len(runs)
            self.storage_reads += len(runs)
            return
        pos = fr >= 0
        if ranged is None:
            self._check_present(array.basename, runs)
        blocks = ranged.read(runs) if ranged is not None else (self._zarr_run(array, a, b) for a, b in runs)
        for (a, b), block in zip(runs, blocks):
            self.storage_reads += 1
            sel = pos & (fr >= a) & (fr < b)
            out[sel] = block[fr[sel] - a]

    def _check_present(self, name: str, runs: list[tuple[int, int]]) -> None:
        """Raise CacheDamagedError if a shard object the runs need is missing (zarr would hand out its fill
        value). Each shard is looked up once per reader: a finished store never changes."""
        st = self._open()
        P = st.layout.frames_per_shard
        spec = schema.array_specs(st.layout, st.schema_version)[name]
        for a, b in runs:
            for k in range(a // P, (b - 1) // P + 1):
                key = schema.shard_chunk_key(spec, k)
                if key in st.present:
                    continue
                if not self.location.isfile(key):
                    lo, hi = max(a, k * P), min(b, (k + 1) * P)
                    raise missing_shard(str(self.path), name, k, key, list(range(lo, hi)))
                st.present.add(key)

    def _zarr_run(self, array, a: int, b: int) -> np.ndarray:
        """``array[a:b]`` through zarr; a chunk that fails its codec (the ``crc32c`` check among them) is a
        CacheDamagedError naming the first frame that cannot be read."""
        try:
            return np.asarray(array[a:b])
        except Exception as exc:
            P = self._open().layout.frames_per_shard
            for f in range(a, b):
                try:
                    array[f : f + 1]
                except Exception as frame_exc:
                    raise CacheDamagedError(f"chunk cannot be read ({type(frame_exc).__name__}: {frame_exc})",
                                            path=str(self.path), array=array.basename, shard=f // P,
                                            frame=f) from None
            raise CacheStorageError(f"array {array.basename!r}: frames {a}-{b - 1} cannot be read "
                             f"({type(exc).__name__}: {exc})", path=str(self.path)) from exc

    def _destination(self, out: dict[str, np.ndarray], name: str, shape: tuple[int, ...], dtype) -> np.ndarray:
        """``out[name][:B]`` checked against the batch's shape and dtype, or a new array when not given."""
        if name not in out:
            return np.empty(shape, dtype)  # every element is written by get_batch
        a = out[name]
        if a.dtype != np.dtype(dtype) or a.shape[1:] != shape[1:] or len(a) < shape[0]:
            raise CacheLayoutError(f"out[{name!r}] cannot hold the batch", path=self.path,
                                   expected=(shape, str(np.dtype(dtype))), actual=(a.shape, str(a.dtype)))
        return a[: shape[0]]

    def get_batch(self, indices: Sequence[int] | np.ndarray,
                  out: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """The samples ``indices`` as a dict of (B, ...) arrays (docs/design.md "Reader"). ``out`` may give
        preallocated arrays for ``images`` (B', T, M, H, W, 3) and/or ``features`` (B', T, M, S, D), B' >= B:
        the batch is read straight into ``out[name][:B]`` (every element written, whatever was there before)
        and that view returned, e.g. a DataLoader worker's shared-memory slot."""
        st = self._open()
        L = st.layout
        if self.load_features and not L.features:
            raise CacheNoFeaturesError(
                "this cache holds no teacher features (built with --teacher none): read it with features=False "
                "(evaluation and prediction need none), or build the cache with a teacher", path=self.path)
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        N = L.num_samples
        if idx.size and (idx.min() < -N or idx.max() >= N):
            raise IndexError(f"{self.path}: sample index out of range [0, {N}): {idx.tolist()[:8]}")
        idx = np.where(idx < 0, idx + N, idx)
        B, T, M = len(idx), L.num_offsets, L.num_cameras
        fr = np.asarray(st.small[schema.SAMPLE_FRAMES][idx], np.int64)  # (B, T), -1 missing
        exists = fr >= 0
        safe = np.where(exists, fr, 0)
        mask = exists & st.frame_valid[safe]  # (B, T)
        traj = np.asarray(st.small[schema.SAMPLE_TRAJECTORY][idx], np.float32)  # (B, 8, 3)
        traj_ok = np.asarray(np.isfinite(traj).all(axis=(1, 2)))  # (B,); .all over axes is typed as maybe a scalar

        def per_frame(name: str, dtype) -> np.ndarray:
            v = np.asarray(st.small[name], dtype)[safe]  # (B, T, ...)
            v[~exists] = 0
            return np.nan_to_num(v, nan=0.0) if np.issubdtype(v.dtype, np.floating) else v

        dst = out or {}
        out = {}
        needed = np.unique(fr[exists])
        if self.load_images:
            H, W = L.crop_hw
            images = self._destination(dst, "images", (B, T, M, H, W, 3), np.uint8)
            self._read_runs(st.frames[schema.IMAGES], needed, fr, images)
            images[~exists] = 0
            out["images"] = images
        if self.load_features:
            # Runs over all needed frames (an invalid frame inside a run costs less than a second call);
            # invalid frames are stored as NaN (an int8 store: NaN scales) and handed out as zeros with
            # frame_mask False. An int8 store's codes and scales are handed out as stored: the trainer
            # dequantises them on its device (latentwam.teacher_features).
            for name, (shape, dtype) in feature_batch_shapes(L).items():
                arr = self._destination(dst, name, (B, T, *shape), dtype)
                self._read_runs(st.frames[name], needed, fr, arr)
                arr[~mask] = 0
                out[name] = arr
        out["intrinsics"] = per_frame(schema.INTRINSICS, np.float32)
        out["cam2ego"] = per_frame(schema.CAM2EGO, np.float32)
        out["ego_status"] = per_frame(schema.EGO_STATUS, np.float32)
        # Ego status is known for every frame of the log, with or without images (NaN for an unusable entry).
        out["ego_valid"] = exists & np.isfinite(np.asarray(st.small[schema.EGO_STATUS])[safe]).all(axis=-1)
        out["frame_mask"] = mask
        out["trajectory"] = np.where(traj_ok[:, None, None], np.nan_to_num(traj, nan=0.0), 0.0).astype(np.float32)
        out["trajectory_valid"] = traj_ok
        out["command"] = np.asarray(st.small[schema.SAMPLE_COMMAND][idx], np.int64)
        out["current_index"] = np.full(B, L.current_offset_index, np.int64)
        out["sample_index"] = idx
        return out
