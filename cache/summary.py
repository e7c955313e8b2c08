"""What a cache holds (``wam-cache inspect``), as a dict (``describe``) or a human summary (``format_summary``).

Works on unfinished stores too (it reports shards done/total), so it is the tool to look at a build in
progress.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable

import zarr

from cache import schema
from cache.coverage import frame_offset_coverage, read_coverage_arrays, supervision_coverage
from cache._store import open_array, open_root, read_attr, read_layout, schema_version
from cache.index import read_frames_table
from cache.location import CacheLocation, as_location
from cache.plan import PENDING
from cache.records import load_failures, load_markers


def _stored_bytes(files: dict[str, int], name: str) -> int:
    """Bytes of array ``name``'s objects (its metadata and writers' temp files left out)."""
    prefix = f"{name}/"
    return sum(size for key, size in files.items()
               if key.startswith(prefix) and not key.endswith((".partial", ".tmp", "zarr.json")))


def describe(path: str | Path | CacheLocation) -> dict[str, Any]:
    loc = as_location(path)
    group = open_root(loc, mode="r")
    attrs = group.attrs.asdict()
    layout = read_layout(group)
    plan_sha = read_attr(group, schema.ATTR_PLAN_SHA256, str)
    markers = load_markers(loc, layout.num_shards, plan_sha)
    version = schema_version(group)
    arrays = _array_summaries(group, layout, version, loc)
    frames = read_frames_table(loc)
    finalized = loc.isfile(schema.MANIFEST)
    report = json.loads(loc.read_bytes(schema.BUILD_REPORT)) if loc.isfile(schema.BUILD_REPORT) else None
    reasons = _count(frames.reason) if finalized else _reasons_from_markers(markers, layout.num_frames)
    source = attrs.get(schema.ATTR_SOURCE)
    source = source if isinstance(source, dict) else {}
    return {
        "path": loc.display(),
        "format": attrs.get(schema.ATTR_FORMAT),
        "schema_version": attrs.get(schema.ATTR_SCHEMA_VERSION),
        "finalized": finalized,
        # Schema version 2 on: every chunk is read against its own CRC-32C; older stores' reads are unchecked.
        "chunk_checksums": "crc32c" if schema.has_chunk_checksums(version) else "unchecked",
        "split": source.get("split") or source.get("split_file"),
        "source": source,
        "num_samples": layout.num_samples,
        "num_frames": layout.num_frames,
        "num_logs": len(set(frames.log)),
        **_frame_statuses(reasons, report if finalized else None),
        "shards_done": len(markers),
        "shards_total": layout.num_shards,
        "failed_shards": _failed_shards(loc, markers),
        **_layout_fields(layout),
        **_coverage(loc, finalized),
        "teacher": attrs.get(schema.ATTR_TEACHER, {}),
        "preprocess": attrs.get(schema.ATTR_PREPROCESS, {}),
        "code_version": attrs.get(schema.ATTR_CODE_VERSION),
        "plan_sha256": plan_sha,
        "arrays": arrays,
        "bytes_stored": sum(a["bytes_stored"] for a in arrays.values()),
        "bytes_raw": sum(a["bytes_raw"] for a in arrays.values()),
    }


def _array_summaries(group: zarr.Group, layout: schema.CacheLayout, version: int,
                     loc: CacheLocation) -> dict[str, Any]:
    """Shape, chunking, codec and stored/raw bytes of every array."""
    files = loc.list_files()  # one listing (object storage: paginated LIST) for every array's bytes
    arrays: dict[str, Any] = {}
    for name, spec in schema.array_specs(layout, version).items():
        arr = open_array(group, name, loc.display())
        compressors = [type(c).__name__ for c in arr.compressors]
        arrays[name] = {
            "shape": list(arr.shape),
            "dtype": str(arr.dtype),
            "chunks": list(arr.chunks),
            "shards": list(arr.shards) if arr.shards is not None else None,
            "codec": spec.codec_description() if compressors else "none",
            "compressors": compressors,
            "checksum": "crc32c" if spec.checksum else None,
            "bytes_stored": _stored_bytes(files, name),
            "bytes_raw": spec.nbytes,
        }
    return arrays


def _count(values: Iterable[str]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for v in values:
        counts[v] = counts.get(v, 0) + 1
    return counts


def _reasons_from_markers(markers: dict[int, dict], num_frames: int) -> dict[str, int]:
    """Frame statuses of a store that is not finalized yet, from its done markers (an unfinished build's
    report only lists its failed shards); frames of shards not done yet count as PENDING."""
    reasons = _count(r for m in markers.values() for r in m["reason"])
    pending = num_frames - sum(reasons.values())
    if pending:
        reasons[PENDING] = pending
    return reasons


def _frame_statuses(reasons: dict[str, int], full_report: dict | None) -> dict[str, Any]:
    """The frame-status fields; ``full_report`` is the finalized build's report (None before that)."""
    return {
        "num_invalid_frames": sum(v for r, v in reasons.items() if r not in (schema.REASON_OK, PENDING)),
        "num_frames_without_images": reasons.get(schema.REASON_NO_IMAGES, 0),
        "frames_by_reason": dict(sorted(reasons.items())),
        "bad_input_frames": (full_report or {}).get("bad_input_frames", [])[:20],
        "num_samples_with_masked_frames": (full_report or {}).get("num_samples_with_masked_frames"),
    }


