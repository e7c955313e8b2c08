"""Shard processing, the unit of work of every build executor (the local one and the Ray tasks): a shard's
frames decoded in a worker pool (pipeline.decode) flow through a bounded window into teacher inference,
batched over consecutive valid frames within the shard (so the batches, and hence the features, are the same
however the work is split or resumed), and a writer thread writes each shard whole while the teacher works
on the next one. Without a teacher (``--teacher none``) the frames are only decoded and written: a frame is
valid when every camera decoded, and the shards get no features."""

from __future__ import annotations

import queue
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass
from typing import Any, Callable

import numpy as np
import torch

from cache import schema
from cache.plan import FrameStatus
from cache.shard_writer import CacheWriter
from cache.shard_format import finite_frames
from wamcore.device import resolve_device
from wamcore.progress import Progress
from wamcore.rigid import relative_cam2world

from .build_config import BuildConfig
from .build_plan import PlannedFrame, ShardInputs, strict_error
from .decode import DecodeTask, Decoder, frame_status
from .errors import DecodeWorkerError
from .teachers.base import build_teacher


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
            except BaseException as exc:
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
            L, (H, W) = self.layout, self.layout.crop_hw
            self.made += 1
            # Every frame of a shard is written before the shard is handed over (images by the decoder or
            # zeroed, features by the teacher or set to NaN), so the features need no fill.
            # An int8 store's features are quantised by the shard writer from the teacher's float16 output.
            dtype = np.float16 if L.feature_dtype == "int8" else L.feature_dtype
            return (np.zeros((L.frames_per_shard, L.num_cameras, H, W, 3), np.uint8),
                    np.empty((L.frames_per_shard, L.num_cameras, L.num_patches, L.feature_dim), dtype))
        return self.free.get()

    def release(self, buffers: tuple[np.ndarray, np.ndarray]) -> None:
        self.free.put(buffers)



def _to_torch_inputs(crops: np.ndarray, intrinsics: np.ndarray, cam2ego: np.ndarray):
    c2w = np.stack([relative_cam2world(c) for c in cam2ego]).astype(np.float32)  # (B, M, 4, 4)
    return (torch.from_numpy(np.ascontiguousarray(crops)),
            torch.from_numpy(np.ascontiguousarray(intrinsics, np.float32)),
            torch.from_numpy(c2w))


def run_teacher(teacher, crops: np.ndarray, intrinsics: np.ndarray, cam2ego: np.ndarray,
                device: str = "cpu", out: np.ndarray | None = None) -> np.ndarray:
    """Teacher on B frames: crops (B, M, H, W, 3) uint8, K' (B, M, 3, 3), cam2ego (B, M, 4, 4) ->
    (B, M, S, D) float32 numpy, or, given ``out`` (B, M, S, D), the features cast into ``out``'s dtype
    (e.g. the cache's float16, rounded to nearest even as numpy's astype does) and ``out`` returned. No grad
    (teachers are built in eval mode); bf16 autocast on CUDA, as the official inference scripts run these
    models on GPU."""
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


class _ShardFiller:
    """Fills one shard's image and feature buffers: decoded crops in, teacher features out, one status per
    frame. Teacher batches are consecutive valid frames of one shard, ``batch_size`` at a time: the same
    batches whichever process builds the shard, or whether it is a resume."""

    def __init__(self, cfg: BuildConfig, inputs: ShardInputs, teacher, decoder: Decoder, times: StageTimes, bar):
        self.cfg, self.inputs, self.teacher, self.decoder, self.times, self.bar = (
            cfg, inputs, teacher, decoder, times, bar)

    def fill(self, a: int, b: int, images: np.ndarray, feats: np.ndarray) -> list[FrameStatus]:
        """Frames [a, b) into images (n, M, H, W, 3) and feats (n, M, S, D); returns their statuses."""
        sts: list[FrameStatus] = []
        pending: list[int] = []  # shard-local indices of decoded valid frames awaiting the teacher
        for i in range(a, b):
            f = self.inputs.frames[i]
            st = self._frame_images(i, f, images[i - a])
            if self.cfg.strict and st.reason in schema.ERROR_REASONS:
                raise strict_error(f, st)
            sts.append(st)
            if st.valid and self.teacher is not None:
                pending.append(i - a)
                if len(pending) == self.cfg.batch_size:
                    self._run_batch(a, pending, images, feats, sts)  # while the pool keeps decoding the next frames
            elif st.valid:
                self.bar.update(1)  # no teacher: the decoded frame is done
            else:
                feats[i - a] = np.nan  # invalid frames store NaN features
                self.bar.update(1)
        if pending:
            self._run_batch(a, pending, images, feats, sts)
        return sts

    def _frame_images(self, i: int, f: PlannedFrame, dst: np.ndarray) -> FrameStatus:
        """Frame ``i``'s crops into ``dst`` (M, H, W, 3) and its status before the teacher."""
        if f.record is None:
            dst[...] = 0  # (a reused buffer: clear what an earlier shard left here)
            return FrameStatus(False, f.reason if f.reason in schema.ERROR_REASONS else schema.REASON_BAD_FRAME,
                               f.detail)
        t0 = time.perf_counter()
        dec = self.decoder.next()
        self.times.wait_decode_s += time.perf_counter() - t0
        assert dec.frame == i, (dec.frame, i)
        self.times.decode_s += dec.decode_s
        self.times.preprocess_s += dec.preprocess_s
        st = frame_status(dec, f.needs_images)
        if f.detail and not st.detail:  # an ok entry's lost ego status / route stays on record
            st = FrameStatus(st.valid, st.reason, f.detail)
        dst[...] = dec.crops
        return st

    def _run_batch(self, a: int, pending: list[int], images: np.ndarray, feats: np.ndarray,
                   sts: list[FrameStatus]) -> None:
        inputs = self.inputs
        g = [a + j for j in pending]
        t0 = time.perf_counter()
        k_b = np.stack([inputs.intrinsics[i] for i in g])  # (b, M, 3, 3)
        c2e_b = np.stack([inputs.cam2ego[i] for i in g])  # (b, M, 4, 4)
        p0, p1 = pending[0], pending[-1] + 1
        contiguous = p1 - p0 == len(pending)  # the usual case: no invalid frame in between
        dst = feats[p0:p1] if contiguous else np.empty((len(pending), *feats.shape[1:]), feats.dtype)
        # Cast into the storage dtype first: fp16 overflow shows up as inf in the check below.
        run_teacher(self.teacher, images[p0:p1] if contiguous else images[pending], k_b, c2e_b, self.cfg.device,
                    out=dst)  # (b, M, S, D)
        self.times.teacher_s += time.perf_counter() - t0
        if not contiguous:
            feats[pending] = dst
        for j, ok in zip(pending, finite_frames(dst)):
            if not ok:
                sts[j] = FrameStatus(False, schema.REASON_NONFINITE_FEATURES, "teacher returned NaN/inf")
                if self.cfg.strict:
                    raise strict_error(inputs.frames[a + j], sts[j])
        self.bar.update(len(pending))
        pending.clear()


