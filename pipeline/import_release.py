"""``wam-cache import-release``: a cache written by the public Latent-WAM release -> a cache of ours.

The public release writes its caches in one of two layouts (docs/release_caches.md has both in full):

* **sharded**: ``manifest.json`` (status, fingerprint, a SHA-256 file record of every file), ``schema.json``,
  ``meta/frames.parquet`` and ``meta/samples.parquet``, and per release shard ``images/shard-%06d.safetensors``
  (``images`` uint8 (N, 3, 224, 448, 3), the crops) and ``geometry/shard-%06d.safetensors`` (``geometry``
  float32 (N, 3, 519, D), WorldMirror's tokens, and ``ego_status`` float32 (N, 8)). Every file is checked
  against the manifest's SHA-256 before any of its bytes is used.
* **v1 pickles**: ``<log>/<token>/latent_wam_features_v1.gz`` (a gzip pickle: ``images`` uint8
  (4, 3, H, W, 3) raw camera frames, ``ego_status`` float32 (4, 8), ``geometry`` float32 (4, 3, 519, D)) and
  ``latent_wam_targets_v1.gz`` (``trajectory`` (8, 3)). A pickle runs code when it is loaded, so this layout
  is read only with ``trust_pickle`` (``--trust-pickle``). The raw frames are cut by our own preprocessing
  (cache.preprocess), and frames shared by samples are found by content: the SHA-256 of a frame's image and
  geometry bytes.

The job, as a build does it (pipeline.build): detect the layout (a v1 cache without ``trust_pickle`` is
refused here) -> **plan** (read and check the indexes, dedupe frames, order them by (log, time)) -> **create**
the store (cache.create; a re-run finds it and checks the plan) -> **convert** the shards still without a done
marker, each by one writer (a worker process with ``workers`` > 1), and **finalize** (the manifest last).
Teacher features are the release's tokens from index 7 on (``PATCH_START``: 7 special tokens + 512 patches
per view), cast to float16 or our 8-bit codes (cache.quant); the cast error is measured on every stored
token, kept in each shard's done marker and reported in ``build_report.json`` (``import``) and on the console.

What our schema holds and the release does not (camera calibration, ego poses, where a frame is in its log;
v1: timestamps and frame tokens) is stored as the schema's missing value, or as a stated stand-in, and named
in the store's ``source`` attribute (``not_in_release``): nothing is made up silently.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import logging
import mmap
import multiprocessing as mp
import os
import pickle
import signal
import time
from collections import Counter, OrderedDict
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, Callable, Sequence, TypeVar

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cache import schema
from cache.create import check_output_writable, create_store
from cache.finalize import finalize, is_finalized, remove_stale_temporaries
from cache.index import SampleTable
from cache.location import CacheLocation, as_location
from cache.plan import CachePlan, FrameStatus
from cache.preprocess import PIL_BICUBIC, PreprocessConfig, preprocess_image, preprocess_record
from cache.quant import dequantize, quantize
from cache.sample import (CAMERAS, COMMAND_NAMES, COMMAND_SLICE, CROP_HW, EGO_STATUS_FIELDS, FRAME_INTERVAL_S,
                          NUM_EGO_STATUS, NUM_TRAJECTORY_POSES, command_index)
from cache.shard_format import finite_frames
from cache.shard_writer import CacheWriter
from wamcore.processes import die_with_parent
from wamcore.progress import Progress
from wamcore.version import code_version_string

from .errors import PipelineError
from .interrupt import BuildInterrupted, interrupted
from .teachers.worldmirror_license import LICENSE_NAME, LICENSE_NOTICE, SOURCE

logger = logging.getLogger(__name__)

_T = TypeVar("_T")
_R = TypeVar("_R")

# ---- what the public release writes ---------------------------------------------------------------------
LAYOUT_SHARDED = "sharded"
LAYOUT_V1 = "v1_pickle"
RELEASE_FORMAT = "latent_wam_sharded_cache"  # manifest.json / schema.json ``format``
RELEASE_SCHEMA_REVISION = 1
RELEASE_MANIFEST = "manifest.json"
RELEASE_COMPLETE = "complete"  # manifest ``status`` of a finished release build
RELEASE_SCHEMA = {"format": RELEASE_FORMAT, "schema_revision": RELEASE_SCHEMA_REVISION,
                  "frames_index": "meta/frames.parquet", "samples_index": "meta/samples.parquet",
                  "image_layout": "NVHWC", "geometry_layout": "NVPD"}
"""The fields of the release's schema.json this importer reads the files by (besides ``time_offsets_s``)."""
RELEASE_CAMERAS = ("cam_l0", "cam_f0", "cam_r0")
"""The release's view order (its v1 pickles do not name it; the sharded fingerprint does)."""
RELEASE_EGO_FIELDS = ("command_left", "command_forward", "command_right", "command_unknown", "vx", "vy", "ax", "ay")
"""The release's 8 ego-status columns: NAVSIM's EgoStatus ``driving_command`` one-hot (the same OpenScene field
our build reads, in its own order), then ``ego_velocity`` (vx, vy) and ``ego_acceleration`` (ax, ay)."""
EGO_COLUMNS = tuple(RELEASE_EGO_FIELDS.index(name) for name in EGO_STATUS_FIELDS)
"""Release column of each of our ego-status columns (cache.sample.EGO_STATUS_FIELDS), matched by name."""
PATCH_START = 7
"""WorldMirror gives 519 tokens per view at 224x448: 7 special tokens (camera and register tokens), then the
512 patch tokens; our features are the patch tokens, so the first 7 are dropped."""
PATCH_SIZE = 14
NUM_PATCHES = (CROP_HW[0] // PATCH_SIZE) * (CROP_HW[1] // PATCH_SIZE)  # 16 x 32 = 512
V1_FEATURES = "latent_wam_features_v1.gz"
V1_TARGETS = "latent_wam_targets_v1.gz"
V1_SCHEMA_VERSION = 1
V1_TIME_OFFSETS_S = (-1.5, 0.0, 2.0, 4.0)  # a v1 pickle without ``time_offsets_s`` holds these frames
V1_FRAME_PREFIX = "v1-"
# The teacher's own record (pipeline.teachers.worldmirror_license: torch-free, as converting never loads it).
WORLDMIRROR_MODEL_ID, WORLDMIRROR_LICENSE_NAME, WORLDMIRROR_LICENSE_NOTICE = SOURCE, LICENSE_NAME, LICENSE_NOTICE
IMPORTER = "wam-cache import-release"
MAX_SAFETENSORS_HEADER = 100 << 20

NOT_IN_RELEASE = {
    schema.INTRINSICS: "NaN: the release cache stores no camera calibration (K' of the crops)",
    schema.CAM2EGO: "NaN: the release cache stores no camera extrinsics",
    schema.GLOBAL_POSE: "NaN: the release cache stores no ego poses (its trajectories are already relative)",
    "log_index": "-1 (frames.parquet): the release cache does not say where a frame is in its log pickle",
    schema.ATTR_EXCLUDED_SAMPLES: "unknown: the release cache does not record which scenes of its split it left out",
}
"""What our schema holds and neither release layout does, and what the import stores instead."""
NOT_IN_V1 = {
    schema.TIMESTAMP: "the frame's rank in its log (0, 1, 2, ...), not microseconds: v1 pickles store no timestamps",
    "frame tokens": (f"the sample token for a sample's current frame (a NAVSIM scene token is its current frame's), "
                     f"else '{V1_FRAME_PREFIX}' + the first 32 hex digits of the SHA-256 of the frame's image and "
                     "geometry bytes: v1 pickles store no frame tokens"),
}
"""What our schema holds and a v1 cache does not either, and what the import stores instead."""


# ---- errors ----------------------------------------------------------------------------------------------
class ReleaseImportError(PipelineError):
    """A release cache cannot be imported; ``path`` names the file, ``expected`` / ``actual`` what differs."""

    def __init__(self, message: str, *, path: str | Path | None = None, expected: Any = None, actual: Any = None):
        tail = f" (expected {expected!r}, got {actual!r})" if expected is not None or actual is not None else ""
        super().__init__(message + tail, path=path)
        self.message, self.expected, self.actual = message, expected, actual

    def __reduce__(self) -> tuple[Any, ...]:
        # Rebuilt with its fields after the trip from a worker process (the default would pass the whole line).
        return (_rebuild_error, (type(self), self.message, self.path, self.expected, self.actual))


def _rebuild_error(cls: type[ReleaseImportError], message: str, path: str | None, expected: Any,
                   actual: Any) -> ReleaseImportError:
    return cls(message, path=path, expected=expected, actual=actual)


class ReleaseChecksumError(ReleaseImportError):
    """A file's SHA-256 (or size) is not the one the release's manifest records, or a v1 frame changed between
    the plan and its conversion: the file is damaged or was changed after the release wrote it."""


class ReleaseFormatError(ReleaseImportError):
    """The source is not (or not wholly) what the release writes: a missing file or field, an unfinished
    release build, a tensor of another shape, an index that contradicts the manifest."""


class UntrustedPickleError(ReleaseImportError):
    """A v1 cache of gzip pickles was given without ``--trust-pickle``."""


# ---- options and result ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class ImportOptions:
    """The settings of ``wam-cache import-release``."""

    src: str | Path
    out: str | Path
    feature_dtype: str = "float16"  # float16 | int8 (cache.quant's token_channel scheme)
    frames_per_shard: int = schema.DEFAULT_FRAMES_PER_SHARD
    trust_pickle: bool = False
    workers: int = 1  # processes that check, read, convert and write (1: this process)
    progress: bool = True
    mp_context: str = "forkserver"

    def __post_init__(self) -> None:
        if self.feature_dtype not in ("float16", "int8"):
            raise ValueError(f"feature_dtype must be float16 or int8, got {self.feature_dtype!r}")
        if self.frames_per_shard < 1 or self.workers < 1:
            raise ValueError("frames_per_shard and workers must be >= 1")

    @property
    def feature_quant(self) -> str:
        return schema.DEFAULT_FEATURE_QUANT if self.feature_dtype == "int8" else schema.FEATURE_QUANT_NONE


@dataclass
class CastError:
    """How far the stored features are from the release's float32 tokens, over ``tokens`` tokens (each a
    camera's patch of a valid frame): the largest |stored - release| of any value, the largest per-token
    ||stored - release||_2 / ||release||_2, the smallest per-token cosine(stored, release), and the largest
    |release| (for scale). The stored values are the float16 features, or the int8 codes dequantised as the
    trainer does (cache.quant.dequantize)."""

    tokens: int = 0
    max_abs_error: float = 0.0
    max_rel_error: float = 0.0
    min_token_cosine: float = 1.0
    max_abs_value: float = 0.0

    def add(self, x: np.ndarray, y: np.ndarray) -> None:
        """Account for the tokens of one frame: release ``x`` and stored ``y``, both (M, S, D)."""
        x64, y64 = x.astype(np.float64), y.astype(np.float64)
        d = y64 - x64
        xn, yn, dn = (np.sqrt(np.einsum("...d,...d->...", v, v)) for v in (x64, y64, d))  # (M, S)
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.where(xn > 0, dn / xn, np.where(dn > 0, np.inf, 0.0))
            cos = np.where((xn > 0) & (yn > 0), np.einsum("...d,...d->...", x64, y64) / (xn * yn),
                           np.where((xn == 0) & (yn == 0), 1.0, 0.0))
        self.tokens += int(xn.size)
        self.max_abs_error = max(self.max_abs_error, float(np.abs(d).max(initial=0.0)))
        self.max_rel_error = max(self.max_rel_error, float(rel.max(initial=0.0)))
        self.min_token_cosine = min(self.min_token_cosine, float(cos.min(initial=1.0)))
        self.max_abs_value = max(self.max_abs_value, float(np.abs(x64).max(initial=0.0)))

    def merge(self, other: "CastError") -> None:
        self.tokens += other.tokens
        self.max_abs_error = max(self.max_abs_error, other.max_abs_error)
        self.max_rel_error = max(self.max_rel_error, other.max_rel_error)
        self.min_token_cosine = min(self.min_token_cosine, other.min_token_cosine)
        self.max_abs_value = max(self.max_abs_value, other.max_abs_value)

    def to_dict(self) -> dict[str, Any]:
        return {"tokens": self.tokens, "max_abs_error": self.max_abs_error, "max_rel_error": self.max_rel_error,
                "min_token_cosine": self.min_token_cosine, "max_abs_value": self.max_abs_value}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CastError":
        return cls(int(d["tokens"]), float(d["max_abs_error"]), float(d["max_rel_error"]),
                   float(d["min_token_cosine"]), float(d["max_abs_value"]))

    def describe(self, dtype: str) -> str:
        if not self.tokens:
            return f"features: {dtype}, no valid frame to measure the cast on"
        return (f"features: {dtype} from the release's float32 tokens {PATCH_START}.. over {self.tokens} tokens: "
                f"max abs error {self.max_abs_error:.3g} (|x| up to {self.max_abs_value:.3g}), max relative "
                f"error {self.max_rel_error:.3g} (per token, L2), worst token cosine {self.min_token_cosine:.6f}")


@dataclass
class ImportResult:
    src: str
    out: str
    layout: str
    created: bool
    shards_total: int
    shards_written: int
    shards_skipped: int
    frames_written: int
    statuses: dict[str, int]
    finalized: bool
    feature_dtype: str
    cast_error: CastError
    num_frames: int
    num_samples: int
    frame_refs: int
    process_s: float
    wall_s: float
    not_in_release: dict[str, str] = field(default_factory=dict)

    def summary(self) -> str:
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(self.statuses.items())) or "none written this run"
        rate = (f"{self.frames_written / self.process_s:.2f} frames/s over {self.process_s:.1f} s"
                if self.frames_written and self.process_s > 0 else "nothing to convert this run")
        return "\n".join([
            f"import-release {self.src} ({self.layout} layout) -> {self.out}: wrote {self.shards_written} shards "
            f"({self.frames_written} frames), skipped {self.shards_skipped} already done; "
            f"{self.shards_written + self.shards_skipped}/{self.shards_total} shards done"
            + (", finalized" if self.finalized else ""),
            f"  {self.num_samples} samples, {self.num_frames} unique frames for {self.frame_refs} frame references; "
            f"frames written: {reasons}",
            f"  {self.cast_error.describe(self.feature_dtype)}",
            f"  {rate} (wall {self.wall_s:.1f} s)",
            "  not in the release cache (recorded in the store's source attribute, not_in_release): "
            + "; ".join(f"{k}: {v.split(':')[0]}" for k, v in self.not_in_release.items()),
        ])