def _coverage(loc: CacheLocation, finalized: bool) -> dict[str, Any]:
    """Per-offset and per-loss-term coverage of the samples (cache.coverage); None before finalize."""
    if not finalized:
        return {"frame_offset_coverage": None, "supervision_coverage": None}
    arrays = read_coverage_arrays(loc)
    return {"frame_offset_coverage": frame_offset_coverage(arrays),
            "supervision_coverage": supervision_coverage(arrays)}


def _coverage_lines(d: dict[str, Any]) -> list[str]:
    """The coverage table of ``format_summary``."""
    offsets, terms = d.get("frame_offset_coverage"), d.get("supervision_coverage")
    if offsets is None or terms is None:
        return ["  coverage: not available until the cache is finalized"]
    lines = [f"  samples whose frame at each offset   {'offset':>7} {'exists':>7} {'images':>7} {'features':>8}"]
    for off, c in offsets.items():
        lines.append(f"  {'':<36} {int(off):>+7d} {c['exists']:>7.1%} {c['images']:>7.1%} {c['features']:>8.1%}")
    lines.append("  samples that get each loss term (world model on): "
                 + "   ".join(f"L_{k} {v:.1%}" for k, v in terms.items()))
    return lines


def _failed_shards(loc: CacheLocation, markers: dict[int, dict]) -> list[dict[str, Any]]:
    """Shards whose last attempt failed and that no later attempt finished."""
    failures = load_failures(loc)
    return [{"shard": k, "attempts": f.get("attempts"), "error": f.get("error")}
            for k, f in sorted(failures.items()) if k not in markers]


def _layout_fields(layout: schema.CacheLayout) -> dict[str, Any]:
    return {
        "frames_per_shard": layout.frames_per_shard,
        "cameras": list(layout.cameras),
        "frame_offsets": list(layout.frame_offsets),
        "crop_hw": list(layout.crop_hw),
        "num_patches": layout.num_patches,
        "feature_dim": layout.feature_dim,
        "feature_dtype": layout.feature_dtype,
        "feature_quant": layout.feature_quant,  # int8 stores: the 8-bit scheme (cache.quant); else none
        "features": layout.features,  # False: built with --teacher none (no features array)
        "frame_nbytes": schema.frame_nbytes(layout),  # per frame and array, uncompressed
    }


def _human_bytes(nbytes: int) -> str:
    n = float(nbytes)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError


