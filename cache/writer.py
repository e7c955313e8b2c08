"""Writing a cache: create from a plan, fill whole shards, finalize.

Safe for many independent processes (a Slurm array, say) writing one store:

* ``create_store`` builds the complete metadata and plan-owned arrays in a private temp directory and renames
  it into place. Exactly one creator wins the rename; every other process finds the store and checks that it
  was created from the same plan (``plan_sha256``). The bytes are a pure function of the plan, so it does not
  matter which process wins.
* ``CacheWriter.write_shard`` writes one shard of every shard-owned array in a single assignment (zarr's
  LocalStore writes each object via temp file + rename), then computes the checksums of the stored shard
  objects and writes the done marker ``_done/shard_XXXXX.json`` atomically. A shard without a marker is
  partial and is simply rewritten on resume; whole-shard overwrites are idempotent.
* ``finalize`` checks every shard is done, writes the frame table with per-frame status and the build
  report, consolidates the Zarr metadata and writes ``manifest.json`` last: the completion marker.
"""

from __future__ import annotations

import datetime as _dt
import errno
import os
import shutil
import socket
import uuid
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from cache import schema
from cache._io import atomic_write_json, crc32c_file, read_json
from cache._store import open_array, open_root, read_layout
from cache.errors import (
    CacheError,
    CacheIncompleteError,
    CacheLayoutError,
    CachePlanMismatchError,
    CacheWriteError,
)
from cache.index import FrameTable, SampleTable, read_frames_table, read_samples_table, write_frames_table, write_samples_table

PENDING = "pending"  # frame-table reason before finalize


@dataclass(frozen=True)
class FrameStatus:
    """Outcome of one frame: ``valid`` means its teacher features are stored."""

    valid: bool
    reason: str = schema.REASON_OK
    detail: str = ""

    def __post_init__(self) -> None:
        known = schema.EXPECTED_REASONS + schema.ERROR_REASONS
        if self.reason not in known:
            raise ValueError(f"unknown frame status reason {self.reason!r}; known: {known}")
        if self.valid != (self.reason == schema.REASON_OK):
            raise ValueError(f"frame status valid={self.valid} contradicts reason {self.reason!r}")


