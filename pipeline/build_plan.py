"""Planning of a cache build: read every log of the split once, build each sample (frames at
``frame_offsets`` and the 8-pose target, pipeline.splits.build_sample) and dedupe frames: each unique
(log, frame) is stored once, in (log, timestamp) order, and samples reference frames by index. No image
is opened. Also which store shards a build process owns.

A bad field of a log entry invalidates only what depends on it: a bad token, timestamp or pose makes the
whole entry unusable (NaN pose, so trajectories through it are masked); bad cameras (missing, bad
calibration, a path outside the sensor root) leave the frame without images (marked invalid here) but keep
its pose and ego status; bad dynamics or command leave it without ego status (NaN) but keep its pose and
images. Samples whose window has a timestamp step off the log's 0.5 s are left out, with their reason, in
the plan's ``excluded_samples``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cache import sample as contract
from cache import schema
from cache.index import SampleTable
from cache.plan import CachePlan, FrameStatus
from cache.preprocess import PreprocessConfig, adjust_intrinsics, preprocess_record
from navsim_io.errors import FrameError, ImagePathError, LogReadError, MissingCameraError
from navsim_io.logs import FrameRecord, load_log, logs_dir, parse_frame_parts, resolve_data_root, sensor_root
from wamcore.faults import fault_point
from wamcore.progress import Progress
from wamcore.rigid import cam2ego_matrix
from wamcore.version import code_version_string

from .build_config import BuildConfig
from .errors import BuildInputError, PipelineError, SampleError
from .log_pool import LogPool
from .splits import (SampleConfig, Scene, SampleSpec, build_sample, filter_scenes, resolve_split,
                     resolve_split_file, sample_timestamp_problem)
from .teachers import NO_TEACHER


@dataclass
class PlannedFrame:
    token: str
    log_name: str
    log_index: int
    timestamp: int
    record: FrameRecord | None  # None when the frame has no images to decode (unusable entry or cameras)
    reason: str  # schema.REASON_OK or the plan-time problem
    detail: str  # the problems of the entry; for an ok frame those that cost it its ego status or route
    needs_images: bool  # referenced at an offset <= 0 by some sample (NAVSIM ships images for those)
    entry: FrameRecord | None = None  # what the log entry gives (pose, ego status), NaN where unusable


def strict_error(f: PlannedFrame, st: FrameStatus) -> BuildInputError:
    """``--strict``'s error for a bad input frame; the detail names the file: the image path for image
    problems, the log pickle for log-entry problems."""
    return BuildInputError(f"--strict: bad input frame ({st.reason}): {st.detail or f.log_name}", token=f.token)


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
    raw_token = raw.get("token")
    token = raw_token if isinstance(raw_token, str) else f"{log_name}#{index}"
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


def _classify_frame_error(raw: dict) -> str:
    """Why an entry's core (token, timestamp, pose) is unusable, as a frame-table reason."""
    for key in ("ego2global_translation", "ego2global_rotation"):
        try:
            if not np.all(np.isfinite(np.asarray(raw.get(key), dtype=np.float64))):
                return schema.REASON_NONFINITE_POSE
        except (TypeError, ValueError):
            pass
    return schema.REASON_BAD_FRAME


def _camera_reason(problem: FrameError) -> str:
    if isinstance(problem, ImagePathError):
        return schema.REASON_IMAGE_OUTSIDE_SENSOR_ROOT
    if isinstance(problem, MissingCameraError):
        return schema.REASON_MISSING_CAMERA
    return schema.REASON_BAD_FRAME


@dataclass(frozen=True)
class _LogEntry:
    record: FrameRecord  # NaN where the entry is unusable
    images: bool  # the entry's cameras are usable (its images can be decoded)
    reason: str  # schema.REASON_OK, or why the frame has no images
    detail: str  # every problem of the entry


