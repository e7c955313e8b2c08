"""``verify``: is a cache whole and self-consistent?

Checks, each reported with the shard/frame/sample it concerns:

* the store opens, has the expected schema version and is finalized (``manifest.json``);
* every shard has its done marker and the CRC-32C of every stored shard object matches the marker;
* (schema version 2 on) every frame's chunk of ``images``/``features`` matches its own CRC-32C, reported by
  frame; a store of version 1 has no chunk checksums and is reported as unchecked;
* features are finite on every frame marked valid, and ``frame_valid`` agrees with the markers and the
  frame table (a store built without a teacher has no features: it is checked for everything else);
* every chunk of every small array (``frame_valid`` and the plan-owned arrays) can be read and decoded;
* index consistency: the frame table has one row per frame, in (log, timestamp) order, with the tokens the
  markers recorded and the timestamps of the ``timestamp`` array; the sample table matches the
  ``sample_frames`` / ``sample_trajectory`` / ``sample_command`` arrays; every sample frame reference is in
  range, lies in the sample's own log, and offset 0 is the sample's own token.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, TypeVar

import numpy as np
import zarr

from cache import schema
from cache._store import damaged_chunks, open_array, open_root, read_attr, read_layout, schema_version
from cache.errors import CacheError
from cache.index import FrameTable, SampleTable, read_frames_table, read_samples_table
from cache.location import CacheLocation, as_location
from cache.records import load_markers
from cache.shard_format import (CRC_NBYTES, EMPTY_ENTRY, crc32c_buffers, decode_shard, finite_frames,
                                parse_shard_index, shard_index_nbytes)
from wamcore.progress import Progress

_Table = TypeVar("_Table")


@dataclass
class Problem:
    check: str  # "store", "shard", "features", "arrays", "frames", "samples"
    message: str

    def __str__(self) -> str:
        return f"[{self.check}] {self.message}"


@dataclass
class VerifyReport:
    path: str
    problems: list[Problem] = field(default_factory=list)
    shards_total: int = 0
    shards_checked: int = 0
    frames_checked: int = 0
    samples_checked: int = 0
    finalized: bool = False
    chunk_checksums: bool = True  # False: a store of a schema version without them (its chunks are unchecked)
    features: bool = True  # False: a store built without a teacher (no features array to check)

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, check: str, message: str) -> None:
        self.problems.append(Problem(check, message))

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "ok": self.ok,
            "finalized": self.finalized,
            "chunk_checksums": "crc32c" if self.chunk_checksums else "unchecked",
            "features": "present" if self.features else "none",
            "shards_total": self.shards_total,
            "shards_checked": self.shards_checked,
            "frames_checked": self.frames_checked,
            "samples_checked": self.samples_checked,
            "problems": [{"check": p.check, "message": p.message} for p in self.problems],
        }

    def summary(self, max_problems: int = 50) -> str:
        head = (f"{self.path}: {'OK' if self.ok else 'FAILED'} — {self.shards_checked}/{self.shards_total} shards, "
                f"{self.frames_checked} frames, {self.samples_checked} samples checked; chunk checksums: "
                + ("crc32c" if self.chunk_checksums else "none (an older schema version: chunks unchecked)")
                + ("" if self.features else "; features: none (built with --teacher none), not checked"))
        lines = [head]
        for p in self.problems[:max_problems]:
            lines.append(f"  {p}")
        if len(self.problems) > max_problems:
            lines.append(f"  ... and {len(self.problems) - max_problems} more problems")
        return "\n".join(lines)


def verify_cache(path: str | Path | CacheLocation, *, check_features: bool = True,
                 progress: bool = False) -> VerifyReport:
    """Run every check and return the report (never raises for a problem in the data; raises CacheError only
    if there is no cache at ``path`` at all). ``path`` is a directory or a URL. Each shard object is read
    once: its CRC-32C is computed and its features decoded from the same bytes. ``check_features=False``
    skips decoding the features (the checksums still cover their bytes); ``progress`` shows shards/s and
    ETA on stderr."""
    loc = as_location(path)
    report = VerifyReport(loc.display())
    group = open_root(loc, mode="r")  # no cache / wrong version -> CacheError, nothing else to check
    layout = read_layout(group)
    plan_sha = read_attr(group, schema.ATTR_PLAN_SHA256, str)
    report.shards_total = layout.num_shards
    report.features = layout.features
    version = schema_version(group)
    report.chunk_checksums = schema.has_chunk_checksums(version)
    report.finalized = loc.isfile(schema.MANIFEST)
    if not report.finalized:
        report.add("store", f"not finalized: {schema.MANIFEST} is missing")
    arrays = _open_arrays(report, group, layout, loc)
    if arrays is None:
        return report  # the checks below index these arrays by the layout
    frames = _read_table(report, "frames", read_frames_table, loc)
    samples = _read_table(report, "samples", read_samples_table, loc)
    small = _read_small_arrays(report, arrays)
    fv = small[schema.FRAME_VALID]
    frame_valid = None if fv is None else np.asarray(fv, bool)
    markers = load_markers(loc, layout.num_shards, plan_sha)
    bar = Progress(layout.num_shards, "verify", unit="shards", enabled=progress)
    for k in range(layout.num_shards):
        _check_shard(report, loc, layout, version, k, markers.get(k), frame_valid, frames, check_features)
        bar.update(1)  # a shard without a marker is checked too: the bar must reach the total
    bar.close()
    if frames is not None:
        _check_frame_table(report, layout, frames, small, frame_valid)
    sf = small[schema.SAMPLE_FRAMES]
    if samples is not None and sf is not None:
        sf = np.asarray(sf, np.int64)
        _check_sample_table(report, layout, samples, sf, small)
        _check_sample_references(report, layout, samples, frames, sf)
    return report


_SMALL_ARRAYS = (schema.FRAME_VALID, *schema.PLAN_ARRAYS)


def _read_small_arrays(report: VerifyReport, arrays: dict[str, Any]) -> dict[str, np.ndarray | None]:
    """Every small array read whole; None (after reporting each damaged chunk by array and chunk key) for
    one whose chunks do not all decode. Each chunk's CRC-32C is checked by zarr's ``crc32c`` codec (schema
    version 2 on); in older stores a damaged chunk shows only as a failing codec (zstd's frame checks)."""
    out: dict[str, np.ndarray | None] = {}
    for name in _SMALL_ARRAYS:
        try:
            out[name] = np.asarray(arrays[name][...])
            continue
        except Exception:
            out[name] = None
        bad = damaged_chunks(arrays[name]) or [("?", "the array cannot be read")]
        for key, why in bad:
            report.add("arrays", f"array {name}: chunk {name}/{key} cannot be read or decoded ({why})")
    return out


def _open_arrays(report: VerifyReport, group: zarr.Group, layout: schema.CacheLayout,
                 loc: CacheLocation) -> dict[str, Any] | None:
    """Every array of the schema, or None (after reporting why) when one is missing or not the layout's shape."""
    arrays = {}
    specs = schema.array_specs(layout)  # a store without features has every array but ``features``
    for name in specs:
        try:
            arrays[name] = open_array(group, name, loc.display())
        except CacheError as exc:
            report.add("store", str(exc))
    for name, arr in arrays.items():
        if tuple(arr.shape) != specs[name].shape:
            report.add("store", f"array {name} has shape {tuple(arr.shape)}, layout says {specs[name].shape}")
    if len(arrays) != len(specs) or any(tuple(a.shape) != specs[n].shape for n, a in arrays.items()):
        return None
    return arrays


def _read_table(report: VerifyReport, check: str, read: Callable[[CacheLocation], _Table],
                loc: CacheLocation) -> _Table | None:
    """``read(loc)``, or None after reporting the CacheError it raised."""
    try:
        return read(loc)
    except CacheError as exc:
        report.add(check, str(exc))
        return None


def _check_shard(report: VerifyReport, loc: CacheLocation, layout: schema.CacheLayout, version: int, k: int,
                 marker: dict | None, frame_valid: np.ndarray | None, frames: FrameTable | None,
                 check_features: bool) -> None:
    """Shard ``k``: its marker, each object's checksum (and features), frame_valid and the frame tokens."""
    a, b = layout.shard_range(k)
    if marker is None:
        report.add("shard", f"shard {k} (frames {a}-{b - 1}): no valid done marker")
        return
    report.shards_checked += 1
    mvalid = np.asarray(marker.get("valid", []), bool)
    # The array whose values say whether a frame's features are finite: the features, or in an int8 store
    # their token scales (NaN where the features were not computed; the codes are always finite).
    finite_name = schema.FEATURE_SCALE if layout.feature_dtype == "int8" else schema.FEATURES
    features_spec = schema.array_specs(layout, version).get(finite_name)
    per_frame = schema.frame_chunked_arrays(layout)
    for name, f in marker.get("files", {}).items():
        try:
            data = loc.read_bytes(f["key"])
        except CacheError:
            report.add("shard", f"shard {k}: {name} object {f['key']} is missing")
            continue
        if crc32c_buffers([data]) != f.get("crc32c"):
            report.add("shard", f"shard {k}: {name} object {f['key']} checksum mismatch (corrupted or rewritten "
                                "after the shard was marked done)")
            if report.chunk_checksums and name in per_frame:
                _check_frame_chunks(report, layout, name, k, f["key"], data)
        if name == finite_name and features_spec and check_features and mvalid.shape == (b - a,):
            _check_features(report, features_spec, k, a, b, data, mvalid)
        del data
    if not layout.features:
        report.frames_checked += b - a  # every object of the shard checked: there are no features to decode
    if frame_valid is not None and (mvalid.shape != (b - a,) or (mvalid != frame_valid[a:b]).any()):
        report.add("shard", f"shard {k}: frame_valid array disagrees with the done marker")
    if frames is not None and marker.get("tokens") != frames.token[a:b]:
        report.add("frames", f"shard {k}: frame tokens in the marker differ from index/frames.parquet")


def _check_frame_chunks(report: VerifyReport, layout: schema.CacheLayout, name: str, k: int, key: str,
                        data: bytes) -> None:
    """Report each frame of shard ``k`` of ``name`` whose chunk does not match its own CRC-32C (the frames a
    reader would refuse), from the object's bytes ``data``."""
    a, b = layout.shard_range(k)
    n = shard_index_nbytes(layout.frames_per_shard)
    try:
        index = parse_shard_index(data[-n:], layout.frames_per_shard, k, key)
    except CacheError as exc:
        report.add("shard", f"shard {k}: {name} object {key}: {exc}")
        return
    view, bad, absent = memoryview(data), [], []
    for j in range(b - a):
        off, nbytes = (int(v) for v in index[j])
        if off == int(EMPTY_ENTRY) or nbytes < CRC_NBYTES or off + nbytes > len(data) - n:
            absent.append(a + j)
            continue
        chunk = view[off : off + nbytes]
        if crc32c_buffers([chunk[:-CRC_NBYTES]]) != f"{int.from_bytes(chunk[-CRC_NBYTES:], 'little'):08x}":
            bad.append(a + j)
    if bad:
        report.add("shard", f"shard {k}: {name} chunk checksum mismatch in frames {bad[:10]} ({key})")
    if absent:
        report.add("shard", f"shard {k}: {name} object {key} has no valid chunk for frames {absent[:10]}")


def _check_features(report: VerifyReport, spec: schema.ArraySpec, k: int, a: int, b: int, data: bytes,
                    mvalid: np.ndarray) -> None:
    """Shard ``k``'s features decode and are finite on every frame its marker calls valid."""
    try:
        feats = decode_shard(spec, k, a, b, data)  # (n, M, S, D)
    except Exception as exc:
        report.add("features", f"shard {k}: cannot decode features ({type(exc).__name__}: {exc})")
        return
    finite = finite_frames(feats)
    bad = np.flatnonzero(mvalid & ~finite)
    if bad.size:
        report.add("features", f"shard {k}: non-finite features on valid frames {(bad + a).tolist()[:10]}")
    report.frames_checked += b - a


def _check_frame_table(report: VerifyReport, layout: schema.CacheLayout, frames: FrameTable,
                       small: dict[str, np.ndarray | None], frame_valid: np.ndarray | None) -> None:
    """The frame table against the arrays (those of ``small`` that could be read: None where not)."""
    F, P = layout.num_frames, layout.frames_per_shard
    if len(frames) != F:
        report.add("frames", f"index/frames.parquet has {len(frames)} rows, the arrays have {F} frames")
        return
    ts_read = small[schema.TIMESTAMP]
    ts = frames.timestamp if ts_read is None else np.asarray(ts_read, np.int64)
    if (frames.timestamp != ts).any():
        n = int((frames.timestamp != ts).sum())
        report.add("frames", f"{n} frame timestamps in index/frames.parquet differ from the timestamp array")
    order = list(zip(frames.log, frames.timestamp.tolist()))
    if any(order[i] >= order[i + 1] for i in range(len(order) - 1)):
        report.add("frames", "frames are not in strictly increasing (log, timestamp) order")
    if (frames.shard != np.arange(F) // P).any():
        report.add("frames", "frame table shard column does not match frames_per_shard")
    if report.finalized and frame_valid is not None and (frames.valid != frame_valid).any():
        report.add("frames", "frame table 'valid' column disagrees with the frame_valid array")
    if len(set(frames.token)) != F:
        report.add("frames", "frame tokens are not unique")


def _check_sample_table(report: VerifyReport, layout: schema.CacheLayout, samples: SampleTable, sf: np.ndarray,
                        small: dict[str, np.ndarray | None]) -> None:
    """The sample table against the sample_frames / sample_trajectory / sample_command arrays (those that
    could be read)."""
    N = layout.num_samples
    if len(samples) != N:
        report.add("samples", f"index/samples.parquet has {len(samples)} rows, the arrays have {N} samples")
        return
    report.samples_checked = N
    if (samples.frame_indices != sf).any():
        rows = np.flatnonzero((samples.frame_indices != sf).any(axis=1))
        report.add("samples", f"sample_frames array differs from index/samples.parquet in samples {rows.tolist()[:10]}")
    traj, command = small[schema.SAMPLE_TRAJECTORY], small[schema.SAMPLE_COMMAND]
    if traj is not None and not np.array_equal(np.asarray(traj, np.float32), samples.trajectory, equal_nan=True):
        report.add("samples", "sample_trajectory array differs from index/samples.parquet")
    if command is not None and (command != samples.command).any():
        report.add("samples", "sample_command array differs from index/samples.parquet")


def _check_sample_references(report: VerifyReport, layout: schema.CacheLayout, samples: SampleTable,
                             frames: FrameTable | None, sf: np.ndarray) -> None:
    """Every frame reference in range, in the sample's own log, offset 0 the sample's own token."""
    F, N = layout.num_frames, layout.num_samples
    out_of_range = np.flatnonzero(((sf < -1) | (sf >= F)).any(axis=1))
    if out_of_range.size:
        report.add("samples", f"samples {out_of_range.tolist()[:10]} reference frames outside [-1, {F})")
    cur = sf[:, layout.current_offset_index]
    if (cur < 0).any():
        report.add("samples", f"samples {np.flatnonzero(cur < 0).tolist()[:10]} have no current frame")
    if frames is None or len(frames) != F or len(samples) != N or out_of_range.size:
        return  # the lookups below index the frame table by these references
    flog = np.asarray(frames.log, object)
    slog = np.asarray(samples.log, object)
    exists = sf >= 0
    cross = np.flatnonzero((exists & (flog[np.where(exists, sf, 0)] != slog[:, None])).any(axis=1))
    if cross.size:
        report.add("samples", f"samples {cross.tolist()[:10]} reference frames of another log")
    ftok = np.asarray(frames.token, object)
    wrong_cur = np.flatnonzero((cur >= 0) & (ftok[np.where(cur >= 0, cur, 0)] != np.asarray(samples.token, object)))
    if wrong_cur.size:
        report.add("samples", f"samples {wrong_cur.tolist()[:10]}: offset-0 frame token is not the sample token")
    if (samples.current_frame != cur).any():
        report.add("samples", "samples.parquet current_frame differs from the offset-0 column of sample_frames")
