"""``wam-cache build``: NAVSIM logs -> a deduplicated, sharded Zarr feature cache.

The job, in order:

1. **Fail fast.** The output must be writable, the split must resolve, every log it names must exist and
   the teacher must build, before any log is read in bulk. ``--teacher none`` builds no teacher: the cache
   gets no ``features`` array and its frames are valid when every camera decoded.
2. **Plan** (pipeline.build_plan). Read every log of the split once, build each sample (frames at
   ``frame_offsets`` and the 8-pose target, pipeline.splits.build_sample), and dedupe frames: each unique
   (log, frame) is stored once, in (log, timestamp) order, and samples reference frames by index. Frames
   whose log entry is unusable (missing camera, non-finite pose, bad calibration) are marked invalid here.
3. **Create** the store from the plan (cache.create.create_store: any process may do it, one wins).
4. **Process shards** (pipeline.frame_pipeline) owned by this process (``k % num_shards == shard_index``),
   skipping done ones:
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

import json
import logging
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Any

from cache import schema
from cache.create import check_output_writable, create_store
from cache.finalize import finalize, is_finalized, remove_stale_temporaries, write_progress_report
from cache.location import CacheLocation, as_location
from cache.plan import FrameStatus
from cache.shard_writer import CacheWriter
from wamcore.device import resolve_device

from .build_config import BuildConfig
from .errors import BuildInputError
from .interrupt import BuildInterrupted, interrupted
from .build_plan import (BuildPlan, excluded_summary, num_patches_for, plan_build, resolve_inputs, shards_for_process,
                         strict_error)
from .frame_pipeline import StageTimes, build_teacher_for, process_shards
from .ray_executor import RayShardExecutor
from .teachers import NO_TEACHER
from .teachers.base import TeacherInfo, parse_teacher_options

logger = logging.getLogger(__name__)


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
    warnings: list[str] = field(default_factory=list)
    """The finalized build report's warnings (e.g. future frames without images), printed last."""
    recorded_problems: dict[str, int] = field(default_factory=dict)
    """Frames written by this run with a recorded problem, by reason; an ``ok`` frame by what its log entry
    lost (its ego status or route). Each is in the frame table with its detail, and in build_report.json."""

    @property
    def frames_per_s(self) -> float:
        return self.frames_written / self.process_s if self.process_s > 0 else 0.0

    def _throughput_line(self) -> str:
        if self.shards_written == 0 and not self.failed_shards:
            # A re-run over done shards processed nothing: a rate over no work would read "0.00 frames/s".
            return (f"  nothing to do this run: {self.shards_skipped}/{self.shards_owned} owned shards already "
                    f"done (wall {self.wall_s:.1f} s)")
        st = self.stages
        rate = f"{self.frames_per_s:.2f} frames/s" if self.frames_written else "no frames written"
        return (f"  {rate} over {self.process_s:.1f} s of shard processing "
                f"(wall {self.wall_s:.1f} s); stage seconds: decode {st.get('decode_s', 0):.1f} + preprocess "
                f"{st.get('preprocess_s', 0):.1f} over {st.get('workers', 1)} workers, teacher "
                f"{st.get('teacher_s', 0):.1f}, write {st.get('write_s', 0):.1f}")

    def summary(self) -> str:
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(self.statuses.items())) or "none"
        lines = [
            f"build {self.out}: wrote {self.shards_written} shards ({self.frames_written} frames), skipped "
            f"{self.shards_skipped} already done; store has {self.shards_done}/{self.shards_total} shards done"
            + (", finalized" if self.finalized else ""),
            f"  frames: {reasons}",
        ]
        if self.recorded_problems:
            n = sum(self.recorded_problems.values())
            lines.append(f"  recorded problems: {n} frame{'s' if n != 1 else ''} ("
                         + ", ".join(f"{k} {v}" for k, v in sorted(self.recorded_problems.items()))
                         + f"), each listed with its detail in the frame table and {schema.BUILD_REPORT}")
        lines.append(self._throughput_line())
        if self.failed_shards:
            lines.append(f"  FAILED: {len(self.failed_shards)} shards kept failing and were not written "
                         f"(recorded in {schema.BUILD_REPORT} and {schema.FAILED_DIR}/); the others are done:")
            for k, f in sorted(self.failed_shards.items())[:10]:
                lines.append(f"    shard {k} (frames {f.get('start')}-{f.get('stop', 0) - 1}) "
                             f"after {f.get('attempts')} "
                             f"attempts: {f.get('error')}")
            if len(self.failed_shards) > 10:
                lines.append(f"    ... and {len(self.failed_shards) - 10} more")
            lines.append("  fix the cause and re-run the same command: done shards are skipped, the failed ones redone")
        elif not self.finalized and self.shards_done < self.shards_total:
            lines.append(f"  {self.shards_total - self.shards_done} shards remain (other --shard-index processes); "
                         f"when all are done run: wam-cache finalize {self.out}")
        lines += [f"  WARNING: {w}" for w in self.warnings]
        return "\n".join(lines)


