"""The cache format: the one owner of every name, dtype, chunk/shard rule, codec and attribute key.

A cache is one Zarr v3 group (a directory). Frames are stored once, in (log, timestamp) order, and samples
reference them by frame index; see docs/design.md "Cache layout" for the table a plain zarr-python user reads.

Two kinds of arrays:

* **shard-owned** (``images``, ``features``, ``frame_valid``): written by the one process that owns the shard,
  one whole shard per assignment. Their shard (or, for ``frame_valid``, their chunk) is exactly
  ``frames_per_shard`` frames, so shard ``k`` covers frames ``[k * P, min((k + 1) * P, F))``.
* **plan-owned** (calibration, ego status, poses, timestamps, sample references and targets): known from the
  logs before any image is decoded and written once, when the store is created, from the plan.

A store built without a teacher (``wam-cache build --teacher none``, ``CacheLayout.features`` False) has no
``features`` array at all: everything else is the same, and it serves evaluation and prediction, which never
read teacher features (they are only the target of the training loss L_align).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from cache.quant import QUANT_SCHEMES
from cache.sample import NUM_EGO_STATUS, NUM_TRAJECTORY_POSES

FORMAT_NAME = "latent-wam-cache"
SCHEMA_VERSION = 2
"""Bump when an array, attribute or file changes meaning. Writers (build, finalize) work on stores of this
version only; readers also read the older versions of ``READABLE_SCHEMA_VERSIONS`` and refuse any other.