@dataclass
class CachePlan:
    """Everything a store is created from, known before any image is decoded."""

    layout: schema.CacheLayout
    frame_tokens: list[str]
    frame_logs: list[str]
    frame_log_index: np.ndarray  # (F,) int32
    timestamp: np.ndarray  # (F,) int64
    global_pose: np.ndarray  # (F, 3) float64
    ego_status: np.ndarray  # (F, 8) float32
    intrinsics: np.ndarray  # (F, M, 3, 3) float32
    cam2ego: np.ndarray  # (F, M, 4, 4) float32
    samples: SampleTable
    teacher: dict[str, Any]  # TeacherInfo.to_dict()
    preprocess: dict[str, Any] = field(default_factory=dict)
    build_config: dict[str, Any] = field(default_factory=dict)
    source: dict[str, Any] = field(default_factory=dict)
    code_version: str = "unknown"

    def __post_init__(self) -> None:
        L = self.layout
        F, N, M, T = L.num_frames, L.num_samples, L.num_cameras, L.num_offsets
        expect = {
            "frame_tokens": (F,),
            "frame_logs": (F,),
            "frame_log_index": (F,),
            "timestamp": (F,),
            "global_pose": (F, 3),
            "ego_status": (F, schema.NUM_EGO_STATUS),
            "intrinsics": (F, M, 3, 3),
            "cam2ego": (F, M, 4, 4),
        }
        for name, shape in expect.items():
            got = np.shape(getattr(self, name)) if not isinstance(getattr(self, name), list) else (len(getattr(self, name)),)
            if tuple(got) != shape:
                raise CacheLayoutError(f"plan field {name} has the wrong shape", expected=shape, actual=tuple(got))
        s = self.samples
        if len(s) != N or np.shape(s.frame_indices) != (N, T):
            raise CacheLayoutError("plan samples do not match the layout", expected=(N, T), actual=np.shape(s.frame_indices))
        if N and (s.frame_indices.max() >= F or s.frame_indices.min() < -1):
            raise CacheLayoutError("sample frame index out of range", expected=f"[-1, {F})",
                                   actual=(int(s.frame_indices.min()), int(s.frame_indices.max())))

    # -- fingerprint -------------------------------------------------------------------------------------
    def fingerprint_fields(self) -> dict[str, str]:
        """Per-field digests of what determines the stored bytes. Paths and per-process options (device,
        workers, shard index) are left out, so every process of one build computes the same fingerprint."""
        teacher = {k: v for k, v in self.teacher.items() if k != "weights_path"}
        h = schema.sha256_bytes
        return {
            "schema_version": str(schema.SCHEMA_VERSION),
            "layout": h(schema.canonical_json(self.layout.to_dict())),
            "frames": h(schema.canonical_json([self.frame_tokens, self.frame_logs,
                                               np.asarray(self.frame_log_index).tolist(),
                                               np.asarray(self.timestamp).tolist()])),
            "frame_arrays": h(b"".join(np.ascontiguousarray(a).tobytes() for a in (
                np.asarray(self.global_pose, np.float64), np.asarray(self.ego_status, np.float32),
                np.asarray(self.intrinsics, np.float32), np.asarray(self.cam2ego, np.float32)))),
            "samples": h(schema.canonical_json([self.samples.token, self.samples.log]) + b"".join(
                np.ascontiguousarray(a).tobytes() for a in (
                    np.asarray(self.samples.frame_indices, np.int32), np.asarray(self.samples.command, np.int8),
                    np.asarray(self.samples.trajectory, np.float32)))),
            "teacher": h(schema.canonical_json(teacher)),
            "preprocess": h(schema.canonical_json(self.preprocess)),
            "build_config": h(schema.canonical_json(self.build_config)),
        }

    def fingerprint(self) -> str:
        return schema.sha256_bytes(schema.canonical_json(self.fingerprint_fields()))

    def attributes(self) -> dict[str, Any]:
        attrs = {
            schema.ATTR_FORMAT: schema.FORMAT_NAME,
            schema.ATTR_SCHEMA_VERSION: schema.SCHEMA_VERSION,
            schema.ATTR_LAYOUT: self.layout.to_dict(),
            schema.ATTR_PREPROCESS: self.preprocess,
            schema.ATTR_TEACHER: self.teacher,
            schema.ATTR_BUILD_CONFIG: self.build_config,
            schema.ATTR_SOURCE: self.source,
            schema.ATTR_CODE_VERSION: self.code_version,
            schema.ATTR_PLAN_SHA256: self.fingerprint(),
            schema.ATTR_PLAN_FIELDS: self.fingerprint_fields(),
        }
        # Round trip through canonical JSON: sorted keys, plain types -> identical zarr.json from any process.
        import json

        return json.loads(schema.canonical_json(attrs))


# ---- create -------------------------------------------------------------------------------------------------
def _check_writable(path: Path) -> None:
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CacheWriteError(f"cannot create the output's parent directory ({exc.strerror})", path=parent) from None
    if not parent.is_dir():
        raise CacheWriteError("output's parent is not a directory", path=parent)
    if path.exists() and not path.is_dir():
        raise CacheWriteError("output exists and is not a directory", path=path)
    # Probe by writing: os.access says yes to root and knows nothing of read-only mounts or full disks.
    for folder in (parent, path) if path.is_dir() else (parent,):
        probe = folder / f".wam-cache-write-probe-{uuid.uuid4().hex[:12]}"
        try:
            probe.write_bytes(b"")
        except OSError as exc:
            raise CacheWriteError(f"output location is not writable ({exc.strerror})", path=folder) from None
        probe.unlink(missing_ok=True)