# ---- checked files ---------------------------------------------------------------------------------------
def _get(d: Any, key: str, kind: type | tuple[type, ...], where: str, path: Path) -> Any:
    """``d[key]`` of type ``kind``, or a ReleaseFormatError naming the field (a bool is no int here)."""
    if not isinstance(d, dict) or key not in d:
        raise ReleaseFormatError(f"{where}: no field {key!r}", path=path)
    value = d[key]
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise ReleaseFormatError(f"{where}: field {key!r} has the wrong type", path=path,
                                 expected=getattr(kind, "__name__", str(kind)), actual=type(value).__name__)
    return value


def _expect(actual: Any, expected: Any, what: str, path: Path) -> None:
    if actual != expected:
        raise ReleaseFormatError(what, path=path, expected=expected, actual=actual)


def _record_path(src: Path, record: Any, what: str) -> Path:
    """The file a manifest file record names; inside ``src`` only (an absolute or '..' path is refused)."""
    rel = _get(record, "path", str, what, src / RELEASE_MANIFEST)
    parts = PurePosixPath(rel).parts
    if not parts or PurePosixPath(rel).is_absolute() or ".." in parts:
        raise ReleaseFormatError(f"{what}: the file path must lie inside the release cache",
                                 path=src / RELEASE_MANIFEST, actual=rel)
    return src.joinpath(*parts)


def _check_digest(path: Path, data: bytes | mmap.mmap, record: dict[str, Any]) -> None:
    """Raise ReleaseChecksumError unless ``data`` has the size and SHA-256 the manifest records for ``path``."""
    size = _get(record, "size_bytes", int, f"file record of {path.name}", path)
    if len(data) != size:
        raise ReleaseChecksumError("file size differs from the release manifest's record", path=path,
                                   expected=size, actual=len(data))
    expected = _get(record, "sha256", str, f"file record of {path.name}", path)
    actual = hashlib.sha256(data).hexdigest()
    if actual != expected:
        raise ReleaseChecksumError("SHA-256 differs from the release manifest's record: the file is damaged or "
                                   "was changed after the release wrote it", path=path, expected=expected,
                                   actual=actual)