* 1: no per-chunk checksums (only the whole-object CRC-32C of each shard in its done marker).
* 2: every chunk ends with its CRC-32C (zarr v3's ``crc32c`` codec, the last codec of the chunk: on the inner
  chunks, one per frame, of the sharded ``images``/``features``, and on every chunk of the other arrays), so a
  reader checks exactly the bytes it reads."""
READABLE_SCHEMA_VERSIONS = (1, 2)
CHUNK_CHECKSUMS_SINCE = 2


def has_chunk_checksums(schema_version: int) -> bool:
    """Whether a store of this schema version stores a CRC-32C with every chunk (older stores: unchecked)."""
    return schema_version >= CHUNK_CHECKSUMS_SINCE

# ---- arrays ---------------------------------------------------------------------------------------------
IMAGES = "images"  # (F, M, H, W, 3) uint8: the exact crops the teacher saw
FEATURES = "features"  # (F, M, S, D) float16/float32: teacher patch features, NaN where not computed;
# int8: their 8-bit codes (cache.quant); absent from a store without features (CacheLayout.features False)
FEATURE_SCALE = "feature_scale"  # (F, M, S) float32, int8 stores only: each token's code step, NaN where the
# features were not computed
FEATURE_CHANNEL_SCALE = "feature_channel_scale"  # (F, M, D) float32, int8 stores with the token_channel scheme:
# each camera's per-channel scale over the frame's tokens
FRAME_VALID = "frame_valid"  # (F,) bool: usable for planning: every camera decoded and, in a store with
# features, finite teacher features
INTRINSICS = "intrinsics"  # (F, M, 3, 3) float32: K' in pixels of the crop
CAM2EGO = "cam2ego"  # (F, M, 4, 4) float32: camera -> ego (NAVSIM sensor2lidar), OpenCV camera axes
EGO_STATUS = "ego_status"  # (F, 8) float32: command one-hot(4), vx, vy, ax, ay (own ego frame)
GLOBAL_POSE = "global_pose"  # (F, 3) float64: x, y, yaw (pyquaternion yaw), rear axle
TIMESTAMP = "timestamp"  # (F,) int64 microseconds
SAMPLE_FRAMES = "sample_frames"  # (N, T) int32: frame index per offset, -1 missing
SAMPLE_TRAJECTORY = "sample_trajectory"  # (N, 8, 3) float32: target poses (x, y, heading) relative to current
SAMPLE_COMMAND = "sample_command"  # (N,) int8: index of the current frame's driving command

SHARD_ARRAYS = (IMAGES, FEATURES, FEATURE_SCALE, FEATURE_CHANNEL_SCALE, FRAME_VALID)
FRAME_PLAN_ARRAYS = (INTRINSICS, CAM2EGO, EGO_STATUS, GLOBAL_POSE, TIMESTAMP)
SAMPLE_PLAN_ARRAYS = (SAMPLE_FRAMES, SAMPLE_TRAJECTORY, SAMPLE_COMMAND)
PLAN_ARRAYS = FRAME_PLAN_ARRAYS + SAMPLE_PLAN_ARRAYS
ALL_ARRAYS = SHARD_ARRAYS + PLAN_ARRAYS
"""Every array a store can have; ``array_specs(layout)`` names those of a given layout."""

# ---- files inside the store (not Zarr nodes) --------------------------------------------------------------
MANIFEST = "manifest.json"  # written last by finalize: the completion marker
BUILD_REPORT = "build_report.json"  # invalid frames and why, frames without images, counts
DONE_DIR = "_done"  # one marker per finished shard
FAILED_DIR = "_failed"  # one record per shard that kept failing (removed when the shard is written)
CREATE_CLAIM = ".creating.json"  # object stores only: the claim of the process uploading a new store
INDEX_DIR = "index"
FRAMES_TABLE = f"{INDEX_DIR}/frames.parquet"
SAMPLES_TABLE = f"{INDEX_DIR}/samples.parquet"


def done_marker_name(shard: int) -> str:
    return f"{DONE_DIR}/shard_{shard:05d}.json"


def failed_record_name(shard: int) -> str:
    return f"{FAILED_DIR}/shard_{shard:05d}.json"


def shard_of_record(key: str) -> int | None:
    """Shard number of a ``_done/`` or ``_failed/`` key (None for any other file there)."""
    name = key.rsplit("/", 1)[-1]
    if not (name.startswith("shard_") and name.endswith(".json")):
        return None
    digits = name[len("shard_"):-len(".json")]
    return int(digits) if digits.isdigit() else None


# ---- root group attributes (provenance) -----------------------------------------------------------------
ATTR_FORMAT = "format"
ATTR_SCHEMA_VERSION = "schema_version"
ATTR_LAYOUT = "layout"  # CacheLayout.to_dict()
ATTR_PREPROCESS = "preprocess"  # resize / crop parameters of the crops
ATTR_TEACHER = "teacher"  # pipeline.teachers.base.TeacherInfo.to_dict()
ATTR_BUILD_CONFIG = "build_config"  # resolved build configuration
ATTR_SOURCE = "source"  # data root, data split, split name or split file
ATTR_CODE_VERSION = "code_version"  # git describe, else package version
ATTR_PLAN_SHA256 = "plan_sha256"  # fingerprint of the plan; a store refuses writers with another plan
ATTR_PLAN_FIELDS = "plan_fields"  # per-field digests, so a mismatch can name what differs
REQUIRED_ATTRS = (ATTR_FORMAT, ATTR_SCHEMA_VERSION, ATTR_LAYOUT, ATTR_TEACHER, ATTR_PLAN_SHA256)

# ---- per-frame status reasons (frames table column ``reason``) ------------------------------------------
REASON_OK = "ok"
REASON_NO_IMAGES = "no_images"  # expected: NAVSIM ships images only for history + current frames
REASON_MISSING_IMAGE = "missing_image"
REASON_CORRUPT_IMAGE = "corrupt_image"
REASON_MISSING_CAMERA = "missing_camera"
REASON_NONFINITE_POSE = "nonfinite_pose"
REASON_NONFINITE_FEATURES = "nonfinite_features"
REASON_BAD_FRAME = "bad_frame"  # any other unusable log entry (bad calibration, missing key)
REASON_IMAGE_OUTSIDE_SENSOR_ROOT = "image_outside_sensor_root"  # absolute or '..' camera path: never read
EXPECTED_REASONS = (REASON_OK, REASON_NO_IMAGES)
"""Reasons that are not bad input (``--strict`` does not fail on them)."""
ERROR_REASONS = (
    REASON_MISSING_IMAGE,
    REASON_CORRUPT_IMAGE,
    REASON_MISSING_CAMERA,
    REASON_NONFINITE_POSE,
    REASON_NONFINITE_FEATURES,
    REASON_BAD_FRAME,
    REASON_IMAGE_OUTSIDE_SENSOR_ROOT,
)

# ---- why a scene's sample was left out of the cache (build report ``excluded_samples``) ------------------
SAMPLE_REASON_TIMESTAMP_STEP = "timestamp_step"
"""Two consecutive log frames inside the sample's window are not one log step (0.5 s) apart: a gap, a jump
or a swap would label frames seconds apart as 0.5 s steps and put the targets at the wrong times."""
SAMPLE_EXCLUSION_REASONS = (SAMPLE_REASON_TIMESTAMP_STEP,)
ATTR_EXCLUDED_SAMPLES = "excluded_samples"
"""Root attribute: the scenes of the split left without a sample, ``[{token, log, reason, detail}]``; written
only when there are some (older stores, and builds that exclude none, have no such attribute)."""

# ---- codecs and chunking ----------------------------------------------------------------------------------
IMAGE_CODECS = ("none", "zstd")
"""How the crops are stored. ``none`` (the default): at the paper's feature size the crops are ~13% of a
frame's bytes, so lossless zstd saves little disk but its decode costs the loader more CPU than reading the
bytes (docs/benchmarks.md "Loader"; the same reasoning as for the features, which zstd shrinks
by only ~1.1x). ``zstd`` suits
caches whose features are small next to the crops (e.g. a 64-d teacher)."""
IMAGE_ZSTD_LEVEL = 3
"""Level of the ``zstd`` image codec: zstd's default trade-off."""
PLAN_ZSTD_LEVEL = 3
PLAN_CHUNK_ROWS = 16384
"""Plan-owned arrays are small (< 400 B per frame) and loaded whole by readers; big chunks, few files."""
FEATURE_DTYPES = ("float16", "float32", "int8")
"""float16 by default: the teacher runs in bf16 on GPU, and fp16 (11-bit mantissa) holds bf16 values (8-bit
mantissa) exactly within fp16's range, at half the bytes of float32. int8: symmetric 8-bit codes with float32
scales (cache.quant; ``feature_quant`` names the scheme), 0.50x the bytes of fp16 features."""
FEATURE_QUANT_NONE = "none"
"""``feature_quant`` of a float16/float32 store: the features are stored as they are."""
DEFAULT_FEATURE_QUANT = "token_channel"
"""The 8-bit scheme by default: the per-token scale alone lets ViT "massive activation" channels (50-100x the
rest) set every token's step and loses the ordinary channels (docs/benchmarks.md "8-bit features")."""
DEFAULT_FRAMES_PER_SHARD = 32