def check_output_writable(path: str | Path) -> None:
    """Fail at once (before any planning) if a cache cannot be written at ``path``."""
    path = Path(path)
    _check_writable(path)
    if path.is_dir() and not (path / "zarr.json").exists() and any(path.iterdir()):
        raise CacheWriteError("output directory exists, is not empty and is not a cache; choose another --out",
                              path=path)


def _create_array(group: zarr.Group, spec: schema.ArraySpec) -> zarr.Array:
    compressors = None if spec.compressor == "none" else ZstdCodec(level=spec.zstd_level)
    return group.create_array(
        spec.name,
        shape=spec.shape,
        dtype=spec.dtype,
        chunks=spec.chunks,
        shards=spec.shards,
        compressors=compressors,
        fill_value=spec.fill_value,
        dimension_names=spec.dimension_names,
        config={"write_empty_chunks": True},  # (runtime only; CacheWriter sets it again when it opens)
    )


def _write_new_store(tmp: Path, plan: CachePlan) -> None:
    L = plan.layout
    group = zarr.open_group(str(tmp), mode="w-", zarr_format=3, attributes=plan.attributes())
    specs = schema.array_specs(L)
    for spec in specs.values():
        _create_array(group, spec)
    data = {
        schema.INTRINSICS: np.asarray(plan.intrinsics, np.float32),
        schema.CAM2EGO: np.asarray(plan.cam2ego, np.float32),
        schema.EGO_STATUS: np.asarray(plan.ego_status, np.float32),
        schema.GLOBAL_POSE: np.asarray(plan.global_pose, np.float64),
        schema.TIMESTAMP: np.asarray(plan.timestamp, np.int64),
        schema.SAMPLE_FRAMES: np.asarray(plan.samples.frame_indices, np.int32),
        schema.SAMPLE_TRAJECTORY: np.asarray(plan.samples.trajectory, np.float32),
        schema.SAMPLE_COMMAND: np.asarray(plan.samples.command, np.int8),
    }
    for name, value in data.items():
        if value.size:
            group[name][...] = value
    write_samples_table(tmp, plan.samples, L.frame_offsets)
    F = L.num_frames
    write_frames_table(
        tmp,
        FrameTable(
            token=list(plan.frame_tokens),
            log=list(plan.frame_logs),
            log_index=np.asarray(plan.frame_log_index, np.int32),
            timestamp=np.asarray(plan.timestamp, np.int64),
            shard=(np.arange(F) // L.frames_per_shard).astype(np.int32),
            valid=np.zeros(F, bool),
            reason=[PENDING] * F,
        ),
    )
    (tmp / schema.DONE_DIR).mkdir()


def check_plan(path: str | Path, plan: CachePlan) -> None:
    """Raise CachePlanMismatchError naming the differing fields if the store was created from another plan."""
    group = open_root(path, mode="r")
    attrs = group.attrs.asdict()
    if attrs[schema.ATTR_PLAN_SHA256] == plan.fingerprint():
        return
    theirs = attrs.get(schema.ATTR_PLAN_FIELDS, {})
    ours = plan.fingerprint_fields()
    differ = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
    raise CachePlanMismatchError(
        f"a cache built from a different plan already exists here (differs in: {', '.join(differ)}); "
        "use another --out or delete it",
        path=path,
        expected=attrs[schema.ATTR_PLAN_SHA256][:16],
        actual=plan.fingerprint()[:16],
    )


def create_store(path: str | Path, plan: CachePlan) -> bool:
    """Create the store at ``path`` from ``plan`` unless it exists. Returns True if this call created it.
    Safe to call from many processes at once; all of them end with the same store."""
    path = Path(path)
    _check_writable(path)
    if (path / "zarr.json").exists():
        check_plan(path, plan)
        return False
    if path.is_dir() and any(path.iterdir()):
        raise CacheWriteError("output directory exists, is not empty and is not a cache", path=path)
    tmp = path.parent / f".{path.name}.creating-{uuid.uuid4().hex[:12]}"
    try:
        _write_new_store(tmp, plan)
        try:
            # POSIX rename: atomic; replaces an empty directory, fails if another creator got there first.
            os.rename(tmp, path)
            return True
        except OSError as exc:
            if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST) or not (path / "zarr.json").exists():
                raise CacheWriteError(f"cannot move the new store into place ({exc.strerror})", path=path) from None
        check_plan(path, plan)
        return False
    except OSError as exc:
        if isinstance(exc, CacheError):
            raise
        raise CacheWriteError(f"cannot create the store ({exc})", path=path) from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


