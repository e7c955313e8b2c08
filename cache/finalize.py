"""Finishing a store, and reporting on one that is not finished.

``finalize`` checks every shard is done, writes the frame table with per-frame status and the build report,
removes what killed processes left behind, consolidates the Zarr metadata and writes ``manifest.json`` last:
the completion marker (``is_finalized``). ``write_progress_report`` writes the build report of an unfinished
store.
"""

from __future__ import annotations

import datetime as _dt
import shutil
import socket
import time
import warnings
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from cache import schema
from cache._io import temp_writer
from cache._store import open_array
from cache.coverage import coverage_arrays, frame_offset_coverage, future_images_warning, supervision_coverage
from cache.errors import CacheIncompleteError, CacheValueError
from cache.index import FrameTable, SampleTable, read_frames_table, read_samples_table, write_frames_table
from cache.location import CacheLocation, as_location
from cache.plan import PENDING
from cache.records import json_bytes, load_failures
from cache.shard_writer import CacheWriter
from wamcore.processes import owner_alive


def _coverage_fields(frames: FrameTable, samples: SampleTable, frame_valid: np.ndarray, ego_status: np.ndarray,
                     layout: schema.CacheLayout) -> dict[str, Any]:
    """The report's coverage: per offset, per loss term (cache.coverage), and the warnings they call for."""
    arrays = coverage_arrays(layout.frame_offsets, samples.frame_indices, frame_valid, frames.reason, ego_status,
                             samples.trajectory, has_features=layout.features)
    offsets = frame_offset_coverage(arrays)
    warning = future_images_warning(offsets)
    return {"frame_offset_coverage": offsets, "supervision_coverage": supervision_coverage(arrays),
            "warnings": [warning] if warning else []}


def _input_fields(frames: FrameTable, ego_status: np.ndarray, excluded: Any) -> dict[str, Any]:
    """What the build left out or could not use of its input beyond the frame reasons: the scenes excluded
    from the samples (the store's ``excluded_samples`` attribute), and the frames without an ego status (NaN
    dynamics or command: L_ego masks them), each with the problem the build recorded."""
    excluded = [dict(e) for e in excluded] if isinstance(excluded, list) else []
    no_ego = np.flatnonzero(~np.isfinite(ego_status).all(axis=1))
    return {
        "num_excluded_samples": len(excluded),
        "excluded_samples_by_reason": dict(sorted(Counter(str(e.get("reason")) for e in excluded).items())),
        "excluded_samples": excluded,
        "num_frames_without_ego_status": int(no_ego.size),
        "frames_without_ego_status": [{"frame": int(i), "token": frames.token[i], "log": frames.log[i],
                                       "reason": frames.reason[i], "detail": frames.detail[i]} for i in no_ego],
    }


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
    for m in markers.values():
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
    w.location.write_bytes(schema.BUILD_REPORT, json_bytes(report))
    return report


STALE_AFTER_S = 3600.0
"""Age after which a temp file whose writer cannot be asked (another host's, or one of an earlier version) is
taken for a leftover outside the shard folders: no atomic write of a store's small files takes an hour."""


def _stale(p: Path, *, every_shard_done: bool, shard_file: bool, now: float) -> bool:
    """Whether temp file ``p`` is a leftover: its writer (pid@host in its name) is a process of this host that
    no longer runs; or, with every shard done, it lies in a shard folder or ``_done/`` (nothing writes there
    any more) or is older than ``STALE_AFTER_S``."""
    writer = temp_writer(p.name)
    alive = owner_alive(*writer) if writer is not None else None
    if alive is not None:
        return not alive
    if not every_shard_done:
        return False
    try:
        return shard_file or now - p.stat().st_mtime > STALE_AFTER_S
    except FileNotFoundError:
        return False  # renamed into place or removed meanwhile


def remove_stale_temporaries(path: str | Path | CacheLocation, *, every_shard_done: bool = False) -> list[str]:
    """Remove what killed processes left in a local store: temp files of atomic writes
    (``.<name>.<pid>@<host>.<uuid>.tmp`` anywhere in the store: shard objects, done markers, the frame table,
    the build report, the manifest), zarr's ``<key>.<uuid>.partial`` and, with ``every_shard_done``, a killed
    creator's temp store. A temp file of a live writer is kept: several build processes may share a store.
    Run on resume (any time) and by finalize (``every_shard_done``). Object storage has no temp files, only a
    creation claim, removed once every shard is done. Returns the removed paths, relative to the store."""
    loc = as_location(path)
    if not loc.is_local:
        if every_shard_done:
            loc.delete(schema.CREATE_CLAIM)
        return []
    root = loc.path
    shard_dirs = {root / name for name in (*schema.SHARD_ARRAYS, schema.DONE_DIR)}
    now = time.time()
    removed = []
    for p in sorted([*root.rglob(".*.tmp"), *root.rglob("*.partial")]):
        shard_file = any(d in p.parents for d in shard_dirs)
        if p.is_file() and _stale(p, every_shard_done=every_shard_done, shard_file=shard_file, now=now):
            p.unlink(missing_ok=True)
            removed.append(p.relative_to(root).as_posix())
    if every_shard_done:
        for p in root.parent.glob(f".{root.name}.creating-*"):
            shutil.rmtree(p, ignore_errors=True)
    return removed


def finalize(path: str | Path | CacheLocation, *, report_extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Check every shard is done, write the frame table and build report, consolidate metadata and write
    ``manifest.json`` last. Idempotent; raises CacheIncompleteError naming the shards not done.
    ``report_extra``: more top-level fields of the build report, written with it before the manifest (an
    importer's own section, e.g. ``wam-cache import-release``'s ``import``); a build passes none."""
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
            raise CacheValueError(f"shard {k} marker tokens do not match the frame table", path=w.marker_path(k))
        valid[a:b] = m["valid"]
        reason[a:b] = m["reason"]
        detail[a:b] = m["detail"]
    frames = FrameTable(token=frames.token, log=frames.log, log_index=frames.log_index,
                        timestamp=frames.timestamp, shard=frames.shard, valid=valid, reason=reason, detail=detail)
    write_frames_table(loc, frames)
    report = _build_report(frames, samples, valid)
    ego_status = np.asarray(open_array(w.group, schema.EGO_STATUS, loc.display())[...])
    report.update(_coverage_fields(frames, samples, valid, ego_status, w.layout))
    report.update(_input_fields(frames, ego_status, w.group.attrs.get(schema.ATTR_EXCLUDED_SAMPLES)))
    report.update(report_extra or {})
    loc.write_bytes(schema.BUILD_REPORT, json_bytes(report))
    remove_stale_temporaries(loc, every_shard_done=True)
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
    loc.write_bytes(schema.MANIFEST, json_bytes(manifest))
    return manifest


def is_finalized(path: str | Path | CacheLocation) -> bool:
    return as_location(path).isfile(schema.MANIFEST)