LAYOUT_FEATURE_QUANT = "feature_quant"
"""Layout record key of an int8 store's scheme (absent in float16/float32 stores)."""
LAYOUT_FEATURES = "features"
"""Layout record key: False in a store built without a teacher; absent (True) in every store with features."""


def _layout_features(d: dict[str, Any]) -> bool:
    value = d.get(LAYOUT_FEATURES, True)
    if not isinstance(value, bool):
        raise ValueError(f"layout key {LAYOUT_FEATURES!r} must be true or false, got {value!r}")
    return value


def explicit_layout_record(d: dict[str, Any]) -> dict[str, Any]:
    """A layout record with ``features`` spelled out (True where the key is absent), for comparing two."""
    return {**d, LAYOUT_FEATURES: d.get(LAYOUT_FEATURES, True)}


@dataclass(frozen=True)
class CacheLayout:
    """Shapes of one cache. Everything the arrays' metadata depends on, and nothing else."""

    num_frames: int
    num_samples: int
    cameras: tuple[str, ...]
    crop_hw: tuple[int, int]
    """(height, width) of the stored crops (the encoder's input); stored as ``image_hw`` in the layout record."""
    num_patches: int
    feature_dim: int
    frame_offsets: tuple[int, ...]
    frames_per_shard: int = DEFAULT_FRAMES_PER_SHARD
    feature_dtype: str = "float16"
    image_codec: str = "none"
    features: bool = True
    """False: built without a teacher (``--teacher none``): no ``features`` array, ``num_patches`` and
    ``feature_dim`` 0. Such a cache serves evaluation and prediction, not training with geometry distillation."""
    feature_quant: str = FEATURE_QUANT_NONE
    """The 8-bit scheme of an int8 store (cache.quant.QUANT_SCHEMES); ``none`` for float16/float32."""

    def __post_init__(self) -> None:
        if self.frames_per_shard < 1:
            raise ValueError(f"frames_per_shard must be >= 1, got {self.frames_per_shard}")
        if self.feature_dtype not in FEATURE_DTYPES:
            raise ValueError(f"feature_dtype must be one of {FEATURE_DTYPES}, got {self.feature_dtype!r}")
        if self.image_codec not in IMAGE_CODECS:
            raise ValueError(f"image_codec must be one of {IMAGE_CODECS}, got {self.image_codec!r}")
        if 0 not in self.frame_offsets:
            raise ValueError(f"frame_offsets {self.frame_offsets} must contain 0 (the current frame)")
        if self.num_frames < 0 or self.num_samples < 0:
            raise ValueError("num_frames and num_samples must be >= 0")
        if not self.cameras:
            raise ValueError("cameras must not be empty")
        quant_ok = (self.feature_quant in QUANT_SCHEMES if self.feature_dtype == "int8"
                    else self.feature_quant == FEATURE_QUANT_NONE)
        if not quant_ok:
            raise ValueError(f"feature_quant {self.feature_quant!r} does not fit feature_dtype {self.feature_dtype!r} "
                             f"(int8: one of {QUANT_SCHEMES}; float16/float32: {FEATURE_QUANT_NONE!r})")
        if not self.features and (self.num_patches or self.feature_dim):
            raise ValueError(f"a layout without features has num_patches and feature_dim 0, got "
                             f"{self.num_patches} and {self.feature_dim}")

    @property
    def num_cameras(self) -> int:
        return len(self.cameras)

    @property
    def num_offsets(self) -> int:
        return len(self.frame_offsets)

    @property
    def current_offset_index(self) -> int:
        return self.frame_offsets.index(0)

    @property
    def num_shards(self) -> int:
        return math.ceil(self.num_frames / self.frames_per_shard) if self.num_frames else 0

    def shard_range(self, shard: int) -> tuple[int, int]:
        if not 0 <= shard < self.num_shards:
            raise IndexError(f"shard {shard} out of range [0, {self.num_shards})")
        start = shard * self.frames_per_shard
        return start, min(start + self.frames_per_shard, self.num_frames)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "num_frames": self.num_frames,
            "num_samples": self.num_samples,
            "cameras": list(self.cameras),
            "image_hw": list(self.crop_hw),  # the on-disk key of format 1
            "num_patches": self.num_patches,
            "feature_dim": self.feature_dim,
            "frame_offsets": list(self.frame_offsets),
            "frames_per_shard": self.frames_per_shard,
            "feature_dtype": self.feature_dtype,
            "image_codec": self.image_codec,
        }
        if not self.features:
            # Only then: the record of a store with features stays as it was before the key existed, so the
            # plan fingerprint of a build started by earlier code still matches when it is resumed.
            d[LAYOUT_FEATURES] = False
        if self.feature_dtype == "int8":  # likewise: only int8 stores record their scheme
            d[LAYOUT_FEATURE_QUANT] = self.feature_quant
        return d

    @property
    def feature_arrays(self) -> tuple[str, ...]:
        """The arrays that hold the teacher features: ``features`` (+ its scales in an int8 store); none
        without features."""
        if not self.features:
            return ()
        if self.feature_dtype != "int8":
            return (FEATURES,)
        return (FEATURES, FEATURE_SCALE) + ((FEATURE_CHANNEL_SCALE,) if self.feature_quant == "token_channel" else ())

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CacheLayout":
        return cls(
            num_frames=int(d["num_frames"]),
            num_samples=int(d["num_samples"]),
            cameras=tuple(d["cameras"]),
            crop_hw=(int(d["image_hw"][0]), int(d["image_hw"][1])),
            num_patches=int(d["num_patches"]),
            feature_dim=int(d["feature_dim"]),
            frame_offsets=tuple(int(o) for o in d["frame_offsets"]),
            frames_per_shard=int(d["frames_per_shard"]),
            feature_dtype=str(d["feature_dtype"]),
            # Caches written before the codec was a layout field stored their crops with zstd.
            image_codec=str(d.get("image_codec", "zstd")),
            features=_layout_features(d),
            feature_quant=str(d.get(LAYOUT_FEATURE_QUANT, FEATURE_QUANT_NONE)),
        )