def _decode_tasks(inputs: ShardInputs, layout: schema.CacheLayout, shards: list[int]) -> list[DecodeTask]:
    """The frames of ``shards`` that have images to decode, in store order."""
    tasks = []
    for k in shards:
        a, b = layout.shard_range(k)
        for i in range(a, b):
            f = inputs.frames[i]
            if f.record is not None:
                tasks.append(DecodeTask(i, f.token, tuple(f.record.cameras[c].data_path for c in layout.cameras)))
    return tasks


def process_shards(cfg: BuildConfig, inputs: ShardInputs, writer: CacheWriter, shards: list[int],
                   teacher) -> tuple[int, StageTimes, Counter]:
    """Decode, run the teacher on and write ``shards`` (all their frames must be in ``inputs``); the unit of
    work of every executor. Returns (frames written, stage times, frame statuses by reason)."""
    L = writer.layout
    if (teacher is None) == L.features:
        raise ValueError(f"{writer.path}: the store was created " + ("with" if L.features else "without")
                         + " features, this build has " + ("no teacher" if teacher is None else "a teacher"))
    times = StageTimes(workers=max(1, cfg.workers))
    statuses_count: Counter = Counter()
    window = cfg.prefetch_frames or max(4 * cfg.batch_size, 4 * cfg.workers)
    info = {"device": cfg.device, "teacher_batch_size": cfg.batch_size, "code_version": inputs.code_version}
    total = sum(L.shard_range(k)[1] - L.shard_range(k)[0] for k in shards)
    decoder = Decoder(_decode_tasks(inputs, L, shards), inputs.sensor_root, cfg.preprocess, cfg.workers, window,
                      cfg.mp_context)
    pool = _ShardBuffers(L)
    wthread = _ShardWriterThread(writer, info, times, release=pool.release)
    frames_done = 0
    try:
        with Progress(total, "build", unit="frames", enabled=cfg.progress) as bar:
            filler = _ShardFiller(cfg, inputs, teacher, decoder, times, bar)
            for n_done, k in enumerate(shards):
                a, b = L.shard_range(k)
                buffers = pool.take()
                images, feats = buffers[0][: b - a], buffers[1][: b - a]  # (n, M, H, W, 3), (n, M, S, D)
                try:
                    sts = filler.fill(a, b, images, feats)
                except DecodeWorkerError as exc:  # the shards handed to the writer are still written (finally)
                    raise DecodeWorkerError(
                        f"{exc.detail} while shard {k} (frames {a}-{b - 1}) was being built; the shards done before "
                        "it are kept: re-run the same command to resume from them", path=writer.path,
                        workers=exc.workers) from None
                statuses_count.update(st.reason for st in sts)
                wthread.put((k, images, feats if L.features else None, sts, buffers))
                frames_done += b - a
                bar.postfix = f"shard {n_done + 1}/{len(shards)}"
    finally:
        decoder.close()
        wthread.close()  # finish the shards already handed over: nothing computed is lost
    return frames_done, times, statuses_count


def build_teacher_for(cfg: BuildConfig):
    """The build's teacher on ``cfg.device`` resolved here (a Ray task resolves its own: its GPU, its torch);
    None for ``--teacher none``."""
    if not cfg.has_teacher:
        return None
    device = str(resolve_device(cfg.device))
    # build_teacher checks the options against the teacher's constructor (unknown keys, types, ranges)
    return build_teacher(cfg.teacher, weights=cfg.teacher_weights, device=device, **cfg.teacher_options)