def _open_mapped(path: Path) -> mmap.mmap | bytes:
    """The file's bytes, memory-mapped read-only (what is hashed is what is used, read once)."""
    try:
        with open(path, "rb") as f:
            if os.fstat(f.fileno()).st_size == 0:
                return b""
            return mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    except FileNotFoundError:
        raise ReleaseFormatError("a file the release manifest names is missing", path=path) from None
    except OSError as exc:
        raise ReleaseImportError(f"cannot read the file ({exc.strerror})", path=path) from None


def _checked_bytes(src: Path, record: Any, what: str) -> tuple[Path, bytes | mmap.mmap]:
    """(path, bytes) of the file of ``record``, checked against its SHA-256 before anything reads them."""
    path = _record_path(src, record, what)
    data = _open_mapped(path)
    _check_digest(path, data, record)
    return path, data


_ST_DTYPES = {"BOOL": np.bool_, "U8": np.uint8, "I8": np.int8, "I16": np.int16, "I32": np.int32, "I64": np.int64,
              "F16": np.float16, "F32": np.float32, "F64": np.float64}


def parse_safetensors(buf: bytes | mmap.mmap, path: Path) -> dict[str, np.ndarray]:
    """The tensors of a safetensors file's bytes as read-only numpy views (no copy): an 8-byte little-endian
    header size, the JSON header ``{name: {dtype, shape, data_offsets}}`` (and ``__metadata__``), the data."""
    if len(buf) < 8:
        raise ReleaseFormatError("not a safetensors file (shorter than its header size)", path=path)
    n = int.from_bytes(buf[:8], "little")
    if n > min(len(buf) - 8, MAX_SAFETENSORS_HEADER):
        raise ReleaseFormatError("not a safetensors file (header size past the end)", path=path, actual=n)
    try:
        header = json.loads(bytes(buf[8 : 8 + n]))
    except ValueError:
        raise ReleaseFormatError("not a safetensors file (its header is not JSON)", path=path) from None
    if not isinstance(header, dict):
        raise ReleaseFormatError("not a safetensors file (its header is not a JSON object)", path=path)
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        try:
            dtype = np.dtype(_ST_DTYPES[info["dtype"]]).newbyteorder("<")
            shape = tuple(int(s) for s in info["shape"])
            begin, end = (int(o) for o in info["data_offsets"])
        except (KeyError, TypeError, ValueError):
            raise ReleaseFormatError(f"safetensors tensor {name!r}: unreadable header entry", path=path,
                                     actual=info) from None
        count = int(np.prod(shape, dtype=np.int64))
        if end - begin != count * dtype.itemsize or begin < 0 or 8 + n + end > len(buf):
            raise ReleaseFormatError(f"safetensors tensor {name!r}: its data offsets do not fit", path=path,
                                     expected=count * dtype.itemsize, actual=[begin, end])
        out[name] = np.frombuffer(buf, dtype=dtype, count=count, offset=8 + n + begin).reshape(shape)
    return out


def _checked_tensors(src: Path, record: Any, what: str,
                     expect: dict[str, tuple[tuple[int, ...], Any]]) -> dict[str, np.ndarray]:
    """The tensors of a release shard file, its SHA-256 checked first; exactly the names of ``expect``, each of
    its (shape, dtype) (the release allows no other key)."""
    path, data = _checked_bytes(src, record, what)
    tensors = parse_safetensors(data, path)
    _expect(sorted(tensors), sorted(expect), f"{what}: tensor names", path)
    for name, (shape, dtype) in expect.items():
        got = tensors[name]
        _expect((got.shape, str(got.dtype)), (tuple(shape), str(np.dtype(dtype))), f"{what}: tensor {name!r}", path)
    return tensors


def _read_table(src: Path, record: Any, what: str, columns: Sequence[str]) -> pa.Table:
    """A release Parquet index, its SHA-256 checked first, with at least ``columns``."""
    path, data = _checked_bytes(src, record, what)
    owned = pa.allocate_buffer(len(data))  # Arrow-owned (see cache.index._read_table: no Python buffer at exit)
    memoryview(owned).cast("B")[:] = data
    try:
        table = pq.read_table(pa.BufferReader(owned))
    except (pa.ArrowInvalid, OSError) as exc:
        raise ReleaseFormatError(f"{what}: not a readable Parquet file ({exc})", path=path) from None
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise ReleaseFormatError(f"{what}: columns missing", path=path, expected=list(columns),
                                 actual=table.column_names)
    return table


def release_canonical_json(obj: Any) -> bytes:
    """The release's canonical JSON (what its ``fingerprint_sha256`` is taken over): sorted keys, no spaces,
    non-ASCII kept, UTF-8."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode("utf-8")


def _tokens_digest_ok(tokens: list[str], digest: str) -> bool:
    """Whether ``digest`` is the SHA-256 of the JSON list ``tokens``: the release does not document that JSON's
    spacing, so its canonical (compact) spelling and Python's default one are both taken."""
    spellings = (release_canonical_json(tokens), json.dumps(tokens).encode(),
                 json.dumps(tokens, ensure_ascii=False).encode())
    return any(hashlib.sha256(s).hexdigest() == digest for s in spellings)


# ---- what the release holds, as our store will hold it ------------------------------------------------
@dataclass
class ReleasePlan:
    """A release cache read and checked: its frames in our order, its samples, and what to record."""

    kind: str  # LAYOUT_SHARDED | LAYOUT_V1
    frame_tokens: list[str]
    frame_logs: list[str]
    timestamp: np.ndarray  # (F,) int64: µs (sharded); the frame's rank in its log (v1: none stored)
    ego_status: np.ndarray  # (F, 8) float32 in our column order (cache.sample)
    frame_refs: list[tuple[int, int]]  # per frame (unit, row): release shard id / v1 sample file, row in it
    units: dict[int, Any]  # sharded: shard id -> shard record; v1: unit -> features pickle path
    unit_keys: dict[int, list[str]]  # v1: the content key of each row of a unit, checked again on conversion
    camera_order: tuple[int, ...]  # release view of each of our cameras (CAMERAS)
    samples: SampleTable
    frame_offsets: tuple[int, ...]
    feature_dim: int
    source_hw: tuple[int, int] | None  # v1: (H, W) of the raw frames, which our preprocessing cuts
    preprocess: dict[str, Any]
    teacher: dict[str, Any]
    provenance: dict[str, Any]  # -> the store's build_config (in the plan fingerprint)
    source: dict[str, Any]  # -> the store's source attribute (paths; not fingerprinted)


def detect_layout(src: Path, *, trust_pickle: bool) -> str:
    """The release layout of ``src``; a v1 pickle cache without ``trust_pickle`` is refused here, before
    anything is read or written."""
    if (src / RELEASE_MANIFEST).is_file():
        return LAYOUT_SHARDED
    first = next(src.glob(f"*/*/{V1_FEATURES}"), None)
    if first is None:
        raise ReleaseFormatError(f"not a cache of the Latent-WAM release: no {RELEASE_MANIFEST} (the sharded layout) "
                                 f"and no LOG/TOKEN/{V1_FEATURES} (the v1 pickle layout)", path=src)
    if not trust_pickle:
        raise UntrustedPickleError(
            f"this is the release's v1 cache of gzip pickles (e.g. {first.relative_to(src)}); loading a pickle runs "
            "whatever code its writer put in it, so they are read only with --trust-pickle: pass it if you trust "
            "whoever wrote this cache", path=src)
    return LAYOUT_V1


def frame_offsets_from_seconds(offsets_s: Sequence[float], path: Path) -> tuple[int, ...]:
    """The release's sample times (s) as our frame offsets (0.5 s log steps); they must be whole steps with 0."""
    try:
        steps = [float(t) / FRAME_INTERVAL_S for t in offsets_s]
    except (TypeError, ValueError):
        raise ReleaseFormatError("sample times must be numbers", path=path, actual=list(offsets_s)) from None
    out = tuple(int(round(s)) for s in steps)
    if any(abs(s - o) > 1e-6 for s, o in zip(steps, out)) or 0 not in out:
        raise ReleaseFormatError(f"sample times must be whole {FRAME_INTERVAL_S} s log steps including 0", path=path,
                                 actual=list(offsets_s))
    return out


def _command(ego_row: np.ndarray) -> int:
    """The sample command of a current frame's ego status: the one-hot's argmax (as the release and
    cache.sample read it); ``unknown`` when the one-hot is not finite."""
    one_hot = ego_row[COMMAND_SLICE]
    return command_index(one_hot) if np.isfinite(one_hot).all() else COMMAND_NAMES.index("unknown")