def _features_line(d: dict[str, Any]) -> str:
    per = d.get("frame_nbytes", {})
    size = (f"; per frame {_human_bytes(sum(per.values()))}: "
            + ", ".join(f"{k} {_human_bytes(v)}" for k, v in per.items())) if per else ""
    if d.get("features", True):
        quant = f", {d['feature_quant']} scales" if d.get("feature_dtype") == "int8" else ""
        return f"  features: {d['num_patches']} patches x {d['feature_dim']} ({d['feature_dtype']}{quant}){size}"
    return ("  features: none (built with --teacher none): crops, calibration, ego status and targets only, for "
            "evaluation and prediction; training with geometry distillation (L_align) needs a cache with a teacher")


def format_summary(d: dict[str, Any]) -> str:
    t = d["teacher"]
    lines = [
        f"cache {d['path']}  ({d['format']} v{d['schema_version']}, "
        f"{'finalized' if d['finalized'] else 'NOT finalized'})",
        f"  split: {d['split']}  (data split {d['source'].get('data_split')}, "
        f"data root {d['source'].get('data_root')})",
        f"  samples: {d['num_samples']}   frames: {d['num_frames']}   logs: {d['num_logs']}",
        f"  shards done: {d['shards_done']}/{d['shards_total']}  ({d['frames_per_shard']} frames per shard)"
        + (f"   FAILED shards: {', '.join(str(f['shard']) for f in d['failed_shards'])}" if d["failed_shards"] else ""),
        f"  cameras: {', '.join(d['cameras'])}   frame offsets: {d['frame_offsets']}   "
        f"crop (H, W): {tuple(d['crop_hw'])}",
        _features_line(d),
        "  chunk checksums: " + ("crc32c on every chunk (checked on every read)" if d["chunk_checksums"] == "crc32c"
                                 else "none: UNCHECKED (an older schema version; rebuild to get them)"),
        f"  invalid frames: {d['num_invalid_frames']}   frames without images (expected, NAVSIM ships none for "
        f"future frames): {d['num_frames_without_images']}",
    ]
    for reason, n in d["frames_by_reason"].items():
        lines.append(f"    {reason:>20}: {n}")
    for f in d["bad_input_frames"][:10]:
        lines.append(f"    bad input: frame {f['frame']} token {f['token']} ({f['log']}): {f['reason']} {f['detail']}")
    for f in d["failed_shards"][:10]:
        lines.append(f"    failed shard {f['shard']} after {f['attempts']} attempts: {f['error']}")
    lines += _coverage_lines(d)
    lines.append(f"  teacher: {t.get('name')}  source {t.get('source')}  D={t.get('feature_dim')}  "
                 f"layer {t.get('layer')}")
    lines.append(f"    license: {t.get('license_name')}   weights sha256: {t.get('weights_sha256')}")
    lines.append(f"  code version: {d['code_version']}")
    lines.append(f"  arrays ({_human_bytes(d['bytes_stored'])} stored, {_human_bytes(d['bytes_raw'])} raw):")
    lines.append(f"    {'name':<18} {'shape':<28} {'dtype':<8} {'chunks':<24} {'shards':<24} "
                 f"{'codec':<14} {'stored':>10} {'raw':>10}")
    for name, a in d["arrays"].items():
        lines.append(
            f"    {name:<18} {str(tuple(a['shape'])):<28} {a['dtype']:<8} {str(tuple(a['chunks'])):<24} "
            f"{str(tuple(a['shards'])) if a['shards'] else '-':<24} {a['codec']:<14} "
            f"{_human_bytes(a['bytes_stored']):>10} {_human_bytes(a['bytes_raw']):>10}"
        )
    return "\n".join(lines)


def describe_json(path: str | Path | CacheLocation) -> str:
    return json.dumps(describe(path), indent=1, sort_keys=False, default=str)

