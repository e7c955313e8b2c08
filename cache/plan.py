"""What a store is created from: the plan of a build, its fingerprint, and the check that an existing store was
created from the same plan.

The plan is known before any image is decoded. Its fingerprint (``plan_sha256``) leaves out paths and
per-process options, so every process of one build computes the same one; a store refuses processes that bring
another plan.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cache import schema
from cache._store import open_root, read_attr
from cache.sample import NUM_EGO_STATUS
from cache.errors import CacheLayoutError, CachePlanMismatchError
from cache.index import SampleTable
from cache.location import CacheLocation, as_location


PENDING = "pending"  # frame-table reason before finalize


@dataclass(frozen=True)
class FrameStatus:
    """Outcome of one frame: ``valid`` means it is usable for planning: every camera decoded and, in a store
    with features, its teacher features stored and finite (a store without features has none to fail)."""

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
    excluded_samples: list[dict[str, str]] = field(default_factory=list)
    """Scenes of the split left without a sample, ``{token, log, reason, detail}`` (reason from
    schema.SAMPLE_EXCLUSION_REASONS). Follows from the logs like the samples do, so it is not fingerprinted."""

    def __post_init__(self) -> None:
        L = self.layout
        F, N, M, T = L.num_frames, L.num_samples, L.num_cameras, L.num_offsets
        expect = {
            "frame_tokens": (F,),
            "frame_logs": (F,),
            "frame_log_index": (F,),
            "timestamp": (F,),
            "global_pose": (F, 3),
            "ego_status": (F, NUM_EGO_STATUS),
            "intrinsics": (F, M, 3, 3),
            "cam2ego": (F, M, 4, 4),
        }
        for name, shape in expect.items():
            got = (np.shape(getattr(self, name)) if not isinstance(getattr(self, name), list)
                   else (len(getattr(self, name)),))
            if tuple(got) != shape:
                raise CacheLayoutError(f"plan field {name} has the wrong shape", expected=shape, actual=tuple(got))
        unknown = sorted({e.get("reason") for e in self.excluded_samples} - set(schema.SAMPLE_EXCLUSION_REASONS),
                         key=str)
        if unknown:
            raise CacheLayoutError("unknown sample exclusion reason", expected=schema.SAMPLE_EXCLUSION_REASONS,
                                   actual=unknown)
        s = self.samples
        if len(s) != N or np.shape(s.frame_indices) != (N, T):
            raise CacheLayoutError("plan samples do not match the layout", expected=(N, T),
                                   actual=np.shape(s.frame_indices))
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
        if self.excluded_samples:  # only then: the attributes of a build that excludes none stay as they were
            attrs[schema.ATTR_EXCLUDED_SAMPLES] = self.excluded_samples
        # Round trip through canonical JSON: sorted keys, plain types -> identical zarr.json from any process.
        return json.loads(schema.canonical_json(attrs))


def _plain(value: Any) -> Any:
    """``value`` as it reads back from the store's JSON attributes (tuples become lists)."""
    return json.loads(schema.canonical_json(value))


# Build options an earlier record kept that change no byte of the store they describe (a store records the
# build_config of the code that created it: these keys in it do not make a resume a different build).
RETIRED_RECORD_KEYS: dict[str, str] = {
    "batch_size": "a teacher-less build's batch size (no teacher runs, so nothing is batched)",
}


def _same_but_a_retired_record(attrs: dict[str, Any], plan: CachePlan) -> bool:
    """True when the store's plan equals ``plan`` in every fingerprint field but ``build_config``, and its
    build_config differs only by ``RETIRED_RECORD_KEYS`` that this build does not record (a teacher-less store
    created by code that still recorded its batch size)."""
    theirs = attrs.get(schema.ATTR_PLAN_FIELDS)
    stored = attrs.get(schema.ATTR_BUILD_CONFIG)
    if not isinstance(theirs, dict) or not isinstance(stored, dict):
        return False
    ours = plan.fingerprint_fields()
    if {k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k)} != {"build_config"}:
        return False
    asked = _plain(plan.build_config)
    extra = set(stored) - set(asked)
    return bool(extra) and extra <= set(RETIRED_RECORD_KEYS) and {k: stored.get(k) for k in asked} == asked


def check_plan(path: str | Path | CacheLocation, plan: CachePlan) -> None:
    """Raise CachePlanMismatchError naming the differing fields if the store was created from another plan."""
    loc = as_location(path)
    group = open_root(loc, mode="r")
    attrs = group.attrs.asdict()
    stored_sha256 = read_attr(group, schema.ATTR_PLAN_SHA256, str)
    if stored_sha256 == plan.fingerprint() or _same_but_a_retired_record(attrs, plan):
        return
    # The per-field fingerprint is optional in a store (not in REQUIRED_ATTRS): without it no field is named.
    theirs = read_attr(group, schema.ATTR_PLAN_FIELDS, dict) if schema.ATTR_PLAN_FIELDS in attrs else {}
    ours = plan.fingerprint_fields()
    differ = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
    # The settings-like fields are stored whole: name the keys that differ and both values.
    mine = _plain({schema.ATTR_LAYOUT: plan.layout.to_dict(), schema.ATTR_PREPROCESS: plan.preprocess,
                   schema.ATTR_BUILD_CONFIG: plan.build_config})  # as the store's attributes read back
    named: list[str] = []
    for k in differ:
        stored, asked = attrs.get(k), mine.get(k)
        if k == schema.ATTR_LAYOUT and isinstance(stored, dict) and isinstance(asked, dict):
            # A store with features leaves the key out of its layout: name it with both values all the same.
            stored, asked = schema.explicit_layout_record(stored), schema.explicit_layout_record(asked)
        if isinstance(stored, dict) and isinstance(asked, dict):
            keys = sorted(x for x in set(stored) | set(asked) if stored.get(x) != asked.get(x))
            named += [f"{k}.{x} (stored {stored.get(x)!r}, this build {asked.get(x)!r})" for x in keys] or [k]
        else:
            named.append(k)
    raise CachePlanMismatchError(
        f"a cache built from a different plan already exists here (differs in: {', '.join(named)}); "
        "use another --out or delete it",
        path=loc.display(),
        expected=stored_sha256[:16],
        actual=plan.fingerprint()[:16],
    )