def _sample_table(tokens: list[str], logs: list[str], frame_indices: np.ndarray, trajectory: np.ndarray,
                  plan_frames: tuple[list[str], list[str], np.ndarray], offsets: tuple[int, ...],
                  path: Path) -> SampleTable:
    """Our sample table, sorted by (log, current frame): every sample's current frame present and its own
    token, every frame in its own log, tokens unique. ``frame_indices`` (N, T) int32 (-1: none),
    ``trajectory`` (N, 8, 3); ``plan_frames`` = (frame tokens, frame logs, ego status (F, 8))."""
    frame_tokens, frame_logs, ego = plan_frames
    cur = offsets.index(0)
    if len(set(tokens)) != len(tokens):
        dup = next(t for t, n in Counter(tokens).items() if n > 1)
        raise ReleaseFormatError("two samples have one token", path=path, actual=dup)
    for i, token in enumerate(tokens):
        f = int(frame_indices[i, cur])
        if f < 0 or frame_tokens[f] != token:
            raise ReleaseFormatError(f"sample {token}: its current frame is not the sample's own token", path=path,
                                     expected=token, actual=frame_tokens[f] if f >= 0 else None)
        other = [frame_logs[j] for j in frame_indices[i] if j >= 0 and frame_logs[j] != logs[i]]
        if other:
            raise ReleaseFormatError(f"sample {token}: a frame of another log", path=path, expected=logs[i],
                                     actual=other[0])
    order = sorted(range(len(tokens)), key=lambda i: (logs[i], int(frame_indices[i, cur]), tokens[i]))
    fi = np.asarray(frame_indices, np.int32)[order].reshape(len(order), len(offsets))
    return SampleTable(token=[tokens[i] for i in order], log=[logs[i] for i in order],
                       current_frame=fi[:, cur].astype(np.int64), frame_indices=fi,
                       command=np.array([_command(ego[f]) for f in fi[:, cur]], np.int8),
                       trajectory=np.asarray(trajectory, np.float32)[order].reshape(-1, NUM_TRAJECTORY_POSES, 3))


def _teacher_record(feature_dim: int, model_id: str | None, weights_sha256: str | None) -> dict[str, Any]:
    """Our ``teacher`` record of the release's WorldMirror tokens (TeacherInfo.to_dict's keys)."""
    return {
        "name": "worldmirror",
        "source": model_id if model_id else f"{WORLDMIRROR_MODEL_ID} (a v1 cache records no model id: the "
                                            "release's v1 format holds WorldMirror tokens)",
        "feature_dim": feature_dim, "patch_size": PATCH_SIZE, "patch_start_idx": PATCH_START,
        "layer": "the Latent-WAM release's geometry tokens (its extractor's last token list), patch tokens only",
        "license_name": WORLDMIRROR_LICENSE_NAME, "license_notice": WORLDMIRROR_LICENSE_NOTICE,
        "weights_path": None, "weights_sha256": weights_sha256,
        "config": {"extractor": "the Latent-WAM release's cache builder (imported by wam-cache import-release)",
                   "tokens_kept": f"{PATCH_START}..{PATCH_START + NUM_PATCHES - 1} of {PATCH_START + NUM_PATCHES}"},
    }


# ---- the sharded layout ----------------------------------------------------------------------------------
def _read_manifest(src: Path) -> dict[str, Any]:
    """The release manifest: its format, a finished build, and a fingerprint that matches its digest."""
    path = src / RELEASE_MANIFEST
    try:
        manifest = json.loads(path.read_bytes())
    except ValueError:
        raise ReleaseFormatError("the release manifest is not JSON", path=path) from None
    if not isinstance(manifest, dict):
        raise ReleaseFormatError("the release manifest is not a JSON object", path=path)
    _expect(manifest.get("format"), RELEASE_FORMAT, "manifest format (a cache of the Latent-WAM release?)", path)
    _expect(manifest.get("schema_revision"), RELEASE_SCHEMA_REVISION, "manifest schema_revision", path)
    if manifest.get("status") != RELEASE_COMPLETE:
        raise ReleaseFormatError("the release build that wrote this cache did not finish (manifest status)", path=path,
                                 expected=RELEASE_COMPLETE, actual=manifest.get("status"))
    fp = _get(manifest, "fingerprint", dict, "manifest", path)
    digest = hashlib.sha256(release_canonical_json(fp)).hexdigest()
    if digest != _get(manifest, "fingerprint_sha256", str, "manifest", path):
        raise ReleaseChecksumError("manifest fingerprint_sha256 is not the SHA-256 of its fingerprint", path=path,
                                   expected=manifest["fingerprint_sha256"], actual=digest)
    return manifest


def _check_schema(src: Path, manifest: dict[str, Any]) -> tuple[int, ...]:
    """schema.json checked and read: our frame offsets of its sample times (which the fingerprint repeats)."""
    path, data = _checked_bytes(src, _get(manifest, "schema", dict, "manifest", src / RELEASE_MANIFEST), "schema")
    try:
        spec = json.loads(bytes(data))
    except ValueError:
        raise ReleaseFormatError("schema.json is not JSON", path=path) from None
    for key, value in RELEASE_SCHEMA.items():
        _expect(spec.get(key) if isinstance(spec, dict) else None, value, f"schema.json {key}", path)
    indices = _get(manifest, "indices", dict, "manifest", src / RELEASE_MANIFEST)
    for name, key in (("frames", "frames_index"), ("samples", "samples_index")):
        _expect(_get(indices, name, dict, "manifest indices", path).get("path"), spec[key], f"manifest {name} index",
                src / RELEASE_MANIFEST)
    offsets_s = _get(spec, "time_offsets_s", list, "schema.json", path)
    _expect(_get(manifest["fingerprint"], "time_offsets_s", list, "fingerprint", src / RELEASE_MANIFEST), offsets_s,
            "fingerprint time_offsets_s (schema.json's)", src / RELEASE_MANIFEST)
    return frame_offsets_from_seconds(offsets_s, path)


def _fingerprint_facts(fp: dict[str, Any], path: Path) -> tuple[tuple[int, ...], int, dict[str, Any], dict[str, Any]]:
    """(camera order, feature size D, our preprocess record, our teacher record) from the release fingerprint."""
    names = _get(fp, "camera_names", list, "fingerprint", path)
    theirs = [str(n).upper() for n in names]
    if sorted(theirs) != sorted(CAMERAS):
        raise ReleaseFormatError("fingerprint camera_names are not the cameras of our samples", path=path,
                                 expected=list(CAMERAS), actual=names)
    order = tuple(theirs.index(c) for c in CAMERAS)
    geometry = _get(fp, "geometry", dict, "fingerprint", path)
    shape = _get(geometry, "shape_per_frame", list, "fingerprint geometry", path)
    _expect(_get(geometry, "dtype", str, "fingerprint geometry", path), "float32", "fingerprint geometry dtype", path)
    if len(shape) != 3 or shape[:2] != [len(CAMERAS), PATCH_START + NUM_PATCHES] or int(shape[2]) < 1:
        raise ReleaseFormatError("fingerprint geometry shape_per_frame (views, 7 special + 512 patch tokens, D)",
                                 path=path, expected=[len(CAMERAS), PATCH_START + NUM_PATCHES, "D"], actual=shape)
    wm = _get(fp, "worldmirror", dict, "fingerprint", path)
    _expect(_get(wm, "patch_start_index", int, "fingerprint worldmirror", path), PATCH_START,
            "fingerprint worldmirror patch_start_index", path)
    pre = _get(fp, "preprocessing", dict, "fingerprint", path)
    crop = _get(pre, "crop_size", list, "fingerprint preprocessing", path)
    resize = _get(pre, "resize_size", list, "fingerprint preprocessing", path)
    _expect(crop, list(CROP_HW), "fingerprint preprocessing crop_size (H, W)", path)
    if len(resize) != 2 or not all(isinstance(v, int) and v >= c for v, c in zip(resize, crop)):
        raise ReleaseFormatError("fingerprint preprocessing resize_size (H, W) must hold the crop", path=path,
                                 actual=resize)
    preprocess = {"source_size_wh": None, "resize_size_wh": [resize[1], resize[0]], "crop_size_wh": [crop[1], crop[0]],
                  "interpolation": _get(pre, "interpolation", str, "fingerprint preprocessing", path),
                  "crop": "centre, integer offsets (resize - crop) // 2", "normalization": "none (uint8 RGB)",
                  "teacher_pose_input": "unknown: not recorded by the release cache",
                  "release_preprocessing": pre}
    teacher = _teacher_record(int(shape[2]), _get(wm, "model_id", str, "fingerprint worldmirror", path),
                              wm.get("weights_sha256") if isinstance(wm.get("weights_sha256"), str) else None)
    return order, int(shape[2]), preprocess, teacher