# ---- shards -------------------------------------------------------------------------------------------------
def finite_frames(features: np.ndarray) -> np.ndarray:
    """(n,) bool: frame i of ``features`` (n, ...) has no NaN/inf. float16 via the exponent bits (an all-ones
    exponent is inf or NaN), ~3x faster than np.isfinite, which converts every value."""
    n = len(features)
    if features.dtype == np.float16:
        bits = np.ascontiguousarray(features).view(np.uint16).reshape(n, -1)
        return ((bits & 0x7C00) != 0x7C00).all(axis=1)
    return np.isfinite(features.reshape(n, -1)).all(axis=1)


def load_marker(path: str | Path, shard: int, plan_sha256: str) -> dict[str, Any] | None:
    """Shard ``shard``'s done marker, or None if the shard is not done (no marker, or one written for
    another plan)."""
    p = Path(path) / schema.done_marker_name(shard)
    if not p.exists():
        return None
    try:
        marker = read_json(p)
    except CacheError:
        return None  # a torn marker cannot exist (atomic rename), but a hand-edited one means "not done"
    if not isinstance(marker, dict) or marker.get("plan_sha256") != plan_sha256 or marker.get("shard") != shard:
        return None
    return marker


class CacheWriter:
    """Writes whole shards of an existing store (``mode r+``); never changes metadata."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.group = open_root(self.path, mode="r+")
        self.layout = read_layout(self.group)
        self.specs = schema.array_specs(self.layout)
        self.plan_sha256 = self.group.attrs[schema.ATTR_PLAN_SHA256]
        # write_empty_chunks is a runtime setting, not stored metadata: set it on every open. Every inner
        # chunk is then stored, even a frame that is all fill value, so a shard object always exists.
        self._arrays = {name: open_array(self.group, name, self.path).with_config({"write_empty_chunks": True})
                        for name in schema.SHARD_ARRAYS}
        self._tokens: list[str] | None = None

    @property
    def num_shards(self) -> int:
        return self.layout.num_shards

    @property
    def frame_tokens(self) -> list[str]:
        if self._tokens is None:
            self._tokens = read_frames_table(self.path).token
        return self._tokens

    def marker_path(self, shard: int) -> Path:
        return self.path / schema.done_marker_name(shard)

    def read_marker(self, shard: int) -> dict[str, Any] | None:
        return load_marker(self.path, shard, self.plan_sha256)

    def is_done(self, shard: int) -> bool:
        return self.read_marker(shard) is not None

    def done_shards(self) -> list[int]:
        return [k for k in range(self.num_shards) if self.is_done(k)]

    def shard_files(self, shard: int) -> dict[str, Path]:
        return {name: self.path / schema.shard_chunk_key(self.specs[name], shard) for name in schema.SHARD_ARRAYS}

    def write_shard(
        self,
        shard: int,
        images: np.ndarray,  # (n, M, H, W, 3) uint8
        features: np.ndarray,  # (n, M, S, D)
        statuses: list[FrameStatus],
        writer_info: dict[str, Any] | None = None,
        check_finite: bool = True,
    ) -> dict[str, Any]:
        """Write shard ``shard`` whole (one assignment per array), then its done marker. Features of invalid
        frames are stored as NaN; valid frames must have finite features (``check_finite=False`` skips the
        test for callers that just made it on these very arrays)."""
        start, stop = self.layout.shard_range(shard)
        n = stop - start
        L = self.layout
        H, W = L.image_hw
        want_img = (n, L.num_cameras, H, W, 3)
        want_feat = (n, L.num_cameras, L.num_patches, L.feature_dim)
        if images.shape != want_img or images.dtype != np.uint8:
            raise CacheLayoutError(f"shard {shard}: images do not match the layout", path=self.path,
                                   expected=(want_img, "uint8"), actual=(images.shape, str(images.dtype)))
        if features.shape != want_feat:
            raise CacheLayoutError(f"shard {shard}: features do not match the layout", path=self.path,
                                   expected=want_feat, actual=features.shape)
        if len(statuses) != n:
            raise CacheLayoutError(f"shard {shard}: one status per frame needed", path=self.path,
                                   expected=n, actual=len(statuses))
        valid = np.array([s.valid for s in statuses], bool)
        feats = np.asarray(features, dtype=L.feature_dtype)
        if (~valid).any():
            feats = feats.copy() if feats is features else feats
            feats[~valid] = np.nan
        if check_finite:
            bad = [start + i for i in np.flatnonzero(valid & ~finite_frames(feats))]
            if bad:
                raise CacheLayoutError(f"shard {shard}: frames marked valid have non-finite features",
                                       path=self.path, expected="finite", actual=f"frames {bad[:5]}")
        # A marker left from an earlier write would vouch for data we are about to replace.
        self.marker_path(shard).unlink(missing_ok=True)
        # zarr 3.1.6 merges every sharded write into the existing shard object (it reads and decodes it
        # first, even when the write covers the whole shard). Remove ours first: a rewrite then never reads
        # a stale or damaged object, and the bytes depend only on the data.
        for p in self.shard_files(shard).values():
            p.unlink(missing_ok=True)
        self._arrays[schema.IMAGES][start:stop] = images
        self._arrays[schema.FEATURES][start:stop] = feats
        self._arrays[schema.FRAME_VALID][start:stop] = valid
        files = {}
        for name, p in self.shard_files(shard).items():
            files[name] = {"key": p.relative_to(self.path).as_posix(), "crc32c": crc32c_file(p),
                           "bytes": p.stat().st_size}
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
        atomic_write_json(self.marker_path(shard), marker)
        return marker


# ---- finalize -----------------------------------------------------------------------------------------------
def _build_report(frames: FrameTable, samples: SampleTable, frame_valid: np.ndarray) -> dict[str, Any]:
    reasons = Counter(frames.reason)
    invalid = [
        {"frame": i, "token": frames.token[i], "log": frames.log[i], "reason": frames.reason[i],
         "detail": frames.detail[i]}
        for i in range(len(frames))
        if frames.reason[i] in schema.ERROR_REASONS
    ]
    fi = samples.frame_indices
    exists = fi >= 0
    ok = exists & frame_valid[np.where(exists, fi, 0)] if len(fi) else np.zeros((0, 0), bool)
    cur = samples.current_frame
    return {
        "schema_version": schema.SCHEMA_VERSION,
        "num_frames": len(frames),
        "num_valid_frames": int(np.sum(frames.valid)),
        "num_invalid_frames": int(len(frames) - np.sum(frames.valid)),
        "num_frames_without_images": int(reasons.get(schema.REASON_NO_IMAGES, 0)),
        "num_bad_input_frames": len(invalid),
        "frames_by_reason": dict(sorted(reasons.items())),
        "bad_input_frames": invalid,
        "num_samples": len(samples),
        "num_samples_with_masked_frames": int((~ok).any(axis=1).sum()) if len(fi) else 0,
        "num_samples_with_invalid_current_frame": int((~frame_valid[cur]).sum()) if len(cur) else 0,
        "num_samples_with_nonfinite_trajectory": int((~np.isfinite(samples.trajectory).all(axis=(1, 2))).sum()),
    }


def _remove_stale_temporaries(path: Path) -> None:
    """Leftovers of killed processes (only safe once every shard is done: no writer is active).
    zarr's LocalStore writes "<key>.<uuid>.partial" then renames; a killed creator leaves its temp store."""
    for name in schema.SHARD_ARRAYS:
        for p in (path / name).rglob("*.partial"):
            p.unlink(missing_ok=True)
    for p in path.parent.glob(f".{path.name}.creating-*"):
        shutil.rmtree(p, ignore_errors=True)


