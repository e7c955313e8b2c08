"""The build's JSON records in a store, and the one encoding every JSON file of a build is written with.

* Done markers ``_done/shard_XXXXX.json``: written after a shard's objects, for the plan they were written
  under; a shard without a valid marker (none, unreadable, or another plan's) is not done.
* Failure records ``_failed/shard_XXXXX.json``: the last error of a shard that kept failing.
* ``json_bytes``: markers, failure records, the creation claim, the build report and the manifest.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from cache import schema
from cache.location import CacheLocation, as_location


def json_bytes(obj: Any) -> bytes:
    """``obj`` as every JSON file of a build is written: sorted keys, one-space indent, a final newline."""
    return (json.dumps(obj, indent=1, sort_keys=True, allow_nan=True) + "\n").encode()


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
    keys: dict[int, str] = {}
    for key in loc.list_files(schema.FAILED_DIR):
        shard = schema.shard_of_record(key)
        if shard is not None:
            keys[shard] = key
    got = loc.read_many(keys.values())
    out: dict[int, Any] = {}
    for k, key in sorted(keys.items()):
        blob = got[key]
        try:
            out[k] = json.loads(blob) if blob is not None else None
        except ValueError:
            out[k] = {"shard": k, "error": "unreadable failure record"}
    return {k: v for k, v in out.items() if v is not None}