def _shard_records(manifest: dict[str, Any], feature_dim: int, path: Path) -> dict[int, dict[str, Any]]:
    """The manifest's shard records by id, each of the fingerprint's cache, with the shapes the release writes."""
    fp_sha = manifest["fingerprint_sha256"]
    out: dict[int, dict[str, Any]] = {}
    for rec in _get(manifest, "shards", list, "manifest", path):
        sid = _get(rec, "id", int, "shard record", path)
        n = _get(rec, "frame_count", int, f"shard {sid}", path)
        _expect(rec.get("cache_fingerprint_sha256"), fp_sha, f"shard {sid} cache_fingerprint_sha256", path)
        want = {"images": ([n, len(CAMERAS), *CROP_HW, 3], "uint8"),
                "geometry": ([n, len(CAMERAS), PATCH_START + NUM_PATCHES, feature_dim], "float32"),
                "ego_status": ([n, NUM_EGO_STATUS], "float32")}
        for name, (shape, dtype) in want.items():
            part = _get(rec, name, dict, f"shard {sid}", path)
            _expect([part.get("shape"), part.get("dtype")], [shape, dtype], f"shard {sid} {name} shape and dtype", path)
        if sid in out:
            raise ReleaseFormatError("two shard records have one id", path=path, actual=sid)
        out[sid] = rec
    _expect(sum(r["frame_count"] for r in out.values()), manifest.get("frame_count"), "manifest frame_count", path)
    return out


def _check_files_present(src: Path, shards: dict[int, dict[str, Any]]) -> None:
    """Every shard file the manifest names exists with its recorded size (a cheap first check: the SHA-256 of
    each is checked when it is read)."""
    for sid, rec in sorted(shards.items()):
        for name in ("images", "geometry"):
            path = _record_path(src, rec[name], f"shard {sid} {name}")
            try:
                size = path.stat().st_size
            except FileNotFoundError:
                raise ReleaseFormatError("a file the release manifest names is missing", path=path) from None
            _expect(size, rec[name].get("size_bytes"), "file size (the release manifest's record)", path)


@dataclass
class _Frames:
    tokens: list[str]
    logs: list[str]
    timestamp: np.ndarray  # (F,) int64
    refs: list[tuple[int, int]]  # (release shard, row)


def _frames_index(src: Path, manifest: dict[str, Any], shards: dict[int, dict[str, Any]]) -> _Frames:
    """meta/frames.parquet checked and read, in our order (log, timestamp); each release shard's rows are its
    frame_count rows, the tokens its record's digest and first/last tokens say."""
    cols = ("token", "log_name", "timestamp", "shard_id", "row_index")
    t = _read_table(src, manifest["indices"]["frames"], "frames index", cols)
    path = _record_path(src, manifest["indices"]["frames"], "frames index")
    columns = [t.column(c).to_pylist() for c in ("log_name", "timestamp", "token", "shard_id", "row_index")]
    kinds = (str, int, str, int, int)
    if any(not isinstance(v, kind) for col, kind in zip(columns, kinds) for v in col):
        raise ReleaseFormatError("frames index: token and log_name must be strings, timestamp, shard_id and "
                                 "row_index integers (no nulls)", path=path)
    rows = sorted(zip(*columns))
    if len({r[2] for r in rows}) != len(rows) or len({r[:2] for r in rows}) != len(rows):
        raise ReleaseFormatError("frames index: a token or a (log, timestamp) occurs twice", path=path)
    by_shard: dict[int, list[tuple[int, str]]] = {}
    for _log, _ts, token, sid, row in rows:
        by_shard.setdefault(sid, []).append((row, token))
    _expect(sorted(by_shard), sorted(shards), "frames index shard ids (the manifest's shards)", path)
    for sid, members in by_shard.items():
        members.sort()
        rec, tokens = shards[sid], [tok for _, tok in members]
        _expect([r for r, _ in members], list(range(rec["frame_count"])), f"frames index rows of shard {sid}", path)
        if not _tokens_digest_ok(tokens, str(rec.get("frame_tokens_sha256"))):
            raise ReleaseChecksumError(f"shard {sid}: its frame tokens are not those of the manifest's "
                                       "frame_tokens_sha256", path=path, expected=rec.get("frame_tokens_sha256"))
        _expect([tokens[0], tokens[-1]], [rec.get("first_frame_token"), rec.get("last_frame_token")],
                f"shard {sid} first and last frame tokens", path)
    return _Frames([r[2] for r in rows], [r[0] for r in rows], np.array([r[1] for r in rows], np.int64),
                   [(int(r[3]), int(r[4])) for r in rows])


def _shard_ego_task(item: tuple[str, int, dict[str, Any]]) -> tuple[int, np.ndarray]:
    """(shard id, its ego status (n, 8) in the release's columns) from a geometry shard checked in full."""
    src, sid, rec = item
    n = rec["frame_count"]
    tensors = _checked_tensors(Path(src), rec["geometry"], f"geometry shard {sid}", _geometry_expect(rec))
    return sid, np.array(tensors["ego_status"], np.float32).reshape(n, NUM_EGO_STATUS)


def _geometry_expect(rec: dict[str, Any]) -> dict[str, tuple[tuple[int, ...], Any]]:
    return {"geometry": (tuple(rec["geometry"]["shape"]), np.float32),
            "ego_status": (tuple(rec["ego_status"]["shape"]), np.float32)}


def _sharded_samples(src: Path, manifest: dict[str, Any], frames: _Frames, ego: np.ndarray,
                     offsets: tuple[int, ...]) -> SampleTable:
    """meta/samples.parquet checked and read: each sample's frames by token (None: no frame there)."""
    t = _read_table(src, manifest["indices"]["samples"], "samples index",
                    ("token", "log_name", "frame_tokens", "trajectory"))
    path = _record_path(src, manifest["indices"]["samples"], "samples index")
    _expect(t.num_rows, manifest.get("sample_count"), "samples index rows (manifest sample_count)", path)
    index_of = {tok: i for i, tok in enumerate(frames.tokens)}
    tokens, logs = t.column("token").to_pylist(), t.column("log_name").to_pylist()
    if not all(isinstance(v, str) for v in tokens + logs):
        raise ReleaseFormatError("samples index: token and log_name must be strings (no nulls)", path=path)
    fi = np.full((t.num_rows, len(offsets)), -1, np.int32)
    traj = np.zeros((t.num_rows, NUM_TRAJECTORY_POSES * 3), np.float32)
    for i, (refs, poses) in enumerate(zip(t.column("frame_tokens").to_pylist(), t.column("trajectory").to_pylist())):
        if not isinstance(refs, list) or len(refs) != len(offsets) or not isinstance(poses, list) \
                or len(poses) != NUM_TRAJECTORY_POSES * 3:
            raise ReleaseFormatError(f"sample {tokens[i]}: frame_tokens or trajectory of the wrong length", path=path,
                                     expected=[len(offsets), NUM_TRAJECTORY_POSES * 3],
                                     actual=[len(refs or []), len(poses or [])])
        unknown = [r for r in refs if r is not None and r not in index_of]
        if unknown:
            raise ReleaseFormatError(f"sample {tokens[i]}: a frame token not in the frames index", path=path,
                                     actual=unknown[0])
        fi[i] = [index_of[r] if r is not None else -1 for r in refs]
        traj[i] = np.asarray(poses, np.float64)
    return _sample_table(tokens, logs, fi, traj.reshape(-1, NUM_TRAJECTORY_POSES, 3),
                         (frames.tokens, frames.logs, ego), offsets, path)