def _parse_log(log_path: Path, cameras: Sequence[str]) -> list[_LogEntry]:
    """Every entry of a log, with what of it is usable."""
    log_name = log_path.name.removesuffix(".pkl")
    entries = []
    for i, raw in enumerate(load_log(log_path)):
        try:
            parsed = parse_frame_parts(raw, log_path=log_path, cameras=cameras, index=i)
        except FrameError as exc:  # token, timestamp or pose: nothing of the entry is usable
            entries.append(_LogEntry(_nan_record(raw, log_name, i), False, _classify_frame_error(raw), str(exc)))
            continue
        cam = parsed.camera_problem
        entries.append(_LogEntry(parsed.record, cam is None, _camera_reason(cam) if cam else schema.REASON_OK,
                                 "; ".join(str(p) for p in parsed.problems)))
    return entries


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
    scenes, sample_plan = scan_and_plan(cfg, data_root, data_split, scene_filter)
    sensors = sensor_root(data_root, data_split)
    frames, samples = sample_plan.frames, sample_plan.samples
    if not samples:
        raise PipelineError(f"none of the split's {len(scenes)} scenes gives a sample: all are excluded "
                            f"({excluded_summary(sample_plan.excluded)}), e.g. {sample_plan.excluded[0]['detail']}")
    # Dedupe + order: each unique frame once, sorted by (log, timestamp); log index breaks ties.
    ordered = sorted(frames.values(), key=lambda f: (f.log_name, f.timestamp, f.log_index))
    index_of = {(f.log_name, f.log_index): i for i, f in enumerate(ordered)}
    scfg = cfg.sample
    layout = schema.CacheLayout(
        num_frames=len(ordered), num_samples=len(samples), cameras=tuple(scfg.cameras),
        crop_hw=cfg.preprocess.crop_hw, num_patches=num_patches, feature_dim=int(teacher_info["feature_dim"]),
        frame_offsets=tuple(scfg.frame_offsets), frames_per_shard=cfg.frames_per_shard,
        feature_dtype=cfg.feature_dtype, image_codec=cfg.image_codec, features=cfg.has_teacher,
        feature_quant=cfg.feature_quant if cfg.feature_dtype == "int8" else schema.FEATURE_QUANT_NONE,
    )
    intrinsics, cam2ego, ego_status, pose = _frame_arrays(ordered, scfg.cameras, cfg.preprocess)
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
        samples=_sample_table(samples, index_of, layout),
        teacher=teacher_info,
        preprocess=preprocess_record(cfg.preprocess),
        build_config={**cfg.plan_config(), "data_split": data_split},
        source={"data_root": str(data_root), "data_split": data_split, "split": cfg.split,
                "split_file": str(cfg.split_file) if cfg.split_file else None, "sensor_root": str(sensors)},
        code_version=code_version_string(),
        excluded_samples=sample_plan.excluded,
    )
    return BuildPlan(data_root, data_split, sensors, scenes, ordered, cache_plan)


_FrameKey = tuple[str, int]  # (log name, index in the log)
_PlannedSample = tuple[SampleSpec, list[_FrameKey | None]]


@dataclass
class SamplePlan:
    """The samples of a split's scenes and the frames they reference (see :func:`plan_samples`)."""

    frames: dict[_FrameKey, PlannedFrame]
    samples: list[_PlannedSample]
    excluded: list[dict[str, str]]  # scenes left without a sample: {token, log, reason, detail}


def plan_samples(cfg: BuildConfig, scenes: list[Scene], pool: LogPool | None = None) -> SamplePlan:
    """Every scene's sample and the frames it references (key per offset, None past the log's start), logs
    in name order and scenes in log order; each referenced frame planned once. Scenes whose sample window
    has a timestamp step off the log's are excluded (``SamplePlan.excluded``), their frames not planned.
    The logs are planned in ``pool``'s processes (pipeline.log_pool; default: this process) and merged in name
    order: the plan is the same for any number."""
    by_log: dict[Path, list[Scene]] = {}
    for sc in scenes:
        by_log.setdefault(sc.log_path, []).append(sc)
    jobs = [_LogPlanJob(p, by_log[p], cfg.sample) for p in sorted(by_log, key=lambda p: p.name)]
    plan = SamplePlan({}, [], [])
    with Progress(len(jobs), "plan", unit="logs", enabled=cfg.progress) as bar:
        for part in (pool or LogPool()).map(_plan_log, jobs):
            plan.frames.update(part.frames)  # keys are (log, index): no two logs share one
            plan.samples.extend(part.samples)
            plan.excluded.extend(part.excluded)
            bar.update(1)
    return plan


