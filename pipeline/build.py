"""``wam-cache build``: NAVSIM logs -> a deduplicated, sharded Zarr feature cache.

The job, in order:

1. **Fail fast.** The output must be writable, the split must resolve, every log it names must exist and
   the teacher must build, before any log is read in bulk.
2. **Plan** (:func:`plan_build`). Read every log of the split once, build each sample (frames at
   ``frame_offsets`` and the 8-pose target, pipeline.splits.build_sample), and dedupe frames: each unique
   (log, frame) is stored once, in (log, timestamp) order, and samples reference frames by index. Frames
   whose log entry is unusable (missing camera, non-finite pose, bad calibration) are marked invalid here.
3. **Create** the store from the plan (cache.writer.create_store: any process may do it, one wins).
4. **Process shards** owned by this process (``k % num_shards == shard_index``), skipping done ones:
   image decode + preprocessing run in a pool of worker processes (forkserver/spawn: no forked zarr or
   torch threads) and flow through a bounded window into teacher inference, batched over frames within a
   shard (so the batches, and hence the features, are the same however the work is split or resumed),
   then a writer thread writes each shard whole while the teacher works on the next one.
   With ``executor="ray"`` (pipeline.ray_executor) the same shard processing runs as Ray tasks across a
   cluster, each asking for its GPU and CPUs; a failed shard is retried a bounded number of times, and one
   that keeps failing is reported without stopping the others.
5. **Finalize** when every shard of the store is done (else another process or `wam-cache finalize` does).

``out`` is a directory or an fsspec URL (``s3://bucket/prefix/navtrain.zarr``): every file of the store goes
through cache.location (``storage_options`` for endpoint and credentials).

Bad input never stops a build unless ``strict``: the frame is stored invalid with its reason (frame table,
``build_report.json``), samples keep it masked. Frames without any image that only serve as future frames
(+4/+8) are expected with NAVSIM's navtrain download and recorded as ``no_images``.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import signal
import sys
import threading
import time
from collections import Counter, deque
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from cache import schema
from cache.index import SampleTable
from cache.location import as_location
from cache.writer import (
    CachePlan,
    CacheWriter,
    FrameStatus,
    check_output_writable,
    create_store,
    finalize,
    finite_frames,
    is_finalized,
    shards_for_process,
    write_progress_report,
)
from wamcore.progress import Progress
from wamcore.version import code_version_string

from .errors import FrameError, ImageError, LogReadError, PipelineError, SampleError
from .geometry import PreprocessConfig, adjust_intrinsics, cam2ego_matrix, preprocess_image, relative_cam2world
from .navsim_logs import FrameRecord, load_image, load_log, logs_dir, parse_frame, resolve_data_root, sensor_root
from .ray_executor import RayConfig
from .splits import SampleConfig, Scene, build_sample, filter_scenes


class BuildInputError(PipelineError):
    """``--strict``: a frame of the input is bad (names the file and token)."""


@dataclass(frozen=True)
class BuildConfig:
    """Everything ``wam-cache build`` needs. Fields marked *plan* are recorded in the cache and must be the
    same for every process filling one store; the others are per-process."""

    out: str
    """Output store: a directory or an fsspec URL such as s3://bucket/prefix/navtrain.zarr (plan: no)."""
    split: str | None = None
    """NAVSIM split name (navtrain, navtest, ...), resolved from a devkit checkout (plan)."""
    split_file: str | None = None
    """A scene-filter YAML instead of --split (plan)."""
    data_split: str | None = None
    """navsim_logs/ subfolder for --split-file (inferred from its log_names when None) (plan)."""
    data_root: str | None = None
    """OpenScene data root; None -> $OPENSCENE_DATA_ROOT."""
    devkit_root: str | None = None
    """NAVSIM devkit checkout for --split; None -> $NAVSIM_DEVKIT_ROOT."""
    teacher: str = "tiny"
    """Registered teacher (plan)."""
    teacher_weights: str | None = None
    """Local checkpoint of the teacher (its sha256 is recorded) (plan)."""
    teacher_options: dict[str, Any] = field(default_factory=dict)
    """Extra teacher constructor options, e.g. tiny's feature_dim / seed (plan)."""
    device: str = "cpu"
    """Teacher device: cpu or cuda (bf16 autocast on CUDA)."""
    batch_size: int = 8
    """Frames per teacher call (plan: batch composition can change the last bits of the features)."""
    workers: int = 2
    """Image decode/preprocess worker processes; 0 decodes in the main process (no overlap; debugging)."""
    num_shards: int = 1
    """Number of cooperating build processes (e.g. a Slurm array's size); not the store's shard count."""
    shard_index: int = 0
    """This process's index in [0, num_shards): it fills the store's shards k with k % num_shards == shard_index."""
    strict: bool = False
    """Fail on the first bad input frame instead of recording it invalid."""
    frames_per_shard: int = schema.DEFAULT_FRAMES_PER_SHARD
    """Frames per Zarr shard (plan); 32 frames of 2048-d fp16 features = 201 MB objects (storage.md §1.7)."""
    feature_dtype: str = "float16"
    """Stored feature dtype: float16 or float32 (plan)."""
    image_codec: str = "none"
    """How the crops are stored: none or zstd (plan; cache.schema.IMAGE_CODECS says when zstd pays)."""
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    sample: SampleConfig = field(default_factory=SampleConfig)
    prefetch_frames: int | None = None
    """Bound on frames being decoded or waiting for the teacher (~0.9 MB each); None -> max(4 * batch_size,
    4 * workers)."""
    mp_context: str = "forkserver"
    """Start method of the decode pool: forkserver or spawn (never fork: see storage.md §0.5)."""
    progress: bool = True
    finalize: bool = True
    """Finalize at the end when every shard of the store is done."""
    storage_options: dict[str, Any] = field(default_factory=dict)
    """fsspec options for a URL ``out`` (endpoint_url, key, secret, ...); never recorded in the cache."""
    executor: str = "local"
    """Who processes the shards: ``local`` (this process and its decode pool) or ``ray`` (Ray tasks)."""
    ray: RayConfig = field(default_factory=RayConfig)
    """Ray executor settings (address, retries, shards per task, CPUs/GPUs per task)."""

    def __post_init__(self) -> None:
        if (self.split is None) == (self.split_file is None):
            raise ValueError("give exactly one of --split NAME and --split-file PATH")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.workers < 0:
            raise ValueError(f"workers must be >= 0, got {self.workers}")
        if self.num_shards < 1 or not 0 <= self.shard_index < self.num_shards:
            raise ValueError(f"--shard-index must be in [0, --num-shards={self.num_shards}), got {self.shard_index}")
        if self.frames_per_shard < 1:
            raise ValueError(f"frames_per_shard must be >= 1, got {self.frames_per_shard}")
        if self.feature_dtype not in schema.FEATURE_DTYPES:
            raise ValueError(f"feature_dtype must be one of {schema.FEATURE_DTYPES}, got {self.feature_dtype!r}")
        if self.image_codec not in schema.IMAGE_CODECS:
            raise ValueError(f"image_codec must be one of {schema.IMAGE_CODECS}, got {self.image_codec!r}")
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ValueError(f"device must be cpu or cuda, got {self.device!r}")
        if self.mp_context not in ("forkserver", "spawn"):
            raise ValueError(f"mp_context must be forkserver or spawn, got {self.mp_context!r}")
        if self.executor not in ("local", "ray"):
            raise ValueError(f"executor must be local or ray, got {self.executor!r}")

    def plan_config(self) -> dict[str, Any]:
        """The fields that determine the stored bytes (recorded as the ``build_config`` attribute)."""
        split_file = None
        if self.split_file:  # by name and content, not path: every machine of a Slurm array must agree
            import hashlib

            p = Path(self.split_file)
            split_file = {"name": p.name, "sha256": hashlib.sha256(p.read_bytes()).hexdigest()}
        return {
            "split": self.split,
            "split_file": split_file,
            "data_split": self.data_split,
            "teacher": self.teacher,
            "teacher_options": dict(sorted(self.teacher_options.items())),
            "batch_size": self.batch_size,
            "frames_per_shard": self.frames_per_shard,
            "feature_dtype": self.feature_dtype,
            "image_codec": self.image_codec,
            "sample": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.sample).items()},
        }


