"""Writing a cache: create from a plan, fill whole shards, finalize.

Safe for many independent processes (a Slurm array, Ray tasks) writing one store, on a local file system or
on object storage (``cache.location``):

* ``create_store`` builds the complete metadata and plan-owned arrays in a private temp directory and moves
  it into place: a rename on a local file system (exactly one creator wins), an upload with the root
  ``zarr.json`` last on object storage (a conditional-PUT claim keeps creators with different plans apart).
  Every other process finds the store and checks that it was created from the same plan (``plan_sha256``).
  The bytes are a pure function of the plan, so it does not matter which process creates it.
* ``CacheWriter.write_shard`` encodes one shard of every shard-owned array in memory (one assignment per
  array, the codecs of the store's own metadata), stores each shard object whole (local: temp file + rename;
  object storage: one PUT) with the CRC-32C of its bytes, then writes the done marker
  ``_done/shard_XXXXX.json``. A shard without a marker is partial and is simply rewritten on resume;
  whole-shard overwrites are idempotent, which is what at-least-once retries (Ray, Slurm requeue) need.
* ``finalize`` checks every shard is done, writes the frame table with per-frame status and the build
  report, consolidates the Zarr metadata and writes ``manifest.json`` last: the completion marker.
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import os
import shutil
import socket
import tempfile
import time
import uuid
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import google_crc32c
import numpy as np
import zarr
from zarr.codecs import ZstdCodec
from zarr.storage import MemoryStore

from cache import schema
from cache._ranges import frame_shard_buffers
from cache._store import open_array, open_root, read_layout
from cache.errors import (
    CacheError,
    CacheIncompleteError,
    CacheLayoutError,
    CachePlanMismatchError,
    CacheWriteError,
)
from cache.index import FrameTable, SampleTable, read_frames_table, read_samples_table, write_frames_table, write_samples_table
from cache.location import CacheLocation, as_location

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
def _json_bytes(obj: Any) -> bytes:
    return (json.dumps(obj, indent=1, sort_keys=True, allow_nan=True) + "\n").encode()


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


def _foreign_files(loc: CacheLocation) -> list[str]:
    """Files at a remote output that are not a creation in progress (a store without its root zarr.json)."""
    return [k for k in loc.list_files() if k != schema.CREATE_CLAIM]


def check_output_writable(path: str | Path | CacheLocation) -> None:
    """Fail at once (before any planning) if a cache cannot be written at ``path`` (a directory or a URL)."""
    loc = as_location(path)
    if not loc.is_local:
        loc.check_writable()
        if not loc.isfile("zarr.json") and not loc.isfile(schema.CREATE_CLAIM) and _foreign_files(loc):
            raise CacheWriteError("output prefix holds objects and is not a cache; choose another --out",
                                  path=loc.display())
        return
    path = loc.path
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


def _plain(value: Any) -> Any:
    """``value`` as it reads back from the store's JSON attributes (tuples become lists)."""
    return json.loads(schema.canonical_json(value))


def check_plan(path: str | Path | CacheLocation, plan: CachePlan) -> None:
    """Raise CachePlanMismatchError naming the differing fields if the store was created from another plan."""
    loc = as_location(path)
    group = open_root(loc, mode="r")
    attrs = group.attrs.asdict()
    if attrs[schema.ATTR_PLAN_SHA256] == plan.fingerprint():
        return
    theirs = attrs.get(schema.ATTR_PLAN_FIELDS, {})
    ours = plan.fingerprint_fields()
    differ = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
    # The settings-like fields are stored whole: name the keys that differ and both values.
    mine = _plain({schema.ATTR_LAYOUT: plan.layout.to_dict(), schema.ATTR_PREPROCESS: plan.preprocess,
                   schema.ATTR_BUILD_CONFIG: plan.build_config})  # as the store's attributes read back
    named = []
    for k in differ:
        stored, asked = attrs.get(k), mine.get(k)
        if isinstance(stored, dict) and isinstance(asked, dict):
            keys = sorted(x for x in set(stored) | set(asked) if stored.get(x) != asked.get(x))
            named += [f"{k}.{x} (stored {stored.get(x)!r}, this build {asked.get(x)!r})" for x in keys] or [k]
        else:
            named.append(k)
    raise CachePlanMismatchError(
        f"a cache built from a different plan already exists here (differs in: {', '.join(named)}); "
        "use another --out or delete it",
        path=loc.display(),
        expected=attrs[schema.ATTR_PLAN_SHA256][:16],
        actual=plan.fingerprint()[:16],
    )