def _plan_sharded(src: Path, opts: ImportOptions) -> ReleasePlan:
    """Read and check the sharded layout (every geometry shard is hashed here: its ego status is per frame,
    which our store holds from its creation)."""
    manifest = _read_manifest(src)
    mpath = src / RELEASE_MANIFEST
    offsets = _check_schema(src, manifest)
    fp = manifest["fingerprint"]
    order, dim, preprocess, teacher = _fingerprint_facts(fp, mpath)
    shards = _shard_records(manifest, dim, mpath)
    _check_files_present(src, shards)
    frames = _frames_index(src, manifest, shards)
    logger.info(f"release {src}: sharded layout, {len(frames.tokens)} frames in {len(shards)} shards, "
                f"{manifest.get('sample_count')} samples, D={dim}; checking every geometry shard (SHA-256) for "
                "the frames' ego status")
    items = [(str(src), sid, rec) for sid, rec in sorted(shards.items())]
    with Progress(len(items), "check", unit="shards", enabled=opts.progress) as bar:
        ego_of = dict(_run_parallel(_shard_ego_task, items, opts, lambda _r: bar.update(1)))
    ego = np.stack([ego_of[sid][row] for sid, row in frames.refs])[:, list(EGO_COLUMNS)] if frames.refs else \
        np.zeros((0, NUM_EGO_STATUS), np.float32)
    samples = _sharded_samples(src, manifest, frames, ego, offsets)
    dataset = fp.get("dataset") if isinstance(fp.get("dataset"), dict) else {}
    return ReleasePlan(
        kind=LAYOUT_SHARDED, frame_tokens=frames.tokens, frame_logs=frames.logs, timestamp=frames.timestamp,
        ego_status=ego.astype(np.float32), frame_refs=frames.refs, units=shards, unit_keys={}, camera_order=order,
        samples=samples, frame_offsets=offsets, feature_dim=dim, source_hw=None, preprocess=preprocess,
        teacher=teacher, provenance={"release_fingerprint_sha256": manifest["fingerprint_sha256"]},
        source={"split": dataset.get("split"), "release_dataset": dataset, "not_in_release": dict(NOT_IN_RELEASE)})


# ---- the v1 pickle layout --------------------------------------------------------------------------------
def _load_pickle(path: Path) -> Any:
    """A v1 gzip pickle (run only with --trust-pickle: unpickling runs the code its writer chose)."""
    try:
        with gzip.open(path, "rb") as f:
            return pickle.load(f)
    except FileNotFoundError:
        raise ReleaseFormatError("file missing", path=path) from None
    except Exception as exc:  # a damaged pickle can fail in any way its opcodes allow
        raise ReleaseFormatError(f"cannot read the gzip pickle ({type(exc).__name__}: {exc})", path=path) from None


def _as_array(value: Any, name: str, path: Path) -> np.ndarray:
    """A pickled numpy array or torch tensor (the release's features are tensors) as a numpy array."""
    if isinstance(value, np.ndarray):
        return value
    if hasattr(value, "detach") and hasattr(value, "numpy"):
        return np.asarray(value.detach().cpu().numpy())
    raise ReleaseFormatError(f"{name!r} is a {type(value).__name__}, not an array or tensor", path=path)


def _plain_numbers(value: Any, name: str, path: Path) -> np.ndarray:
    """A number, a list of numbers or a 0-d / 1-d tensor (the release's ``schema_version`` is a 0-d tensor)
    as a flat array."""
    if isinstance(value, (int, float, list, tuple, np.integer, np.floating)):
        return np.asarray(value, np.float64).reshape(-1)
    return _as_array(value, name, path).reshape(-1)


def _v1_arrays(d: Any, path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, ...]]:
    """(images (T, V, H, W, 3) uint8, ego status (T, 8) float32, geometry (T, V, 519, D) float32, sample times
    in s) of a v1 features dict, every shape and dtype checked."""
    if not isinstance(d, dict):
        raise ReleaseFormatError("a v1 features pickle holds a dict", path=path, actual=type(d).__name__)
    for key in ("images", "ego_status", "geometry", "schema_version"):
        if key not in d:
            raise ReleaseFormatError(f"v1 features: no {key!r}", path=path,
                                     expected=["images", "ego_status", "geometry", "schema_version"])
    version = _plain_numbers(d["schema_version"], "schema_version", path)
    _expect(version.tolist(), [V1_SCHEMA_VERSION], "v1 schema_version", path)
    times = _plain_numbers(d.get("time_offsets_s", V1_TIME_OFFSETS_S), "time_offsets_s", path)
    offsets = tuple(float(t) for t in times)
    images, ego = _as_array(d["images"], "images", path), _as_array(d["ego_status"], "ego_status", path)
    geometry = _as_array(d["geometry"], "geometry", path)
    T, V = len(offsets), len(RELEASE_CAMERAS)
    if images.dtype != np.uint8 or images.ndim != 5 or images.shape[:2] != (T, V) or images.shape[-1] != 3:
        raise ReleaseFormatError("v1 images", path=path, expected=f"uint8 ({T}, {V}, H, W, 3)",
                                 actual=f"{images.dtype} {images.shape}")
    _expect((str(ego.dtype), ego.shape), ("float32", (T, NUM_EGO_STATUS)), "v1 ego_status", path)
    if geometry.dtype != np.float32 or geometry.shape[:3] != (T, V, PATCH_START + NUM_PATCHES) or geometry.ndim != 4:
        raise ReleaseFormatError("v1 geometry", path=path,
                                 expected=f"float32 ({T}, {V}, {PATCH_START + NUM_PATCHES}, D)",
                                 actual=f"{geometry.dtype} {geometry.shape}")
    return images, ego, geometry, offsets


def frame_key(images: np.ndarray, geometry: np.ndarray) -> str:
    """A v1 frame's identity: the SHA-256 of its images (V, H, W, 3) and geometry (V, 519, D), with their shapes
    (v1 stores no frame tokens; a frame shared by samples is byte-identical in each of their pickles)."""
    h = hashlib.sha256()
    for a in (images, geometry):
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).data)
    return h.hexdigest()


@dataclass(frozen=True)
class _V1Sample:
    path: str
    token: str
    log: str
    keys: tuple[str, ...]  # (T,) content key of each frame
    ego: np.ndarray  # (T, 8) float32, the release's columns
    trajectory: np.ndarray  # (8, 3) float32
    image_hw: tuple[int, int]
    feature_dim: int
    offsets_s: tuple[float, ...]


def _v1_sample_task(path_str: str) -> _V1Sample:
    """One v1 sample read: its frames' content keys, ego status and target."""
    path = Path(path_str)
    images, ego, geometry, offsets = _v1_arrays(_load_pickle(path), path)
    targets_path = path.with_name(V1_TARGETS)
    targets = _load_pickle(targets_path)
    if not isinstance(targets, dict) or "trajectory" not in targets:
        raise ReleaseFormatError("v1 targets: no 'trajectory'", path=targets_path)
    traj = _as_array(targets["trajectory"], "trajectory", targets_path)
    _expect(traj.shape, (NUM_TRAJECTORY_POSES, 3), "v1 trajectory shape", targets_path)
    keys = tuple(frame_key(images[t], geometry[t]) for t in range(len(offsets)))
    return _V1Sample(path_str, path.parent.name, path.parent.parent.name, keys, ego.astype(np.float32),
                     traj.astype(np.float32), (int(images.shape[2]), int(images.shape[3])), int(geometry.shape[3]),
                     offsets)


@dataclass
class _V1Frame:
    log: str
    unit: int
    row: int
    ego: np.ndarray  # (8,) the release's columns


def _v1_dedupe(samples: list[_V1Sample], cur: int) -> tuple[dict[str, _V1Frame], dict[str, str]]:
    """Unique frames by content key in first-seen order (samples sorted by (log, token)), and the sample token of
    every key that is some sample's current frame; a frame is in one log and has one ego status."""
    frames: dict[str, _V1Frame] = {}
    current_of: dict[str, str] = {}
    for u, s in enumerate(samples):
        path = Path(s.path)
        if len(set(s.keys)) != len(s.keys):
            raise ReleaseFormatError(f"sample {s.token} holds one frame at two of its times", path=path)
        for t, key in enumerate(s.keys):
            seen = frames.get(key)
            if seen is None:
                frames[key] = _V1Frame(s.log, u, t, s.ego[t])
            elif seen.log != s.log or not np.array_equal(seen.ego, s.ego[t], equal_nan=True):
                raise ReleaseFormatError(f"sample {s.token}: a frame of {samples[seen.unit].path} (same images and "
                                         "geometry) with another log or ego status", path=path,
                                         expected=[seen.log, seen.ego.tolist()], actual=[s.log, s.ego[t].tolist()])
        if s.keys[cur] in current_of:
            raise ReleaseFormatError(f"samples {current_of[s.keys[cur]]} and {s.token} have one current frame",
                                     path=path)
        current_of[s.keys[cur]] = s.token
    return frames, current_of