@dataclass(frozen=True)
class _LogPlanJob:
    log_path: Path
    scenes: list[Scene]
    sample: SampleConfig


def _plan_log(job: _LogPlanJob) -> SamplePlan:
    """The samples of one log's scenes, with the frames they reference."""
    scfg, log_path = job.sample, job.log_path
    fault_point(f"plan_log:{log_path}")
    entries = _parse_log(log_path, scfg.cameras)
    records = [e.record for e in entries]
    log_name = log_path.name.removesuffix(".pkl")
    plan = SamplePlan({}, [], [])
    for sc in sorted(job.scenes, key=lambda s: s.current_index):
        try:
            spec = build_sample(records, sc.current_index, scfg)
        except SampleError as exc:
            raise SampleError(f"{exc.detail} (use a split with num_future_frames >= "
                              f"{scfg.future_frames_needed})", path=log_path, token=sc.token) from None
        problem = sample_timestamp_problem(records, spec, scfg)
        if problem is not None:
            plan.excluded.append({"token": spec.token, "log": log_name, "reason": schema.SAMPLE_REASON_TIMESTAMP_STEP,
                                  "detail": f"{log_path}: {problem}"})
            continue
        keys: list[_FrameKey | None] = []
        for off, li in zip(scfg.frame_offsets, spec.frame_log_indices):
            if li < 0:
                keys.append(None)
                continue
            key = (log_name, li)
            if key not in plan.frames:
                e = entries[li]
                plan.frames[key] = PlannedFrame(e.record.token, log_name, li, e.record.timestamp,
                                                e.record if e.images else None, e.reason, e.detail, False, e.record)
            if off <= 0:
                plan.frames[key].needs_images = True
            keys.append(key)
        plan.samples.append((spec, keys))
    return plan


def _frame_arrays(ordered: list[PlannedFrame], cameras: Sequence[str], preprocess: PreprocessConfig):
    """Per stored frame: K' of the crops (F, M, 3, 3), cam2ego (F, M, 4, 4), ego status (F, NUM_EGO_STATUS)
    and global pose (F, 3); NaN where the log entry does not give them (cameras, dynamics, pose)."""
    F, M = len(ordered), len(cameras)
    intrinsics = np.full((F, M, 3, 3), np.nan, np.float32)
    cam2ego = np.full((F, M, 4, 4), np.nan, np.float32)
    ego_status = np.full((F, contract.NUM_EGO_STATUS), np.nan, np.float32)
    pose = np.full((F, 3), np.nan, np.float64)
    for i, f in enumerate(ordered):
        if f.entry is not None:
            ego_status[i] = f.entry.ego_status
            pose[i] = f.entry.pose
        if f.record is None:
            continue
        cams = [f.record.cameras[c] for c in cameras]
        intrinsics[i] = adjust_intrinsics(np.stack([c.intrinsic for c in cams]), preprocess)
        cam2ego[i] = cam2ego_matrix(np.stack([c.sensor2lidar_rotation for c in cams]),
                                    np.stack([c.sensor2lidar_translation for c in cams]))
    return intrinsics, cam2ego, ego_status, pose