def _interrupted(cfg: BuildConfig) -> BuildInterrupted:
    return interrupted(as_location(cfg.out, cfg.storage_options))


def run_build(cfg: BuildConfig) -> BuildResult:
    """Plan, create, fill this process's shards and finalize when every shard is done (module doc).
    Ctrl-C raises BuildInterrupted, which says how many shards are done and kept."""
    try:
        return _run_build(cfg)
    except BuildInterrupted:
        raise
    except KeyboardInterrupt:
        raise _interrupted(cfg) from None


def _run_build(cfg: BuildConfig) -> BuildResult:
    t_start = time.perf_counter()
    if cfg.has_teacher:
        # Every --teacher-option of the teacher's own type (and range), so a bad one fails before anything is
        # read and the plan records typed values.
        cfg = replace(cfg, teacher_options=parse_teacher_options(cfg.teacher, cfg.teacher_options))
    else:
        cfg = replace(cfg, device="cpu")  # nothing runs on a device: no Ray task asks for a GPU either
    if cfg.executor == "local":  # first: a device this machine cannot give fails before anything is read
        cfg = replace(cfg, device=str(resolve_device(cfg.device)))
    out = as_location(cfg.out, cfg.storage_options)
    check_output_writable(out)  # before anything slow
    inputs = resolve_inputs(cfg)  # unknown split / missing logs / missing data root fail here
    executor = None
    try:
        if cfg.executor == "ray":
            executor = RayShardExecutor(cfg)  # connects; refuses resources the cluster cannot give
        teacher, info = _teacher_and_info(cfg, executor)
        plan = _plan(cfg, info, inputs)
        L = plan.cache_plan.layout
        created = create_store(out, plan.cache_plan)
        if not created:  # a resume: what killed processes left (their temp files) goes first
            remove_stale_temporaries(out)
        writer = CacheWriter(out)
        owned = shards_for_process(L.num_shards, cfg.num_shards, cfg.shard_index)
        done_before = set(writer.done_shards())
        todo = [k for k in owned if k not in done_before]
        logger.info(
            f"store {out.display()} {'created' if created else 'exists'}: {len(owned)} shards owned by this process "
            f"({cfg.shard_index}/{cfg.num_shards}), {len(owned) - len(todo)} already done, {len(todo)} to write"
            + (f" with Ray ({executor.describe()})" if executor is not None else ""))
        t_proc = time.perf_counter()
        frames_done, times, counts, failed = _fill(cfg, plan, writer, todo, executor, teacher)
        process_s = time.perf_counter() - t_proc
    finally:
        if executor is not None:
            executor.close()
    done, finalized = _finish(cfg, out, writer, todo, failed)
    written = [k for k in todo if k not in failed]
    result = BuildResult(
        out=out.display(), created=created, shards_total=L.num_shards, shards_owned=len(owned),
        shards_skipped=len(owned) - len(todo), shards_written=len(todo) - len(failed), frames_written=frames_done,
        statuses=dict(counts), finalized=finalized, shards_done=len(done), wall_s=time.perf_counter() - t_start,
        recorded_problems=_recorded_problems(plan, done, written),
        process_s=process_s, stages=times.as_dict(), teacher=info, executor=cfg.executor, failed_shards=failed,
        warnings=_report_warnings(out) if finalized else [],
    )
    logger.info(result.summary())
    return result


def _teacher_and_info(cfg: BuildConfig, executor: RayShardExecutor | None) -> tuple[Any, dict[str, Any]]:
    """(the teacher of a local build, else None; its provenance record), logged. ``--teacher none`` loads
    nothing: its record says so."""
    if not cfg.has_teacher:
        logger.info(
            f"teacher: {NO_TEACHER} (no teacher is loaded or run): the cache gets crops, calibration, ego status, "
            "targets and the index but no features; it serves evaluation and prediction, not training with "
            "geometry distillation")
        return None, _no_teacher_info()
    if executor is not None:
        teacher, info = None, executor.teacher_info()  # the teacher is built where it runs (a task with its GPU)
    else:
        teacher = build_teacher_for(cfg)
        info = teacher.info.to_dict()
    logger.info(f"teacher {info['name']} ({info['source']}), "
                f"license: {info['license_name']} — {info['license_notice']}")
    return teacher, info