def _v1_consistent(samples: list[_V1Sample]) -> _V1Sample:
    """The first sample, after checking every sample has its frame size, feature size and sample times."""
    first = samples[0]
    for s in samples[1:]:
        _expect((s.image_hw, s.feature_dim, s.offsets_s), (first.image_hw, first.feature_dim, first.offsets_s),
                f"sample {s.token}: image size, feature size and sample times (those of {first.path})", Path(s.path))
    return first


def _plan_v1(src: Path, opts: ImportOptions) -> ReleasePlan:
    """Read every v1 pickle (in ``opts.workers`` processes), dedupe frames by content and plan our store."""
    files = sorted(str(p) for p in src.glob(f"*/*/{V1_FEATURES}"))
    logger.info(f"release {src}: v1 pickle layout, {len(files)} samples; reading each (--trust-pickle)")
    with Progress(len(files), "read", unit="samples", enabled=opts.progress) as bar:
        samples = sorted(_run_parallel(_v1_sample_task, files, opts, lambda _r: bar.update(1)),
                         key=lambda s: (s.log, s.token))
    first = _v1_consistent(samples)
    offsets = frame_offsets_from_seconds(first.offsets_s, Path(first.path))
    frames, current_of = _v1_dedupe(samples, offsets.index(0))
    keys = list(frames)  # grouped by log (samples are sorted by log), first-seen order within it
    index_of = {k: i for i, k in enumerate(keys)}
    logs = [frames[k].log for k in keys]
    rank = _ranks_in_log(logs)
    tokens = [current_of.get(k, f"{V1_FRAME_PREFIX}{k[:32]}") for k in keys]
    ego = np.stack([frames[k].ego for k in keys])[:, list(EGO_COLUMNS)].astype(np.float32)
    fi = np.array([[index_of[k] for k in s.keys] for s in samples], np.int32)
    table = _sample_table([s.token for s in samples], [s.log for s in samples], fi,
                          np.stack([s.trajectory for s in samples]), (tokens, logs, ego), offsets, src)
    content = schema.sha256_bytes(schema.canonical_json([[s.token, s.log, list(s.keys)] for s in samples]))
    pp = PreprocessConfig(source_hw=first.image_hw, interpolation=PIL_BICUBIC)
    preprocess = {**preprocess_record(pp), "teacher_pose_input": "unknown: a v1 cache records none",
                  "features_computed_on": "the release's own crops of the same raw frames, cut as these are (its "
                                          "image processor's Pillow bicubic resize and centre crop)"}
    return ReleasePlan(
        kind=LAYOUT_V1, frame_tokens=tokens, frame_logs=logs, timestamp=rank, ego_status=ego,
        frame_refs=[(frames[k].unit, frames[k].row) for k in keys], units=dict(enumerate(s.path for s in samples)),
        unit_keys={u: list(s.keys) for u, s in enumerate(samples)}, camera_order=tuple(range(len(CAMERAS))),
        samples=table, frame_offsets=offsets, feature_dim=first.feature_dim, source_hw=first.image_hw,
        preprocess=preprocess, teacher=_teacher_record(first.feature_dim, None, None),
        provenance={"release_content_sha256": content},
        source={"split": None, "not_in_release": {**NOT_IN_RELEASE, **NOT_IN_V1}})


def _ranks_in_log(logs: list[str]) -> np.ndarray:
    """(F,) int64: each frame's position among the frames of its log (the frames are grouped by log)."""
    out = np.zeros(len(logs), np.int64)
    for i in range(1, len(logs)):
        out[i] = out[i - 1] + 1 if logs[i] == logs[i - 1] else 0
    return out


# ---- the store's plan ------------------------------------------------------------------------------------
def cache_plan(rp: ReleasePlan, opts: ImportOptions, src: Path) -> CachePlan:
    """Our store's plan from the release's (cache.plan): fingerprinted like a build's, so a re-run with the
    same source and options continues the same store and any other is refused naming what differs."""
    F, M = len(rp.frame_tokens), len(CAMERAS)
    layout = schema.CacheLayout(
        num_frames=F, num_samples=len(rp.samples), cameras=CAMERAS, crop_hw=CROP_HW, num_patches=NUM_PATCHES,
        feature_dim=rp.feature_dim, frame_offsets=rp.frame_offsets, frames_per_shard=opts.frames_per_shard,
        feature_dtype=opts.feature_dtype, image_codec="none", feature_quant=opts.feature_quant)
    build_config = {"command": "import-release", "release_layout": rp.kind, "feature_dtype": opts.feature_dtype,
                    "feature_quant": opts.feature_quant, "frames_per_shard": opts.frames_per_shard,
                    "image_codec": "none", **rp.provenance}
    source = {"imported_from": str(src.resolve()), "release_layout": rp.kind, "data_root": None, "data_split": None,
              **rp.source}
    return CachePlan(
        layout=layout, frame_tokens=rp.frame_tokens, frame_logs=rp.frame_logs,
        frame_log_index=np.full(F, -1, np.int32), timestamp=rp.timestamp,
        global_pose=np.full((F, 3), np.nan), ego_status=rp.ego_status,
        intrinsics=np.full((F, M, 3, 3), np.nan, np.float32), cam2ego=np.full((F, M, 4, 4), np.nan, np.float32),
        samples=rp.samples, teacher=rp.teacher, preprocess=rp.preprocess, build_config=build_config, source=source,
        code_version=code_version_string())


# ---- converting shards (each by one writer) --------------------------------------------------------------
@dataclass(frozen=True)
class _ConvertJob:
    """What a converting process needs (sent once to each worker)."""

    out: str
    src: str
    kind: str
    units: dict[int, Any]
    unit_keys: dict[int, list[str]]
    frame_refs: list[tuple[int, int]]
    camera_order: tuple[int, ...]
    source_hw: tuple[int, int] | None
    code_version: str