@dataclass(frozen=True)
class ArraySpec:
    """How one array is created. ``chunks`` is the read unit; ``shards`` the stored object (None: unsharded)."""

    name: str
    shape: tuple[int, ...]
    dtype: str
    chunks: tuple[int, ...]
    shards: tuple[int, ...] | None
    compressor: str  # "none" or "zstd"
    zstd_level: int | None
    fill_value: Any
    dimension_names: tuple[str, ...]
    owner: str  # "shard" or "plan"
    checksum: bool = True  # each (inner) chunk ends with its CRC-32C (zarr's ``crc32c`` codec, applied last)

    @property
    def itemsize(self) -> int:
        return np.dtype(self.dtype).itemsize

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * self.itemsize

    def codec_description(self) -> str:
        """The compression (the chunk checksum is not part of it: see ``checksum``)."""
        return "none" if self.compressor == "none" else f"zstd(level={self.zstd_level})"


def array_specs(layout: CacheLayout, schema_version: int | None = None) -> dict[str, ArraySpec]:
    """The arrays of a cache with this layout, in creation order, as a store of ``schema_version`` (default:
    the current one) has them (the chunk checksums are what differs between versions); without ``features``
    for a layout without features."""
    F, N, M = layout.num_frames, layout.num_samples, layout.num_cameras
    H, W = layout.crop_hw
    S, D, T, P = layout.num_patches, layout.feature_dim, layout.num_offsets, layout.frames_per_shard
    rows = max(1, min(PLAN_CHUNK_ROWS, F))
    srows = max(1, min(PLAN_CHUNK_ROWS, N))
    p = P  # the last shard may extend past the last frame (it is then partial)

    def plan(name: str, shape: tuple[int, ...], dtype: str, dims: tuple[str, ...], fill: float | int,
             chunk_rows: int) -> ArraySpec:
        return ArraySpec(name, shape, dtype, (chunk_rows,) + shape[1:], None, "zstd", PLAN_ZSTD_LEVEL, fill, dims,
                         "plan", checked)

    checked = has_chunk_checksums(SCHEMA_VERSION if schema_version is None else schema_version)

    image_level = IMAGE_ZSTD_LEVEL if layout.image_codec == "zstd" else None
    specs = [
        # One inner chunk = one frame (all cameras): a frame is one contiguous byte range in its shard.
        ArraySpec(IMAGES, (F, M, H, W, 3), "uint8", (1, M, H, W, 3), (p, M, H, W, 3), layout.image_codec,
                  image_level, 0, ("frame", "camera", "y", "x", "rgb"), "shard", checked),
        # Features uncompressed: fp16 features compress only ~1.03-1.19x with zstd and the decode would cost
        # ~1 s of CPU per GB read, more than the disk time it saves.
        ArraySpec(FEATURES, (F, M, S, D), layout.feature_dtype, (1, M, S, D), (p, M, S, D), "none", None,
                  0 if layout.feature_dtype == "int8" else float("nan"), ("frame", "camera", "patch", "channel"),
                  "shard", checked),
        # The 8-bit features' scales (cache.quant), chunked per frame like the codes; float32 so that
        # dequantising is one multiply in the precision the loss runs in.
        ArraySpec(FEATURE_SCALE, (F, M, S), "float32", (1, M, S), (p, M, S), "none", None, float("nan"),
                  ("frame", "camera", "patch"), "shard", checked),
        ArraySpec(FEATURE_CHANNEL_SCALE, (F, M, D), "float32", (1, M, D), (p, M, D), "none", None, float("nan"),
                  ("frame", "camera", "channel"), "shard", checked),
        # Chunk = one shard's frames, so the shard's owner owns the whole chunk.
        ArraySpec(FRAME_VALID, (F,), "bool", (p,), None, "zstd", PLAN_ZSTD_LEVEL, False, ("frame",), "shard",
                  checked),
        plan(INTRINSICS, (F, M, 3, 3), "float32", ("frame", "camera", "row", "col"), float("nan"), rows),
        plan(CAM2EGO, (F, M, 4, 4), "float32", ("frame", "camera", "row", "col"), float("nan"), rows),
        plan(EGO_STATUS, (F, NUM_EGO_STATUS), "float32", ("frame", "field"), float("nan"), rows),
        plan(GLOBAL_POSE, (F, 3), "float64", ("frame", "xyyaw"), float("nan"), rows),
        plan(TIMESTAMP, (F,), "int64", ("frame",), 0, rows),
        plan(SAMPLE_FRAMES, (N, T), "int32", ("sample", "offset"), -1, srows),
        plan(SAMPLE_TRAJECTORY, (N, NUM_TRAJECTORY_POSES, 3), "float32", ("sample", "pose", "xyheading"),
             float("nan"), srows),
        plan(SAMPLE_COMMAND, (N,), "int8", ("sample",), -1, srows),
    ]
    feature_like = {FEATURES, FEATURE_SCALE, FEATURE_CHANNEL_SCALE}
    return {s.name: s for s in specs if s.name not in feature_like or s.name in layout.feature_arrays}