def _no_teacher_info() -> dict[str, Any]:
    """The ``teacher`` record of a cache built without a teacher (the keys every cache's record has)."""
    return TeacherInfo(
        name=NO_TEACHER, source="none (built with --teacher none: no features)", feature_dim=0, patch_size=0,
        patch_start_idx=0, layer="none", license_name="none", license_notice="no teacher model is used",
    ).to_dict()


def _report_warnings(out: CacheLocation) -> list[str]:
    """The warnings of the finalized store's build report (absent from reports of older builds)."""
    report = json.loads(out.read_bytes(schema.BUILD_REPORT))
    return [str(w) for w in report.get("warnings", [])]


def _plan(cfg: BuildConfig, info: dict[str, Any], inputs: tuple) -> BuildPlan:
    """The build plan, logged; ``--strict`` refuses a plan with unusable log entries."""
    plan = plan_build(cfg, info, num_patches=num_patches_for(info, cfg.preprocess.crop_hw), inputs=inputs)
    bad = [f for f in plan.frames if f.record is None or f.detail]  # an unusable entry or field
    if cfg.strict and bad:
        raise strict_error(bad[0], FrameStatus(bad[0].reason == schema.REASON_OK, bad[0].reason, bad[0].detail))
    if cfg.strict and plan.cache_plan.excluded_samples:
        e = plan.cache_plan.excluded_samples[0]
        raise BuildInputError(f"--strict: scene excluded ({e['reason']}): {e['detail']}", token=e["token"])
    L = plan.cache_plan.layout
    refs = int((plan.cache_plan.samples.frame_indices >= 0).sum())
    excluded = plan.cache_plan.excluded_samples
    logger.info(f"plan: {L.num_samples} samples, {L.num_frames} unique frames for {refs} frame references, "
        f"{L.num_shards} shards of {L.frames_per_shard} frames"
        + (f"; {len(excluded)} scenes excluded ({excluded_summary(excluded)}, listed in {schema.BUILD_REPORT}), "
           f"e.g. {excluded[0]['token']}: {excluded[0]['detail']}" if excluded else ""))
    return plan


def _fill(cfg: BuildConfig, plan: BuildPlan, writer: CacheWriter, todo: list[int],
          executor: RayShardExecutor | None, teacher) -> tuple[int, StageTimes, Counter, dict[int, dict[str, Any]]]:
    """Shards ``todo`` processed here or by the Ray executor: (frames written, stage times, statuses, failed
    shards)."""
    if not todo:
        return 0, StageTimes(), Counter(), {}
    if executor is not None:
        return executor.run(plan, writer, todo)
    frames_done, times, counts = process_shards(cfg, plan.shard_inputs(todo), writer, todo, teacher)
    return frames_done, times, counts, {}


def _recorded_problems(plan: BuildPlan, markers: dict[int, dict[str, Any]], shards: list[int]) -> dict[str, int]:
    """The frames of ``shards`` whose done marker records a problem (a detail), by reason; an ``ok`` frame
    (its images are fine) by what its log entry lost: its ego status (NaN dynamics or command) or its route."""
    counts: Counter = Counter()
    for k in shards:
        m = markers.get(k)
        if m is None:
            continue
        for i, (reason, detail) in enumerate(zip(m["reason"], m.get("detail", ()))):
            if not detail:
                continue
            entry = plan.frames[m["start"] + i].entry if reason == schema.REASON_OK else None
            if entry is not None:
                lost = [what for what, gone in (("ego status", not entry.ego_known), ("route", not entry.has_route))
                        if gone]
                reason = f"ok without {' and '.join(lost) or 'a usable field'}"
            counts[reason] += 1
    return dict(counts)


def _finish(cfg: BuildConfig, out: CacheLocation, writer: CacheWriter, todo: list[int],
            failed: dict[int, dict[str, Any]]) -> tuple[dict[int, dict[str, Any]], bool]:
    """Finalize when every shard of the store is done; else record failed shards. Returns (the done shards'
    markers, finalized)."""
    done = writer.markers()
    if cfg.finalize and len(done) == writer.layout.num_shards:
        if todo or not is_finalized(out):  # a re-run over a finished cache leaves its manifest alone
            finalize(out)
        return done, True
    if failed:
        write_progress_report(out)  # the failed shards, in the store, for `inspect` and the next run
    return done, False