CREATE_WAIT_S = 120.0
"""Object storage: how long a process that lost the creation claim to a creator with the same plan waits for
that creator's root zarr.json before it uploads the (identical) store itself."""


def _upload_tree(loc: CacheLocation, tmp: Path) -> None:
    """Upload a store built in ``tmp``: every file, the root zarr.json last (its presence means "store exists")."""
    files = {p.relative_to(tmp).as_posix(): p for p in sorted(tmp.rglob("*")) if p.is_file()}
    root = files.pop("zarr.json")
    try:
        loc.fs.pipe({loc.key(k): p.read_bytes() for k, p in files.items()})  # concurrent PUTs
    except OSError as exc:
        raise CacheWriteError(f"cannot upload the new store ({type(exc).__name__}: {exc})", path=loc.display()) from exc
    loc.write_bytes("zarr.json", root.read_bytes())


def _create_remote(loc: CacheLocation, plan: CachePlan) -> bool:
    if loc.isfile("zarr.json"):
        check_plan(loc, plan)
        return False
    ours = plan.fingerprint()
    claim = {"plan_sha256": ours, "host": socket.gethostname(), "pid": os.getpid(),
             "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    if not loc.create_bytes(schema.CREATE_CLAIM, _json_bytes(claim)):
        # Another process is uploading a store here. Refuse a different plan before writing anything; with
        # the same plan wait for it (the bytes would be the same), and take over if it failed or never finishes.
        deadline = time.monotonic() + CREATE_WAIT_S
        while True:
            if loc.isfile("zarr.json"):
                check_plan(loc, plan)
                return False
            try:
                theirs = json.loads(loc.read_bytes(schema.CREATE_CLAIM))
            except (CacheError, ValueError):
                theirs = None  # finished meanwhile (claim removed) or unreadable: look again
            if theirs is not None and theirs.get("plan_sha256") != ours:
                raise CachePlanMismatchError(
                    f"another process ({theirs.get('host')}, pid {theirs.get('pid')}) is creating a cache from a "
                    "different plan here; use another --out", path=loc.display(),
                    expected=str(theirs.get("plan_sha256"))[:16], actual=ours[:16])
            if (theirs or {}).get("failed") or time.monotonic() > deadline or _claim_age_s(theirs) > CREATE_WAIT_S:
                break  # that creator failed or died: upload the (identical) store ourselves
            time.sleep(0.5)
    elif _foreign_files(loc):
        loc.delete(schema.CREATE_CLAIM)
        raise CacheWriteError("output prefix holds objects and is not a cache; choose another --out",
                              path=loc.display())
    try:
        with tempfile.TemporaryDirectory(prefix="wam-cache-create-") as d:
            tmp = Path(d) / "store.zarr"
            _write_new_store(tmp, plan)
            _upload_tree(loc, tmp)
    except BaseException:
        # Leave a claim saying so: the next creator with this plan takes over at once (the objects already
        # uploaded are its own bytes), one with another plan is still refused.
        try:
            loc.write_bytes(schema.CREATE_CLAIM, _json_bytes({**claim, "failed": True}))
        except CacheError:
            pass
        raise
    loc.delete(schema.CREATE_CLAIM)
    check_plan(loc, plan)
    return True


def _claim_age_s(claim: dict[str, Any] | None) -> float:
    try:
        made = _dt.datetime.fromisoformat(str((claim or {})["created_utc"]))
    except (KeyError, ValueError):
        return 0.0
    return (_dt.datetime.now(_dt.timezone.utc) - made).total_seconds()


def create_store(path: str | Path | CacheLocation, plan: CachePlan) -> bool:
    """Create the store at ``path`` (a directory, a URL or a CacheLocation) from ``plan`` unless it exists.
    Returns True if this call created it. Safe to call from many processes at once; all of them end with the
    same store."""
    loc = as_location(path)
    if not loc.is_local:
        return _create_remote(loc, plan)
    path = loc.path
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


def _parse_marker(data: bytes | None, shard: int, plan_sha256: str) -> dict[str, Any] | None:
    if data is None:
        return None
    try:
        marker = json.loads(data)
    except ValueError:
        return None  # a torn marker cannot exist (atomic writes), but a hand-edited one means "not done"
    if not isinstance(marker, dict) or marker.get("plan_sha256") != plan_sha256 or marker.get("shard") != shard:
        return None
    return marker


def load_marker(path: str | Path | CacheLocation, shard: int, plan_sha256: str) -> dict[str, Any] | None:
    """Shard ``shard``'s done marker, or None if the shard is not done (no marker, or one written for
    another plan)."""
    key = schema.done_marker_name(shard)
    return _parse_marker(as_location(path).read_many([key])[key], shard, plan_sha256)


def load_markers(path: str | Path | CacheLocation, num_shards: int, plan_sha256: str) -> dict[int, dict[str, Any]]:
    """Every valid done marker of the store: one listing and concurrent reads (object storage: a few requests
    instead of one per shard)."""
    loc = as_location(path)
    keys = {}
    for key in loc.list_files(schema.DONE_DIR):
        k = schema.shard_of_record(key)
        if k is not None and 0 <= k < num_shards:
            keys[k] = key
    got = loc.read_many(keys.values())
    out = {}
    for k, key in sorted(keys.items()):
        m = _parse_marker(got[key], k, plan_sha256)
        if m is not None:
            out[k] = m
    return out


def load_failures(path: str | Path | CacheLocation) -> dict[int, dict[str, Any]]:
    """Records of shards that kept failing (``_failed/``), by shard."""
    loc = as_location(path)
    keys = {schema.shard_of_record(k): k for k in loc.list_files(schema.FAILED_DIR)}
    keys.pop(None, None)
    got = loc.read_many(keys.values())
    out = {}
    for k, key in sorted(keys.items()):
        try:
            out[k] = json.loads(got[key]) if got[key] is not None else None
        except ValueError:
            out[k] = {"shard": k, "error": "unreadable failure record"}
    return {k: v for k, v in out.items() if v is not None}


def _encode_shard(specs: dict[str, schema.ArraySpec], shard: int, start: int, stop: int,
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
        z = _create_array(group, spec).with_config({"write_empty_chunks": True})
        z[start:stop] = arr
        key = schema.shard_chunk_key(spec, shard)
        out[name] = mem[key].as_numpy_array().view(np.uint8).reshape(-1)
    return out


def decode_shard(spec: schema.ArraySpec, shard: int, start: int, stop: int, data: bytes) -> np.ndarray:
    """Frames ``[start, stop)`` of a shard-owned array decoded from its stored shard object ``data`` (the
    inverse of the writer's encoding; verify decodes the very bytes it checksummed, reading each object once)."""
    from zarr.core.buffer import default_buffer_prototype

    mem: dict = {}
    group = zarr.open_group(store=MemoryStore(store_dict=mem), mode="w", zarr_format=3)
    z = _create_array(group, spec)
    mem[schema.shard_chunk_key(spec, shard)] = default_buffer_prototype().buffer.from_bytes(data)
    return z[start:stop]


def _crc32c_buffers(buffers: list) -> str:
    """CRC-32C of the concatenation of ``buffers`` (the object as stored) as 8 hex digits."""
    crc = 0
    for b in buffers:
        crc = google_crc32c.extend(crc, memoryview(b))
    return f"{crc & 0xFFFFFFFF:08x}"


class CacheWriter:
    """Writes whole shards of an existing store (a directory, a URL or a CacheLocation); never changes
    metadata."""

    def __init__(self, path: str | Path | CacheLocation):
        self.location = as_location(path)
        self.path = self.location.path if self.location.is_local else self.location.url  # for messages
        self.group = open_root(self.location, mode="r+")
        self.layout = read_layout(self.group)
        self.specs = schema.array_specs(self.layout)
        self.plan_sha256 = self.group.attrs[schema.ATTR_PLAN_SHA256]
        # Present (the layout check); shard objects are encoded in memory (frame_shard_buffers, or zarr).
        self._metadata = {name: open_array(self.group, name, self.path).metadata.to_dict()
                          for name in schema.SHARD_ARRAYS}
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
        return {name: schema.shard_chunk_key(self.specs[name], shard) for name in schema.SHARD_ARRAYS}

    def shard_files(self, shard: int) -> dict[str, Path]:
        """Paths of shard ``shard``'s objects in a local store, by array."""
        if not self.location.is_local:
            raise CacheError("shard_files() is for local stores; use shard_keys()", path=self.path)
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
            out.update({k: [v] for k, v in _encode_shard(self.specs, shard, start, stop, rest).items()})
        return out

    def record_failure(self, shard: int, record: dict[str, Any]) -> None:
        """Note that ``shard`` could not be built (``_failed/``); the next successful write removes it."""
        a, b = self.layout.shard_range(shard)
        self.location.write_bytes(schema.failed_record_name(shard),
                                  _json_bytes({"shard": shard, "start": a, "stop": b, **record}))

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
        if (~valid).any() and not np.isnan(feats[~valid]).all():
            feats = feats.copy() if feats is features else feats  # never change the caller's array
            feats[~valid] = np.nan
        if check_finite:
            bad = [start + i for i in np.flatnonzero(valid & ~finite_frames(feats))]
            if bad:
                raise CacheLayoutError(f"shard {shard}: frames marked valid have non-finite features",
                                       path=self.path, expected="finite", actual=f"frames {bad[:5]}")
        loc = self.location
        # A marker left from an earlier write would vouch for data we are about to replace.
        loc.delete(schema.done_marker_name(shard))
        objects = self._encode(shard, start, stop,
                               {schema.IMAGES: images, schema.FEATURES: feats, schema.FRAME_VALID: valid})
        files = {}
        for name, key in self.shard_keys(shard).items():
            bufs = objects[name]
            loc.write_bytes(key, bufs)  # whole object: temp file + rename, or one PUT
            files[name] = {"key": key, "crc32c": _crc32c_buffers(bufs), "bytes": sum(b.nbytes for b in bufs)}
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
        loc.write_bytes(schema.done_marker_name(shard), _json_bytes(marker))
        loc.delete(schema.failed_record_name(shard))
        return marker


# ---- reports and finalize -----------------------------------------------------------------------------------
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


def write_progress_report(path: str | Path | CacheLocation) -> dict[str, Any]:
    """``build_report.json`` of an unfinished store: shards done and failed (``failed_shards``, with the last
    error of each), frame statuses of the done shards (``pending`` for the rest). ``finalize`` replaces it
    with the complete report. Returns the report."""
    w = CacheWriter(path)
    markers = w.markers()
    failures = load_failures(w.location)
    reasons: Counter = Counter()
    bad: list[dict[str, Any]] = []
    tokens = None
    for k, m in markers.items():
        reasons.update(m["reason"])
        for i, (r, d) in enumerate(zip(m["reason"], m["detail"])):
            if r in schema.ERROR_REASONS:
                tokens = tokens if tokens is not None else w.frame_tokens
                f = m["start"] + i
                bad.append({"frame": f, "token": tokens[f], "reason": r, "detail": d})
    done_frames = sum(m["stop"] - m["start"] for m in markers.values())
    if w.layout.num_frames - done_frames:
        reasons[PENDING] = w.layout.num_frames - done_frames
    report = {
        "schema_version": schema.SCHEMA_VERSION,
        "finalized": False,
        "num_frames": w.layout.num_frames,
        "shards_total": w.num_shards,
        "shards_done": len(markers),
        "failed_shards": [failures[k] for k in sorted(failures) if k not in markers],
        "frames_by_reason": dict(sorted(reasons.items())),
        "num_frames_without_images": int(reasons.get(schema.REASON_NO_IMAGES, 0)),
        "num_bad_input_frames": len(bad),
        "bad_input_frames": bad,
    }
    w.location.write_bytes(schema.BUILD_REPORT, _json_bytes(report))
    return report


def _remove_stale_temporaries(loc: CacheLocation) -> None:
    """Leftovers of killed processes (only safe once every shard is done: no writer is active). Local: temp
    files of atomic writes (".<name>.<uuid>.tmp", zarr's "<key>.<uuid>.partial") and a killed creator's temp
    store; object storage has no temporaries, only a creation claim a killed creator may have left."""
    if not loc.is_local:
        loc.delete(schema.CREATE_CLAIM)
        return
    path = loc.path
    for name in schema.SHARD_ARRAYS:
        for p in (path / name).rglob("*.partial"):
            p.unlink(missing_ok=True)
        for p in (path / name).rglob(".*.tmp"):
            p.unlink(missing_ok=True)
    for p in path.parent.glob(f".{path.name}.creating-*"):
        shutil.rmtree(p, ignore_errors=True)


def finalize(path: str | Path | CacheLocation) -> dict[str, Any]:
    """Check every shard is done, write the frame table and build report, consolidate metadata and write
    ``manifest.json`` last. Idempotent; raises CacheIncompleteError naming the shards not done."""
    w = CacheWriter(path)
    loc = w.location
    found = w.markers()
    missing = [k for k in range(w.num_shards) if k not in found]
    if missing:
        shown = ", ".join(map(str, missing[:20])) + (" ..." if len(missing) > 20 else "")
        failed = sorted(set(load_failures(loc)) & set(missing))
        why = f"; {len(failed)} of them failed in the build (see {schema.BUILD_REPORT})" if failed else ""
        raise CacheIncompleteError(f"{len(missing)} of {w.num_shards} shards are not done (shards {shown}){why}; "
                                   "run the build for them, then finalize", path=w.path)
    markers = {k: found[k] for k in range(w.num_shards)}
    frames = read_frames_table(loc)
    samples = read_samples_table(loc)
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
    write_frames_table(loc, frames)
    report = _build_report(frames, samples, valid)
    loc.write_bytes(schema.BUILD_REPORT, _json_bytes(report))
    _remove_stale_temporaries(loc)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=UserWarning)  # "consolidated metadata is not in the v3 spec"
        zarr.consolidate_metadata(str(loc.path) if loc.is_local else loc.zarr_store(read_only=False))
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
    loc.write_bytes(schema.MANIFEST, _json_bytes(manifest))
    return manifest


def is_finalized(path: str | Path | CacheLocation) -> bool:
    return as_location(path).isfile(schema.MANIFEST)


def shards_for_process(num_shards: int, num_processes: int, process_index: int) -> list[int]:
    """Shards owned by process ``process_index`` of ``num_processes``: round-robin, ``k % N == K`` (keeps the
    processes' loads even when some logs are longer or slower to decode than others)."""
    if num_processes < 1:
        raise ValueError(f"num_shards (processes) must be >= 1, got {num_processes}")
    if not 0 <= process_index < num_processes:
        raise ValueError(f"shard_index must be in [0, {num_processes}), got {process_index}")
    return [k for k in range(num_shards) if k % num_processes == process_index]