# ---------------------------------------------------------------------------------------------------
# Planning


@dataclass
class PlannedFrame:
    token: str
    log_name: str
    log_index: int
    timestamp: int
    record: FrameRecord | None  # None when the log entry is unusable
    reason: str  # schema.REASON_OK or the plan-time problem
    detail: str
    needs_images: bool  # referenced at an offset <= 0 by some sample (NAVSIM ships images for those)


@dataclass
class ShardInputs:
    """What processing some shards needs from the plan, and nothing more (a Ray task gets only its own)."""

    sensor_root: Path
    code_version: str
    frames: dict[int, PlannedFrame]  # global frame index -> planned frame
    intrinsics: dict[int, np.ndarray]  # (M, 3, 3) K' per frame
    cam2ego: dict[int, np.ndarray]  # (M, 4, 4) per frame


@dataclass
class BuildPlan:
    data_root: Path
    data_split: str
    sensor_root: Path
    scenes: list[Scene]
    frames: list[PlannedFrame]
    cache_plan: CachePlan

    def shard_inputs(self, shards: Sequence[int]) -> ShardInputs:
        L, cp = self.cache_plan.layout, self.cache_plan
        idx = [i for k in shards for i in range(*L.shard_range(k))]
        return ShardInputs(self.sensor_root, cp.code_version, {i: self.frames[i] for i in idx},
                           {i: cp.intrinsics[i] for i in idx}, {i: cp.cam2ego[i] for i in idx})


def _nan_record(raw: dict, log_name: str, index: int) -> FrameRecord:
    """Placeholder for an unusable log entry: keeps its token/timestamp, NaN everywhere else, so samples
    that reference it get a NaN target (trajectory_valid False) instead of failing."""
    token = raw.get("token") if isinstance(raw.get("token"), str) else f"{log_name}#{index}"
    ts = raw.get("timestamp")
    return FrameRecord(
        token=token,
        log_name=log_name,
        timestamp=int(ts) if isinstance(ts, (int, np.integer)) else -1,
        pose=np.full(3, np.nan),
        velocity=np.full(2, np.nan),
        acceleration=np.full(2, np.nan),
        driving_command=np.array([0, 0, 0, 1], np.int64),  # unknown
        roadblock_ids=(),
        cameras={},
    )