class _ShardedSource:
    """Frames of the sharded layout; a shard's files are checked (SHA-256) when first read, and the last two
    shards stay mapped (a shard of ours covers frames of at most a few consecutive release shards)."""

    def __init__(self, job: _ConvertJob):
        self.src, self.units, self.order = Path(job.src), job.units, list(job.camera_order)
        self.open: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()

    def _shard(self, sid: int) -> tuple[np.ndarray, np.ndarray]:
        if sid not in self.open:
            rec = self.units[sid]
            images = _checked_tensors(self.src, rec["images"], f"image shard {sid}",
                                      {"images": (tuple(rec["images"]["shape"]), np.uint8)})["images"]
            geometry = _checked_tensors(self.src, rec["geometry"], f"geometry shard {sid}",
                                        _geometry_expect(rec))["geometry"]
            self.open[sid] = (images, geometry)  # (n, V, 224, 448, 3), (n, V, 519, D)
            while len(self.open) > 2:
                self.open.popitem(last=False)
        self.open.move_to_end(sid)
        return self.open[sid]

    def frames(self, unit: int, rows: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """(crops (r, M, 224, 448, 3) uint8, tokens (r, M, 519, D) float32) of ``rows``, our camera order."""
        images, geometry = self._shard(unit)
        ix = np.ix_(rows, self.order)
        return images[ix], geometry[ix]


class _PickleSource:
    """Frames of the v1 layout: a sample's pickle read again, each frame checked against its planned content key,
    its raw frames cut by our preprocessing (cache.preprocess)."""

    def __init__(self, job: _ConvertJob):
        assert job.source_hw is not None
        self.units, self.keys, self.order = job.units, job.unit_keys, list(job.camera_order)
        # Pillow's bicubic, as the release's Hugging Face image processor cut these frames for its model.
        self.pp = PreprocessConfig(source_hw=job.source_hw, interpolation=PIL_BICUBIC)

    def frames(self, unit: int, rows: list[int]) -> tuple[np.ndarray, np.ndarray]:
        path = Path(self.units[unit])
        images, _ego, geometry, _offsets = _v1_arrays(_load_pickle(path), path)
        for r in rows:
            key = frame_key(images[r], geometry[r])
            if key != self.keys[unit][r]:
                raise ReleaseChecksumError(f"frame {r} changed since this import read it", path=path,
                                           expected=self.keys[unit][r], actual=key)
        crops = np.stack([np.stack([preprocess_image(np.ascontiguousarray(images[r, v]), self.pp) for v in self.order])
                          for r in rows])  # (r, M, 224, 448, 3)
        return crops, geometry[np.ix_(rows, self.order)]


def _cast(tokens: np.ndarray, layout: schema.CacheLayout) -> tuple[np.ndarray, list[FrameStatus], CastError]:
    """(features for the writer, a status per frame, the cast error) of one shard's release tokens
    (n, M, S, D) float32. float16: cast here (what is measured is what is stored); int8: the writer quantises
    these float32 values with cache.quant, measured here through the same quantize/dequantize."""
    with np.errstate(over="ignore"):  # a value beyond float16's range becomes inf: the frame is marked below
        stored = tokens.astype(np.float16) if layout.feature_dtype == "float16" else tokens
    src_ok, stored_ok = finite_frames(tokens), finite_frames(stored)
    err, statuses = CastError(), []
    for i in range(len(tokens)):
        if not stored_ok[i]:
            why = "release geometry is not finite" if not src_ok[i] else "release geometry beyond float16's range"
            statuses.append(FrameStatus(False, schema.REASON_NONFINITE_FEATURES, why))
            continue
        statuses.append(FrameStatus(True))
        if layout.feature_dtype == "int8":
            decoded = dequantize(*quantize(tokens[i], layout.feature_quant))  # (M, S, D)
        else:
            decoded = stored[i].astype(np.float32)
        err.add(tokens[i], decoded)
    return stored, statuses, err


_WORKER: dict[str, Any] = {}


def _convert_init(job: _ConvertJob) -> None:
    _WORKER["job"] = job
    _WORKER["writer"] = CacheWriter(job.out)
    _WORKER["source"] = _ShardedSource(job) if job.kind == LAYOUT_SHARDED else _PickleSource(job)


def _convert_task(shard: int) -> dict[str, Any]:
    """Convert and write shard ``shard`` of our store (this process is its one writer)."""
    job, writer, source = _WORKER["job"], _WORKER["writer"], _WORKER["source"]
    L = writer.layout
    a, b = L.shard_range(shard)
    images = np.empty((b - a, L.num_cameras, *L.crop_hw, 3), np.uint8)
    tokens = np.empty((b - a, L.num_cameras, L.num_patches, L.feature_dim), np.float32)
    groups: dict[int, list[tuple[int, int]]] = {}
    for i, (unit, row) in enumerate(job.frame_refs[a:b]):
        groups.setdefault(unit, []).append((i, row))
    for unit, slots in groups.items():
        crops, feats = source.frames(unit, [row for _, row in slots])
        idx = [i for i, _ in slots]
        images[idx] = crops
        tokens[idx] = feats[:, :, PATCH_START:, :]  # the 7 special tokens dropped: (r, M, 512, D)
    features, statuses, err = _cast(tokens, L)
    writer.write_shard(shard, images, features, statuses,
                       {"importer": IMPORTER, "code_version": job.code_version, "cast_error": err.to_dict()})
    return {"shard": shard, "frames": b - a, "reasons": dict(Counter(s.reason for s in statuses))}


def _worker_start(owner: int, init: Callable[..., None] | None, initargs: tuple[Any, ...]) -> None:
    die_with_parent(owner)  # a killed import leaves no worker behind
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    try:
        import cv2

        cv2.setNumThreads(1)  # one core per worker: the pool gives the parallelism
    except ImportError:
        pass
    if init is not None:
        init(*initargs)


def _run_parallel(fn: Callable[[_T], _R], items: Sequence[_T], opts: ImportOptions, on_done: Callable[[_R], None],
                  init: Callable[..., None] | None = None, initargs: tuple[Any, ...] = ()) -> list[_R]:
    """``[fn(x) for x in items]`` in ``opts.workers`` processes (here with 1), ``on_done`` called on each result
    as it comes; a worker that dies is one error saying the done shards are kept."""
    if opts.workers <= 1 or len(items) <= 1:
        if init is not None:
            init(*initargs)
        out = []
        for item in items:
            out.append(fn(item))
            on_done(out[-1])
        return out
    results: dict[int, _R] = {}
    pool = ProcessPoolExecutor(max_workers=min(opts.workers, len(items)), mp_context=mp.get_context(opts.mp_context),
                               initializer=_worker_start, initargs=(os.getpid(), init, initargs))
    try:
        futures = {pool.submit(fn, item): i for i, item in enumerate(items)}
        for fut in as_completed(futures):
            results[futures[fut]] = fut.result()
            on_done(results[futures[fut]])
    except BrokenProcessPool:
        raise ReleaseImportError("an import worker process died (killed, e.g. by the OOM killer); the shards written "
                                 "before are kept: re-run the same command to resume") from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return [results[i] for i in range(len(items))]


# ---- the driver ------------------------------------------------------------------------------------------
def import_release(opts: ImportOptions) -> ImportResult:
    """Plan, create, convert the shards not done and finalize (module doc). Ctrl-C raises BuildInterrupted
    (pipeline.interrupt), which says how many shards are done and kept."""
    try:
        return _import(opts)
    except BuildInterrupted:
        raise
    except KeyboardInterrupt:
        raise interrupted(as_location(opts.out)) from None


def _import(opts: ImportOptions) -> ImportResult:
    t0 = time.perf_counter()
    src = Path(opts.src)
    kind = detect_layout(src, trust_pickle=opts.trust_pickle)
    out = as_location(opts.out)
    check_output_writable(out)
    rp = _plan_sharded(src, opts) if kind == LAYOUT_SHARDED else _plan_v1(src, opts)
    plan = cache_plan(rp, opts, src)
    L = plan.layout
    created = create_store(out, plan)
    if not created:
        remove_stale_temporaries(out)  # what a killed import left (its temp files)
    writer = CacheWriter(out)
    done_before = set(writer.done_shards())
    todo = [k for k in range(L.num_shards) if k not in done_before]
    logger.info(f"store {out.display()} {'created' if created else 'exists'}: {L.num_shards} shards of "
                f"{L.frames_per_shard} frames, {len(done_before)} already done, {len(todo)} to write")
    job = _ConvertJob(out=out.display(), src=str(src), kind=rp.kind, units=rp.units, unit_keys=rp.unit_keys,
                      frame_refs=rp.frame_refs, camera_order=rp.camera_order, source_hw=rp.source_hw,
                      code_version=plan.code_version)
    statuses: Counter = Counter()
    t_proc = time.perf_counter()
    total = sum(b - a for a, b in (L.shard_range(k) for k in todo))
    with Progress(total, "import", unit="frames", enabled=opts.progress) as bar:
        def done(r: dict[str, Any]) -> None:
            statuses.update(r["reasons"])
            bar.update(r["frames"])

        try:
            _run_parallel(_convert_task, todo, opts, done, init=_convert_init, initargs=(job,))
        finally:
            _WORKER.clear()  # converted here (one process): let go of its writer and mapped release files
    process_s = time.perf_counter() - t_proc
    cast = _store_cast_error(writer)
    finalized = _finish(out, writer, bool(todo), rp, cast, opts)
    result = ImportResult(
        src=str(src), out=out.display(), layout=rp.kind, created=created, shards_total=L.num_shards,
        shards_written=len(todo), shards_skipped=len(done_before), frames_written=total, statuses=dict(statuses),
        finalized=finalized, feature_dtype=opts.feature_dtype, cast_error=cast, num_frames=L.num_frames,
        num_samples=L.num_samples, frame_refs=int((plan.samples.frame_indices >= 0).sum()), process_s=process_s,
        wall_s=time.perf_counter() - t0, not_in_release=rp.source["not_in_release"])
    logger.info(result.summary())
    return result


def _store_cast_error(writer: CacheWriter) -> CastError:
    """The cast error over every done shard of the store (each marker keeps its own)."""
    total = CastError()
    for marker in writer.markers().values():
        total.merge(CastError.from_dict(marker["writer"]["cast_error"]))
    return total


def _finish(out: CacheLocation, writer: CacheWriter, wrote: bool, rp: ReleasePlan, cast: CastError,
            opts: ImportOptions) -> bool:
    """Finalize once every shard is done, with the import's section in the build report (manifest last)."""
    if len(writer.markers()) != writer.num_shards:
        return False
    if wrote or not is_finalized(out):  # a re-run over a finished store leaves its manifest alone
        section = {"release_layout": rp.kind, "feature_dtype": opts.feature_dtype,
                   "feature_quant": opts.feature_quant, "features_from": f"release tokens {PATCH_START}.. per view",
                   "cast_error": cast.to_dict(), "not_in_release": rp.source["not_in_release"]}
        finalize(out, report_extra={"import": section})
    return True