def _sample_table(samples: list[_PlannedSample], index_of: dict[_FrameKey, int],
                  layout: schema.CacheLayout) -> SampleTable:
    """The samples with their frame references turned into stored-frame indices (-1: none)."""
    N, T = len(samples), len(layout.frame_offsets)
    fi = np.full((N, T), -1, np.int32)
    for s, (_spec, keys) in enumerate(samples):
        for t, key in enumerate(keys):
            if key is not None:
                fi[s, t] = index_of[key]
    return SampleTable(
        token=[spec.token for spec, _ in samples],
        log=[spec.log_name for spec, _ in samples],
        current_frame=fi[:, layout.current_offset_index].astype(np.int64),
        frame_indices=fi,
        command=np.array([spec.command for spec, _ in samples], np.int8),
        trajectory=np.stack([spec.trajectory for spec, _ in samples]).astype(np.float32) if N else
        np.zeros((0, contract.NUM_TRAJECTORY_POSES, 3), np.float32),
    )


def resolve_inputs(cfg: BuildConfig):
    """(data_root, data_split, scene_filter) without reading any log: a missing data root, an unknown split
    and logs named by the split but absent fail here, at once."""
    data_root = resolve_data_root(cfg.data_root)
    if cfg.split is not None:
        data_split, scene_filter = resolve_split(cfg.split, cfg.devkit_root)
        if cfg.data_split is not None and cfg.data_split != data_split:
            raise PipelineError(f"split {cfg.split!r} reads data split {data_split!r}, "
                                f"not --data-split {cfg.data_split!r}")
    else:
        assert cfg.split_file is not None  # BuildConfig requires exactly one of split / split_file
        data_split, scene_filter = resolve_split_file(cfg.split_file, data_root, cfg.data_split)
    logs = logs_dir(data_root, data_split)
    sensor_root(data_root, data_split)
    check_logs_exist(logs, scene_filter.log_names)
    return data_root, data_split, scene_filter


def scan_and_plan(cfg: BuildConfig, data_root: Path, data_split: str, scene_filter
                  ) -> tuple[list[Scene], SamplePlan]:
    """The split's scenes and their sample plan, the logs read by one pool of ``cfg.workers`` processes (the
    scan's processes plan the logs too)."""
    with LogPool(cfg.workers, cfg.mp_context) as pool:
        scenes = scan_scenes(cfg, data_root, data_split, scene_filter, pool)
        return scenes, plan_samples(cfg, scenes, pool)


def scan_scenes(cfg: BuildConfig, data_root: Path, data_split: str, scene_filter, pool: LogPool | None = None
                ) -> list[Scene]:
    logs = logs_dir(data_root, data_split)
    scenes = filter_scenes(logs, scene_filter, data_split=data_split, progress=cfg.progress, pool=pool)
    if not scenes:
        raise PipelineError("the split selects no scenes", path=logs)
    return scenes


def excluded_summary(excluded: list[dict[str, str]]) -> str:
    """"<reason> <count>, ..." of excluded samples."""
    counts: dict[str, int] = {}
    for e in excluded:
        counts[e["reason"]] = counts.get(e["reason"], 0) + 1
    return ", ".join(f"{r} {n}" for r, n in sorted(counts.items()))


def num_patches_for(teacher_info: dict[str, Any], crop_hw: tuple[int, int]) -> int:
    """Patch tokens per crop of (height, width) ``crop_hw`` for the teacher's patch size (0 without a teacher:
    no features, no patches)."""
    if teacher_info["name"] == NO_TEACHER:
        return 0
    p = int(teacher_info["patch_size"])
    h, w = crop_hw
    if w % p or h % p:
        raise PipelineError(f"crop size {w}x{h} is not a multiple of the teacher's patch size {p}")
    return (w // p) * (h // p)


def shards_for_process(num_shards: int, num_processes: int, process_index: int) -> list[int]:
    """Shards owned by process ``process_index`` of ``num_processes``: round-robin, ``k % N == K`` (keeps the
    processes' loads even when some logs are longer or slower to decode than others)."""
    if num_processes < 1:
        raise ValueError(f"num_shards (processes) must be >= 1, got {num_processes}")
    if not 0 <= process_index < num_processes:
        raise ValueError(f"shard_index must be in [0, {num_processes}), got {process_index}")
    return [k for k in range(num_shards) if k % num_processes == process_index]