def _classify_frame_error(raw: dict, cameras: Sequence[str]) -> str:
    """Why parse_frame refused a log entry, as a frame-table reason."""
    cams = raw.get("cams")
    if not isinstance(cams, dict) or any(c not in cams for c in cameras):
        return schema.REASON_MISSING_CAMERA
    for key in ("ego2global_translation", "ego2global_rotation"):
        try:
            if not np.all(np.isfinite(np.asarray(raw.get(key), dtype=np.float64))):
                return schema.REASON_NONFINITE_POSE
        except (TypeError, ValueError):
            pass
    return schema.REASON_BAD_FRAME


def _parse_log(log_path: Path, cameras: Sequence[str]) -> tuple[list[FrameRecord], dict[int, tuple[str, str]]]:
    """Typed frames of a log; unusable entries become NaN placeholders listed in the second result."""
    raw_frames = load_log(log_path)
    log_name = log_path.name.removesuffix(".pkl")
    records: list[FrameRecord] = []
    bad: dict[int, tuple[str, str]] = {}
    for i, raw in enumerate(raw_frames):
        try:
            records.append(parse_frame(raw, log_path=log_path, cameras=cameras, index=i))
        except FrameError as exc:
            records.append(_nan_record(raw, log_name, i))
            bad[i] = (_classify_frame_error(raw, cameras), str(exc))
    return records, bad


def check_logs_exist(logs_folder: Path, log_names: Sequence[str] | None) -> None:
    if not log_names:
        return
    missing = [n for n in log_names if not (logs_folder / f"{n}.pkl").is_file()]
    if missing:
        raise LogReadError(
            f"{len(missing)} log(s) named by the split are missing, e.g. {missing[:3]}", path=logs_folder
        )


def plan_build(cfg: BuildConfig, teacher_info: dict[str, Any], *, num_patches: int,
               inputs: tuple | None = None) -> BuildPlan:
    """Read the split's logs and make the frame/sample plan (no image is opened here)."""
    data_root, data_split, scene_filter = inputs if inputs is not None else resolve_inputs(cfg)
    scenes = scan_scenes(cfg, data_root, data_split, scene_filter)
    sensors = sensor_root(data_root, data_split)
    scfg = cfg.sample
    cameras = scfg.cameras
    by_log: dict[Path, list[Scene]] = {}
    for sc in scenes:
        by_log.setdefault(sc.log_path, []).append(sc)

    frames: dict[tuple[str, int], PlannedFrame] = {}
    samples: list[tuple[Any, list[tuple[str, int]]]] = []  # (SampleSpec, frame keys per offset or None)
    bar = Progress(len(by_log), "plan", unit="logs", enabled=cfg.progress)
    with bar:
        for log_path in sorted(by_log, key=lambda p: p.name):
            records, bad = _parse_log(log_path, cameras)
            log_name = log_path.name.removesuffix(".pkl")
            for sc in sorted(by_log[log_path], key=lambda s: s.current_index):
                try:
                    spec = build_sample(records, sc.current_index, scfg)
                except SampleError as exc:
                    raise SampleError(f"{exc.detail} (use a split with num_future_frames >= "
                                      f"{scfg.future_frames_needed})", path=log_path, token=sc.token) from None
                keys = []
                for off, li in zip(scfg.frame_offsets, spec.frame_log_indices):
                    if li < 0:
                        keys.append(None)
                        continue
                    key = (log_name, li)
                    if key not in frames:
                        rec = records[li]
                        reason, detail = bad.get(li, (schema.REASON_OK, ""))
                        frames[key] = PlannedFrame(rec.token, log_name, li, rec.timestamp,
                                                   None if li in bad else rec, reason, detail, False)
                    if off <= 0:
                        frames[key].needs_images = True
                    keys.append(key)
                samples.append((spec, keys))
            bar.update(1)

    # Dedupe + order: each unique frame once, sorted by (log, timestamp); log index breaks ties.
    ordered = sorted(frames.values(), key=lambda f: (f.log_name, f.timestamp, f.log_index))
    index_of = {(f.log_name, f.log_index): i for i, f in enumerate(ordered)}
    F, N, M = len(ordered), len(samples), len(cameras)
    T = len(scfg.frame_offsets)
    crop_w, crop_h = cfg.preprocess.crop_size
    layout = schema.CacheLayout(
        num_frames=F, num_samples=N, cameras=tuple(cameras), image_hw=(crop_h, crop_w), num_patches=num_patches,
        feature_dim=int(teacher_info["feature_dim"]), frame_offsets=tuple(scfg.frame_offsets),
        frames_per_shard=cfg.frames_per_shard, feature_dtype=cfg.feature_dtype, image_codec=cfg.image_codec,
    )
    intrinsics = np.full((F, M, 3, 3), np.nan, np.float32)
    cam2ego = np.full((F, M, 4, 4), np.nan, np.float32)
    ego_status = np.full((F, schema.NUM_EGO_STATUS), np.nan, np.float32)
    pose = np.full((F, 3), np.nan, np.float64)
    for i, f in enumerate(ordered):
        if f.record is None:
            continue
        r = f.record
        cams = [r.cameras[c] for c in cameras]
        intrinsics[i] = adjust_intrinsics(np.stack([c.intrinsic for c in cams]), cfg.preprocess)
        cam2ego[i] = cam2ego_matrix(np.stack([c.sensor2lidar_rotation for c in cams]),
                                    np.stack([c.sensor2lidar_translation for c in cams]))
        ego_status[i] = r.ego_status
        pose[i] = r.pose
    fi = np.full((N, T), -1, np.int32)
    for s, (_spec, keys) in enumerate(samples):
        for t, key in enumerate(keys):
            if key is not None:
                fi[s, t] = index_of[key]
    sample_table = SampleTable(
        token=[spec.token for spec, _ in samples],
        log=[spec.log_name for spec, _ in samples],
        current_frame=fi[:, layout.current_offset_index].astype(np.int64),
        frame_indices=fi,
        command=np.array([spec.command for spec, _ in samples], np.int8),
        trajectory=np.stack([spec.trajectory for spec, _ in samples]).astype(np.float32) if N else
        np.zeros((0, schema.NUM_TRAJECTORY_POSES, 3), np.float32),
    )
    pp = cfg.preprocess
    cache_plan = CachePlan(
        layout=layout,
        frame_tokens=[f.token for f in ordered],
        frame_logs=[f.log_name for f in ordered],
        frame_log_index=np.array([f.log_index for f in ordered], np.int32),
        timestamp=np.array([f.timestamp for f in ordered], np.int64),
        global_pose=pose,
        ego_status=ego_status,
        intrinsics=intrinsics,
        cam2ego=cam2ego,
        samples=sample_table,
        teacher=teacher_info,
        preprocess={"source_size_wh": list(pp.source_size), "resize_size_wh": list(pp.resize_size),
                    "crop_size_wh": list(pp.crop_size), "interpolation": pp.interpolation,
                    "crop": "centre, integer offsets (resize - crop) // 2", "normalization": "none (uint8 RGB)",
                    "teacher_pose_input": "camera-to-world relative to view 0 (OpenCV axes)"},
        build_config={**cfg.plan_config(), "data_split": data_split},
        source={"data_root": str(data_root), "data_split": data_split, "split": cfg.split,
                "split_file": str(cfg.split_file) if cfg.split_file else None, "sensor_root": str(sensors)},
        code_version=code_version_string(),
    )
    return BuildPlan(data_root, data_split, sensors, scenes, ordered, cache_plan)