def finalize(path: str | Path) -> dict[str, Any]:
    """Check every shard is done, write the frame table and build report, consolidate metadata and write
    ``manifest.json`` last. Idempotent; raises CacheIncompleteError naming the shards not done."""
    w = CacheWriter(path)
    markers = {k: w.read_marker(k) for k in range(w.num_shards)}
    missing = [k for k, m in markers.items() if m is None]
    if missing:
        shown = ", ".join(map(str, missing[:20])) + (" ..." if len(missing) > 20 else "")
        raise CacheIncompleteError(f"{len(missing)} of {w.num_shards} shards are not done (shards {shown}); "
                                   "run the build for them, then finalize", path=w.path)
    frames = read_frames_table(w.path)
    samples = read_samples_table(w.path)
    valid = np.zeros(len(frames), bool)
    reason = list(frames.reason)
    detail = list(frames.detail)
    for k, m in markers.items():
        a, b = m["start"], m["stop"]
        if m["tokens"] != frames.token[a:b]:
            raise CacheError(f"shard {k} marker tokens do not match the frame table", path=w.marker_path(k))
        valid[a:b] = m["valid"]
        reason[a:b] = m["reason"]
        detail[a:b] = m["detail"]
    frames = FrameTable(token=frames.token, log=frames.log, log_index=frames.log_index,
                        timestamp=frames.timestamp, shard=frames.shard, valid=valid, reason=reason, detail=detail)
    write_frames_table(w.path, frames)
    report = _build_report(frames, samples, valid)
    atomic_write_json(w.path / schema.BUILD_REPORT, report)
    _remove_stale_temporaries(w.path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=UserWarning)  # "consolidated metadata is not in the v3 spec"
        zarr.consolidate_metadata(str(w.path))
    attrs = w.group.attrs.asdict()
    manifest = {
        "format": schema.FORMAT_NAME,
        "schema_version": schema.SCHEMA_VERSION,
        "plan_sha256": w.plan_sha256,
        "code_version": attrs.get(schema.ATTR_CODE_VERSION),
        "num_frames": w.layout.num_frames,
        "num_samples": w.layout.num_samples,
        "num_shards": w.num_shards,
        "num_valid_frames": report["num_valid_frames"],
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "finalized_on": socket.gethostname(),
        "shards": {str(k): {n: f["crc32c"] for n, f in m["files"].items()} for k, m in markers.items()},
    }
    atomic_write_json(w.path / schema.MANIFEST, manifest)
    return manifest


def is_finalized(path: str | Path) -> bool:
    return (Path(path) / schema.MANIFEST).is_file()


def shards_for_process(num_shards: int, num_processes: int, process_index: int) -> list[int]:
    """Shards owned by process ``process_index`` of ``num_processes``: round-robin, ``k % N == K`` (keeps the
    processes' loads even when some logs are longer or slower to decode than others)."""
    if num_processes < 1:
        raise ValueError(f"num_shards (processes) must be >= 1, got {num_processes}")
    if not 0 <= process_index < num_processes:
        raise ValueError(f"shard_index must be in [0, {num_processes}), got {process_index}")
    return [k for k in range(num_shards) if k % num_processes == process_index]