def shard_arrays(layout: CacheLayout) -> tuple[str, ...]:
    """The shard-owned arrays of a store with this layout (``SHARD_ARRAYS`` that ``array_specs`` has)."""
    specs = array_specs(layout)
    return tuple(n for n in SHARD_ARRAYS if n in specs)


def frame_nbytes(layout: CacheLayout) -> dict[str, int]:
    """Stored bytes of one frame in each per-frame array (images and the feature arrays), before any codec."""
    specs = array_specs(layout)
    return {name: int(np.prod(specs[name].shape[1:])) * np.dtype(specs[name].dtype).itemsize
            for name in frame_chunked_arrays(layout)}


def frame_chunked_arrays(layout: CacheLayout) -> tuple[str, ...]:
    """The shard arrays chunked per frame (each frame's chunk with its own CRC-32C): images and the features'."""
    return (IMAGES,) + layout.feature_arrays


def shard_chunk_key(spec: ArraySpec, shard: int) -> str:
    """Store key (relative to the group) of shard ``shard`` of a shard-owned array (default v3 chunk keys)."""
    assert spec.owner == "shard", spec.name
    tail = "/".join(["0"] * (len(spec.shape) - 1))
    return f"{spec.name}/c/{shard}" + (f"/{tail}" if tail else "")


def canonical_json(obj: Any) -> bytes:
    """JSON with sorted keys and no whitespace variation: the same bytes from any process."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True).encode()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()