def resolve_inputs(cfg: BuildConfig):
    """(data_root, data_split, scene_filter) without reading any log: a missing data root, an unknown split
    and logs named by the split but absent fail here, at once."""
    from .splits import resolve_split, resolve_split_file

    data_root = resolve_data_root(cfg.data_root)
    if cfg.split is not None:
        data_split, scene_filter = resolve_split(cfg.split, cfg.devkit_root)
        if cfg.data_split is not None and cfg.data_split != data_split:
            raise PipelineError(f"split {cfg.split!r} reads data split {data_split!r}, not --data-split {cfg.data_split!r}")
    else:
        data_split, scene_filter = resolve_split_file(cfg.split_file, data_root, cfg.data_split)
    logs = logs_dir(data_root, data_split)
    sensor_root(data_root, data_split)
    check_logs_exist(logs, scene_filter.log_names)
    return data_root, data_split, scene_filter


def scan_scenes(cfg: BuildConfig, data_root: Path, data_split: str, scene_filter) -> list[Scene]:
    logs = logs_dir(data_root, data_split)
    scenes = filter_scenes(logs, scene_filter, data_split=data_split, progress=cfg.progress)
    if not scenes:
        raise PipelineError("the split selects no scenes", path=logs)
    return scenes


# ---------------------------------------------------------------------------------------------------
# Decode workers (run in spawned/forkserver processes: this module must not import torch at top level)


@dataclass(frozen=True)
class DecodeTask:
    frame: int
    token: str
    image_paths: tuple[str, ...]  # relative to the sensor root, in camera order


@dataclass
class DecodedFrame:
    frame: int
    crops: np.ndarray | None  # (M, H, W, 3) uint8; zeros for cameras that failed
    camera_status: list[tuple[str, str]]  # per camera: ("ok"|"missing"|"corrupt", detail)
    decode_s: float
    preprocess_s: float


_WORKER: dict[str, Any] = {}


def _worker_init(sensor: str, preprocess: PreprocessConfig) -> None:
    import cv2

    cv2.setNumThreads(1)  # one core per worker: the pool provides the parallelism
    # Ctrl-C reaches the whole process group; only the main process handles it (it shuts the pool down and
    # reports what was kept), so a worker does not die mid-task printing its own traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _WORKER["sensor"] = sensor
    _WORKER["preprocess"] = preprocess


def decode_frame(task: DecodeTask, sensor: str | None = None, preprocess: PreprocessConfig | None = None) -> DecodedFrame:
    """Decode and preprocess the M camera images of one frame; failures are reported per camera."""
    sensor = sensor if sensor is not None else _WORKER["sensor"]
    pp = preprocess if preprocess is not None else _WORKER["preprocess"]
    cw, ch = pp.crop_size
    crops = np.zeros((len(task.image_paths), ch, cw, 3), np.uint8)
    status: list[tuple[str, str]] = []
    t_dec = t_pre = 0.0
    for m, rel in enumerate(task.image_paths):
        path = Path(sensor) / rel
        if not path.is_file():
            status.append(("missing", str(path)))
            continue
        t0 = time.perf_counter()
        try:
            img = load_image(sensor, rel, token=task.token, expected_size=pp.source_size)
        except ImageError as exc:
            t_dec += time.perf_counter() - t0
            status.append(("corrupt", str(exc)))
            continue
        t1 = time.perf_counter()
        crops[m] = preprocess_image(img, pp)
        t_pre += time.perf_counter() - t1
        t_dec += t1 - t0
        status.append(("ok", ""))
    return DecodedFrame(task.frame, crops, status, t_dec, t_pre)


