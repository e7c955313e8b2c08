"""Filling the shards of an existing store.

``CacheWriter.write_shard`` encodes one shard of every shard-owned array in memory (one assignment per array,
the codecs of the store's own metadata), stores each shard object whole (local: temp file + rename; object
storage: one PUT) with the CRC-32C of its bytes, then writes the done marker ``_done/shard_XXXXX.json``. A
shard without a marker is partial and is simply rewritten on resume; whole-shard overwrites are idempotent,
which is what at-least-once retries (Ray, Slurm requeue) need.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from cache import schema
from cache._store import open_array, open_root, read_attr, read_layout
from cache.errors import CacheLayoutError, CacheValueError
from cache.index import read_frames_table
from cache.location import CacheLocation, as_location
from cache.plan import FrameStatus
from cache.quant import quantize
from cache.records import json_bytes, load_marker, load_markers
from cache.shard_format import crc32c_buffers, encode_shard, finite_frames, frame_shard_buffers


class CacheWriter:
    """Writes whole shards of an existing store (a directory, a URL or a CacheLocation); never changes
    metadata."""

    def __init__(self, path: str | Path | CacheLocation):
        self.location = as_location(path)
        self.path = self.location.path if self.location.is_local else self.location.url  # for messages
        self.group = open_root(self.location, mode="r+")
        self.layout = read_layout(self.group)
        self.specs = schema.array_specs(self.layout)
        self.plan_sha256 = read_attr(self.group, schema.ATTR_PLAN_SHA256, str)
        # Present (the layout check); shard objects are encoded in memory (frame_shard_buffers, or zarr).
        self._metadata = {name: open_array(self.group, name, self.path).metadata.to_dict()
                          for name in schema.shard_arrays(self.layout)}
        self._tokens: list[str] | None = None

    @property
    def num_shards(self) -> int:
        return self.layout.num_shards

    @property
    def frame_tokens(self) -> list[str]:
        if self._tokens is None:
            self._tokens = read_frames_table(self.location).token
        return self._tokens

    def marker_path(self, shard: int) -> Path | str:
        """The done marker of ``shard`` (a Path for a local store, else its URL)."""
        key = schema.done_marker_name(shard)
        return self.location.path / key if self.location.is_local else self.location.display(key)

    def read_marker(self, shard: int) -> dict[str, Any] | None:
        return load_marker(self.location, shard, self.plan_sha256)

    def is_done(self, shard: int) -> bool:
        return self.read_marker(shard) is not None

    def markers(self) -> dict[int, dict[str, Any]]:
        return load_markers(self.location, self.num_shards, self.plan_sha256)

    def done_shards(self) -> list[int]:
        return sorted(self.markers())

    def shard_keys(self, shard: int) -> dict[str, str]:
        """Store keys of shard ``shard``'s objects, by array."""
        return {name: schema.shard_chunk_key(self.specs[name], shard) for name in schema.shard_arrays(self.layout)}

    def shard_files(self, shard: int) -> dict[str, Path]:
        """Paths of shard ``shard``'s objects in a local store, by array."""
        if not self.location.is_local:
            raise CacheValueError("shard_files() is for local stores; use shard_keys()", path=self.path)
        return {name: self.location.path / key for name, key in self.shard_keys(shard).items()}

    def _encode(self, shard: int, start: int, stop: int, data: dict[str, np.ndarray]) -> dict[str, list]:
        """Each array's shard object as buffers to write back to back. The frame-sharded arrays (images,
        features) are laid out directly (frame_shard_buffers: zarr's bytes, with the uncompressed features
        written straight from the caller's array, no copy); the rest through zarr's own encoder."""
        out: dict[str, list] = {}
        rest = {}
        for name, arr in data.items():
            bufs = frame_shard_buffers(self._metadata[name], self.layout.frames_per_shard, arr)
            if bufs is None:
                rest[name] = arr
            else:
                out[name] = bufs
        if rest:
            out.update({k: [v] for k, v in encode_shard(self.specs, shard, start, stop, rest).items()})
        return out

    def record_failure(self, shard: int, record: dict[str, Any]) -> None:
        """Note that ``shard`` could not be built (``_failed/``); the next successful write removes it."""
        a, b = self.layout.shard_range(shard)
        self.location.write_bytes(schema.failed_record_name(shard),
                                  json_bytes({"shard": shard, "start": a, "stop": b, **record}))

    def write_shard(
        self,
        shard: int,
        images: np.ndarray,  # (n, M, H, W, 3) uint8
        features: np.ndarray | None,  # (n, M, S, D); None for a store without features
        statuses: list[FrameStatus],
        writer_info: dict[str, Any] | None = None,
        check_finite: bool = True,
    ) -> dict[str, Any]:
        """Write shard ``shard`` whole (one assignment per array), then its done marker. Features of invalid
        frames are stored as NaN; valid frames must have finite features (``check_finite=False`` skips the
        test for callers that just made it on these very arrays). A store without features
        (``layout.features`` False) takes ``features=None``."""
        start, stop = self.layout.shard_range(shard)
        self._check_inputs(shard, stop - start, images, features, statuses)
        valid = np.array([s.valid for s in statuses], bool)
        data = {schema.IMAGES: images, schema.FRAME_VALID: valid}
        if features is not None:
            data.update(self._stored_features(shard, start, features, valid, check_finite))
        loc = self.location
        # A marker left from an earlier write would vouch for data we are about to replace.
        loc.delete(schema.done_marker_name(shard))
        objects = self._encode(shard, start, stop, data)
        files = {}
        for name, key in self.shard_keys(shard).items():
            bufs = objects[name]
            loc.write_bytes(key, bufs)  # whole object: temp file + rename, or one PUT
            files[name] = {"key": key, "crc32c": crc32c_buffers(bufs), "bytes": sum(b.nbytes for b in bufs)}
        marker = {
            "schema_version": schema.SCHEMA_VERSION,
            "plan_sha256": self.plan_sha256,
            "shard": shard,
            "start": start,
            "stop": stop,
            "tokens": self.frame_tokens[start:stop],
            "valid": valid.tolist(),
            "reason": [s.reason for s in statuses],
            "detail": [s.detail for s in statuses],
            "files": files,
            "writer": writer_info or {},
        }
        loc.write_bytes(schema.done_marker_name(shard), json_bytes(marker))
        loc.delete(schema.failed_record_name(shard))
        return marker

    def _check_inputs(self, shard: int, n: int, images: np.ndarray, features: np.ndarray | None,
                      statuses: list[FrameStatus]) -> None:
        """Raise CacheLayoutError unless images, features and statuses are those of shard ``shard`` (``n``
        frames) in this store's layout."""
        L = self.layout
        H, W = L.crop_hw
        want_img = (n, L.num_cameras, H, W, 3)
        want_feat = (n, L.num_cameras, L.num_patches, L.feature_dim)
        if images.shape != want_img or images.dtype != np.uint8:
            raise CacheLayoutError(f"shard {shard}: images do not match the layout", path=self.path,
                                   expected=(want_img, "uint8"), actual=(images.shape, str(images.dtype)))
        if (features is None) == L.features:
            what = ("features given to a store without features (built with --teacher none)" if features is not None
                    else "no features given to a store with features")
            raise CacheLayoutError(f"shard {shard}: {what}", path=self.path)
        if features is not None and features.shape != want_feat:
            raise CacheLayoutError(f"shard {shard}: features do not match the layout", path=self.path,
                                   expected=want_feat, actual=features.shape)
        if len(statuses) != n:
            raise CacheLayoutError(f"shard {shard}: one status per frame needed", path=self.path,
                                   expected=n, actual=len(statuses))

    def _stored_features(self, shard: int, start: int, features: np.ndarray, valid: np.ndarray,
                         check_finite: bool) -> dict[str, np.ndarray]:
        """The feature arrays as stored: ``features`` in the layout's dtype, NaN for the frames not ``valid``
        (in a copy: never the caller's array); in an int8 store their codes and scales (cache.quant; a frame
        not valid has NaN scales). With ``check_finite``, raise CacheLayoutError if a valid frame is not
        finite."""
        L = self.layout
        if L.feature_dtype != "int8":
            return {schema.FEATURES: self._float_features(shard, start, features, valid, check_finite, L.feature_dtype)}
        # Quantised from the teacher's own dtype (float16), one frame at a time: the quantiser's float32 and
        # float64 temporaries of a whole 32-frame shard would be ~2 GB at the paper's size, a frame's ~60 MB.
        feats = self._float_features(shard, start, features, valid, check_finite, features.dtype)
        out: dict[str, np.ndarray] = {schema.FEATURES: np.empty(feats.shape, np.int8),  # (n, M, S, D)
                                      schema.FEATURE_SCALE: np.empty(feats.shape[:-1], np.float32)}  # (n, M, S)
        if L.feature_quant == "token_channel":
            out[schema.FEATURE_CHANNEL_SCALE] = np.empty((*feats.shape[:2], feats.shape[-1]), np.float32)  # (n, M, D)
        for i, frame in enumerate(feats):
            codes, scale, channel = quantize(frame, L.feature_quant)  # per camera of the frame
            out[schema.FEATURES][i], out[schema.FEATURE_SCALE][i] = codes, scale
            if channel is not None:
                out[schema.FEATURE_CHANNEL_SCALE][i] = channel
        return out

    def _float_features(self, shard: int, start: int, features: np.ndarray, valid: np.ndarray,
                        check_finite: bool, dtype) -> np.ndarray:
        feats = np.asarray(features, dtype=dtype)
        if (~valid).any() and not np.isnan(feats[~valid]).all():
            feats = feats.copy() if feats is features else feats  # never change the caller's array
            feats[~valid] = np.nan
        if check_finite:
            bad = [start + i for i in np.flatnonzero(valid & ~finite_frames(feats))]
            if bad:
                raise CacheLayoutError(f"shard {shard}: frames marked valid have non-finite features",
                                       path=self.path, expected="finite", actual=f"frames {bad[:5]}")
        return feats