def frame_status(decoded: DecodedFrame, needs_images: bool) -> FrameStatus:
    """Classify a decoded frame. No image at all on a frame used only as a future frame is NAVSIM's
    navtrain layout (images ship for history + current frames only): expected, not an error."""
    kinds = [k for k, _ in decoded.camera_status]
    if all(k == "ok" for k in kinds):
        return FrameStatus(True)
    if all(k == "missing" for k in kinds) and not needs_images:
        return FrameStatus(False, schema.REASON_NO_IMAGES, "")
    for k, detail in decoded.camera_status:
        if k == "corrupt":
            return FrameStatus(False, schema.REASON_CORRUPT_IMAGE, detail)
    missing = [d for k, d in decoded.camera_status if k == "missing"]
    return FrameStatus(False, schema.REASON_MISSING_IMAGE, f"image not found: {missing[0]}")


# ---------------------------------------------------------------------------------------------------
# Shard processing


@dataclass
class StageTimes:
    decode_s: float = 0.0  # summed over workers
    preprocess_s: float = 0.0  # summed over workers
    teacher_s: float = 0.0
    write_s: float = 0.0
    wait_decode_s: float = 0.0  # main thread waiting for decoded frames
    wait_write_s: float = 0.0  # main thread waiting for the writer
    workers: int = 1

    def as_dict(self) -> dict[str, float]:
        d = asdict(self)
        d["decode_pool_s"] = (self.decode_s + self.preprocess_s) / max(1, self.workers)
        return d


@dataclass
class BuildResult:
    out: str
    created: bool
    shards_total: int
    shards_owned: int
    shards_skipped: int
    shards_written: int
    frames_written: int
    statuses: dict[str, int]
    finalized: bool
    shards_done: int
    wall_s: float
    process_s: float
    stages: dict[str, float]
    teacher: dict[str, Any]
    executor: str = "local"
    failed_shards: dict[int, dict[str, Any]] = field(default_factory=dict)
    """Shards that kept failing (Ray executor): shard -> {attempts, error, ...}; the build is not finalized."""

    @property
    def frames_per_s(self) -> float:
        return self.frames_written / self.process_s if self.process_s > 0 else 0.0

    def summary(self) -> str:
        st = self.stages
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(self.statuses.items())) or "none"
        lines = [
            f"build {self.out}: wrote {self.shards_written} shards ({self.frames_written} frames), skipped "
            f"{self.shards_skipped} already done; store has {self.shards_done}/{self.shards_total} shards done"
            + (", finalized" if self.finalized else ""),
            f"  frames: {reasons}",
            f"  {self.frames_per_s:.2f} frames/s over {self.process_s:.1f} s of shard processing "
            f"(wall {self.wall_s:.1f} s); stage seconds: decode {st.get('decode_s', 0):.1f} + preprocess "
            f"{st.get('preprocess_s', 0):.1f} over {st.get('workers', 1)} workers, teacher {st.get('teacher_s', 0):.1f}, "
            f"write {st.get('write_s', 0):.1f}",
        ]
        if self.failed_shards:
            lines.append(f"  FAILED: {len(self.failed_shards)} shards kept failing and were not written "
                         f"(recorded in {schema.BUILD_REPORT} and {schema.FAILED_DIR}/); the others are done:")
            for k, f in sorted(self.failed_shards.items())[:10]:
                lines.append(f"    shard {k} (frames {f.get('start')}-{f.get('stop', 0) - 1}) after {f.get('attempts')} "
                             f"attempts: {f.get('error')}")
            if len(self.failed_shards) > 10:
                lines.append(f"    ... and {len(self.failed_shards) - 10} more")
            lines.append("  fix the cause and re-run the same command: done shards are skipped, the failed ones redone")
        elif not self.finalized and self.shards_done < self.shards_total:
            lines.append(f"  {self.shards_total - self.shards_done} shards remain (other --shard-index processes); "
                         f"when all are done run: wam-cache finalize {self.out}")
        return "\n".join(lines)


class _ShardWriterThread:
    """Writes finished shards in the background (bounded: at most one shard queued) so the teacher can
    work on the next shard meanwhile, then hands each shard's buffers to ``release``. Errors surface on the
    next ``put`` or on ``close``."""

    def __init__(self, writer: CacheWriter, writer_info: dict[str, Any], times: StageTimes,
                 release: Callable[[Any], None]):
        self.writer, self.info, self.times, self.release = writer, writer_info, times, release
        self.q: queue.Queue = queue.Queue(maxsize=1)
        self.error: BaseException | None = None
        self.written: list[int] = []
        self.thread = threading.Thread(target=self._run, name="shard-writer", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while True:
            item = self.q.get()
            if item is None:
                return
            k, images, features, statuses, buffers = item
            if self.error is not None:
                self.release(buffers)
                continue
            t0 = time.perf_counter()
            try:
                # Features were cast to the storage dtype and tested finite frame by frame already.
                self.writer.write_shard(k, images, features, statuses, self.info, check_finite=False)
                self.written.append(k)
            except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
                self.error = exc
            self.times.write_s += time.perf_counter() - t0
            self.release(buffers)

    def _raise(self) -> None:
        if self.error is not None:
            raise self.error

    def put(self, item) -> None:
        self._raise()
        t0 = time.perf_counter()
        self.q.put(item)
        self.times.wait_write_s += time.perf_counter() - t0

    def close(self) -> None:
        self.q.put(None)
        self.thread.join()
        self._raise()


class _ShardBuffers:
    """Reused (images, features) arrays of one whole shard. A fresh 200 MB array per shard costs page faults
    each time; at most three are ever in use (one filled, one queued, one being written)."""

    def __init__(self, layout, count: int = 3):
        self.layout, self.count, self.made = layout, count, 0
        self.free: queue.Queue = queue.Queue()

    def take(self) -> tuple[np.ndarray, np.ndarray]:
        if self.free.empty() and self.made < self.count:
            L, (H, W) = self.layout, self.layout.image_hw
            self.made += 1
            # Every frame of a shard is written before the shard is handed over (images by the decoder or
            # zeroed, features by the teacher or set to NaN), so the features need no fill.
            return (np.zeros((L.frames_per_shard, L.num_cameras, H, W, 3), np.uint8),
                    np.empty((L.frames_per_shard, L.num_cameras, L.num_patches, L.feature_dim), L.feature_dtype))
        return self.free.get()

    def release(self, buffers: tuple[np.ndarray, np.ndarray]) -> None:
        self.free.put(buffers)


class _Decoder:
    """In-order stream of DecodedFrames with at most ``window`` frames in flight (the bounded queue)."""

    def __init__(self, tasks: list[DecodeTask], sensor: Path, preprocess: PreprocessConfig, workers: int,
                 window: int, context: str):
        self.tasks = deque(tasks)
        self.sensor, self.preprocess = str(sensor), preprocess
        self.pending: deque[Future] = deque()
        self.window = max(1, window)
        self.pool = None
        if workers > 0 and tasks:
            ctx = mp.get_context(context)
            self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init,
                                            initargs=(self.sensor, preprocess))
        self._fill()

    def _fill(self) -> None:
        if self.pool is None:
            return
        while self.tasks and len(self.pending) < self.window:
            self.pending.append(self.pool.submit(decode_frame, self.tasks.popleft()))

    def next(self) -> DecodedFrame:
        if self.pool is None:
            return decode_frame(self.tasks.popleft(), self.sensor, self.preprocess)
        fut = self.pending.popleft()
        self._fill()
        return fut.result()

    def close(self) -> None:
        if self.pool is not None:
            for f in self.pending:
                f.cancel()
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None


def _to_torch_inputs(crops: np.ndarray, intrinsics: np.ndarray, cam2ego: np.ndarray):
    import torch

    c2w = np.stack([relative_cam2world(c) for c in cam2ego]).astype(np.float32)  # (B, M, 4, 4)
    return (torch.from_numpy(np.ascontiguousarray(crops)), torch.from_numpy(np.ascontiguousarray(intrinsics, np.float32)),
            torch.from_numpy(c2w))


def run_teacher(teacher, crops: np.ndarray, intrinsics: np.ndarray, cam2ego: np.ndarray,
                device: str = "cpu", out: np.ndarray | None = None) -> np.ndarray:
    """Teacher on B frames: crops (B, M, H, W, 3) uint8, K' (B, M, 3, 3), cam2ego (B, M, 4, 4) ->
    (B, M, S, D) float32 numpy, or, given ``out`` (B, M, S, D), the features cast into ``out``'s dtype
    (e.g. the cache's float16, rounded to nearest even as numpy's astype does) and ``out`` returned. No grad
    (teachers are built in eval mode); bf16 autocast on CUDA, as the official models compute on GPU
    (teacher_backbone.md §1.6)."""
    import torch

    images, k, c2w = _to_torch_inputs(crops, intrinsics, cam2ego)
    cuda = str(device).startswith("cuda")
    with torch.inference_mode(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=cuda):
        if out is None:
            return teacher(images, k, c2w).float().cpu().numpy()  # (B, M, S, D)
        # Cast straight into the caller's (shard) buffer: no float32 host copy and no numpy astype pass,
        # and torch runs it without the GIL while the shard writer thread works.
        dst = torch.from_numpy(out)
        if getattr(teacher, "supports_out", False):
            teacher(images, k, c2w, out=dst)
        else:
            dst.copy_(teacher(images, k, c2w))
    return out


def _strict_error(f: PlannedFrame, st: FrameStatus) -> BuildInputError:
    # detail names the file: the image path for image problems, the log pickle for log-entry problems.
    return BuildInputError(f"--strict: bad input frame ({st.reason}): {st.detail or f.log_name}", token=f.token)


def process_shards(cfg: BuildConfig, inputs: ShardInputs, writer: CacheWriter, shards: list[int],
                   teacher) -> tuple[int, StageTimes, Counter]:
    """Decode, run the teacher on and write ``shards`` (all their frames must be in ``inputs``); the unit of
    work of every executor. Returns (frames written, stage times, frame statuses by reason)."""
    L = writer.layout
    times = StageTimes(workers=max(1, cfg.workers))
    statuses_count: Counter = Counter()
    tasks = []
    for k in shards:
        a, b = L.shard_range(k)
        for i in range(a, b):
            f = inputs.frames[i]
            if f.record is not None:
                tasks.append(DecodeTask(i, f.token, tuple(f.record.cameras[c].data_path for c in L.cameras)))
    window = cfg.prefetch_frames or max(4 * cfg.batch_size, 4 * cfg.workers)
    info = {"device": cfg.device, "teacher_batch_size": cfg.batch_size, "code_version": inputs.code_version}
    total = sum(L.shard_range(k)[1] - L.shard_range(k)[0] for k in shards)
    decoder = _Decoder(tasks, inputs.sensor_root, cfg.preprocess, cfg.workers, window, cfg.mp_context)
    pool = _ShardBuffers(L)
    wthread = _ShardWriterThread(writer, info, times, release=pool.release)
    frames_done = 0
    try:
        with Progress(total, "build", unit="frames", enabled=cfg.progress) as bar:
            for n_done, k in enumerate(shards):
                a, b = L.shard_range(k)
                n = b - a
                buffers = pool.take()
                images, feats = buffers[0][:n], buffers[1][:n]  # (n, M, H, W, 3), (n, M, S, D)
                sts: list[FrameStatus] = []
                pending: list[int] = []  # shard-local indices of decoded valid frames awaiting the teacher

                def run_batch() -> None:
                    # Batches are consecutive valid frames of one shard, batch_size at a time: the same
                    # batches whichever process builds the shard, or whether it is a resume.
                    g = [a + j for j in pending]
                    t0 = time.perf_counter()
                    k_b = np.stack([inputs.intrinsics[i] for i in g])  # (b, M, 3, 3)
                    c2e_b = np.stack([inputs.cam2ego[i] for i in g])  # (b, M, 4, 4)
                    p0, p1 = pending[0], pending[-1] + 1
                    contiguous = p1 - p0 == len(pending)  # the usual case: no invalid frame in between
                    dst = feats[p0:p1] if contiguous else np.empty((len(pending), *feats.shape[1:]), feats.dtype)
                    # Cast into the storage dtype first: fp16 overflow shows up as inf in the check below.
                    run_teacher(teacher, images[p0:p1] if contiguous else images[pending], k_b, c2e_b, cfg.device,
                                out=dst)  # (b, M, S, D)
                    times.teacher_s += time.perf_counter() - t0
                    if not contiguous:
                        feats[pending] = dst
                    for j, ok in zip(pending, finite_frames(dst)):
                        if not ok:
                            sts[j] = FrameStatus(False, schema.REASON_NONFINITE_FEATURES, "teacher returned NaN/inf")
                            if cfg.strict:
                                raise _strict_error(inputs.frames[a + j], sts[j])
                    bar.update(len(pending))
                    pending.clear()

                for i in range(a, b):
                    f = inputs.frames[i]
                    if f.record is None:
                        st = FrameStatus(False, f.reason if f.reason in schema.ERROR_REASONS else schema.REASON_BAD_FRAME,
                                         f.detail)
                        images[i - a] = 0  # (a reused buffer: clear what an earlier shard left here)
                    else:
                        t0 = time.perf_counter()
                        dec = decoder.next()
                        times.wait_decode_s += time.perf_counter() - t0
                        assert dec.frame == i, (dec.frame, i)
                        times.decode_s += dec.decode_s
                        times.preprocess_s += dec.preprocess_s
                        st = frame_status(dec, f.needs_images)
                        images[i - a] = dec.crops
                    if cfg.strict and st.reason in schema.ERROR_REASONS:
                        raise _strict_error(f, st)
                    sts.append(st)
                    if st.valid:
                        pending.append(i - a)
                        if len(pending) == cfg.batch_size:
                            run_batch()  # while the pool keeps decoding the next frames
                    else:
                        feats[i - a] = np.nan  # invalid frames store NaN features
                        bar.update(1)
                if pending:
                    run_batch()
                statuses_count.update(st.reason for st in sts)
                wthread.put((k, images, feats, sts, buffers))
                frames_done += n
                bar.postfix = f"shard {n_done + 1}/{len(shards)}"
    finally:
        decoder.close()
        wthread.close()  # finish the shards already handed over: nothing computed is lost
    return frames_done, times, statuses_count


# ---------------------------------------------------------------------------------------------------
# The job


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def build_teacher_for(cfg: BuildConfig):
    from .teachers.base import build_teacher

    try:
        return build_teacher(cfg.teacher, weights=cfg.teacher_weights, device=cfg.device, **cfg.teacher_options)
    except TypeError as exc:
        if "unexpected keyword argument" not in str(exc):
            raise
        raise PipelineError(f"teacher {cfg.teacher!r} does not take --teacher-option {str(exc).split('argument ')[-1]}") from None


def num_patches_for(teacher_info: dict[str, Any], crop_size_wh: tuple[int, int]) -> int:
    p = int(teacher_info["patch_size"])
    w, h = crop_size_wh
    if w % p or h % p:
        raise PipelineError(f"crop size {w}x{h} is not a multiple of the teacher's patch size {p}")
    return (w // p) * (h // p)


class BuildInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) stopped a build. A shard is marked done only after it is written whole, so the done
    shards stay in the store and the same command run again skips them. ``shards_done`` / ``shards_total``
    are None when the store did not exist yet. ``str()`` says what was kept and how to go on."""

    def __init__(self, out: str, shards_done: int | None, shards_total: int | None):
        super().__init__(out, shards_done, shards_total)
        self.out, self.shards_done, self.shards_total = out, shards_done, shards_total

    def __str__(self) -> str:
        if self.shards_total is None:
            return f"before the store {self.out} was created; run the same command again to start"
        if self.shards_done == self.shards_total:
            return (f"all {self.shards_total} shards of {self.out} are done, the cache is not finalized; run the "
                    f"same command again (or `wam-cache finalize {self.out}`) to finish it")
        return (f"{self.shards_done}/{self.shards_total} shards of {self.out} are done and kept; run the same "
                "command again to resume")


def _interrupted(cfg: BuildConfig) -> BuildInterrupted:
    out = as_location(cfg.out, cfg.storage_options)
    try:
        writer = CacheWriter(out)
    except (ValueError, OSError):  # no store yet: interrupted while planning (or before create_store ended)
        return BuildInterrupted(out.display(), None, None)
    return BuildInterrupted(out.display(), len(writer.done_shards()), writer.num_shards)


def run_build(cfg: BuildConfig, *, log: Callable[[str], None] = _stderr) -> BuildResult:
    """Plan, create, fill this process's shards and finalize when all are done (module docstring).
    Ctrl-C raises BuildInterrupted, which says how many shards are done and kept."""
    try:
        return _run_build(cfg, log)
    except BuildInterrupted:
        raise
    except KeyboardInterrupt:
        raise _interrupted(cfg) from None


def _run_build(cfg: BuildConfig, log: Callable[[str], None]) -> BuildResult:
    t_start = time.perf_counter()
    out = as_location(cfg.out, cfg.storage_options)
    check_output_writable(out)  # before anything slow
    inputs = resolve_inputs(cfg)  # unknown split / missing logs / missing data root fail here
    executor = None
    teacher = None
    try:
        if cfg.executor == "ray":
            from .ray_executor import RayShardExecutor

            executor = RayShardExecutor(cfg, log=log)  # connects; refuses resources the cluster cannot give
            info = executor.teacher_info()  # the teacher is built where it runs (a task with its GPU)
        else:
            teacher = build_teacher_for(cfg)
            info = teacher.info.to_dict()
        log(f"teacher {info['name']} ({info['source']}), license: {info['license_name']} — {info['license_notice']}")
        plan = plan_build(cfg, info, num_patches=num_patches_for(info, cfg.preprocess.crop_size), inputs=inputs)
        bad = [f for f in plan.frames if f.record is None]
        if cfg.strict and bad:
            raise _strict_error(bad[0], FrameStatus(False, bad[0].reason, bad[0].detail))
        L = plan.cache_plan.layout
        refs = int((plan.cache_plan.samples.frame_indices >= 0).sum())
        log(f"plan: {L.num_samples} samples, {L.num_frames} unique frames for {refs} frame references, "
            f"{L.num_shards} shards of {L.frames_per_shard} frames")
        created = create_store(out, plan.cache_plan)
        writer = CacheWriter(out)
        owned = shards_for_process(L.num_shards, cfg.num_shards, cfg.shard_index)
        done_before = set(writer.done_shards())
        todo = [k for k in owned if k not in done_before]
        log(f"store {out.display()} {'created' if created else 'exists'}: {len(owned)} shards owned by this process "
            f"({cfg.shard_index}/{cfg.num_shards}), {len(owned) - len(todo)} already done, {len(todo)} to write"
            + (f" with Ray ({executor.describe()})" if executor is not None else ""))
        t_proc = time.perf_counter()
        failed: dict[int, dict[str, Any]] = {}
        if not todo:
            frames_done, times, counts = 0, StageTimes(), Counter()
        elif executor is not None:
            frames_done, times, counts, failed = executor.run(plan, writer, todo)
        else:
            frames_done, times, counts = process_shards(cfg, plan.shard_inputs(todo), writer, todo, teacher)
        process_s = time.perf_counter() - t_proc
    finally:
        if executor is not None:
            executor.close()
    done = writer.done_shards()
    finalized = False
    if cfg.finalize and len(done) == L.num_shards:
        if todo or not is_finalized(out):  # a re-run over a finished cache leaves its manifest alone
            finalize(out)
        finalized = True
    elif failed:
        write_progress_report(out)  # the failed shards, in the store, for `inspect` and the next run
    result = BuildResult(
        out=out.display(), created=created, shards_total=L.num_shards, shards_owned=len(owned),
        shards_skipped=len(owned) - len(todo), shards_written=len(todo) - len(failed), frames_written=frames_done,
        statuses=dict(counts), finalized=finalized, shards_done=len(done), wall_s=time.perf_counter() - t_start,
        process_s=process_s, stages=times.as_dict(), teacher=info, executor=cfg.executor, failed_shards=failed,
    )
    log(result.summary())
    return result
