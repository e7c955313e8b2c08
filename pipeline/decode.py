"""Camera image decoding for the build: a frame's images read, checked and preprocessed into crops, in a pool
of worker processes (forkserver/spawn: no forked zarr or torch threads) that yields frames in order with a
bounded number in flight. The workers import this module, so it must not import torch."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
from collections import deque
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cache import schema
from cache.plan import FrameStatus
from cache.preprocess import PreprocessConfig, preprocess_image
from navsim_io.errors import ImageError
from navsim_io.images import image_path_problem, load_image
from pipeline.errors import DecodeWorkerError
from wamcore.faults import fault_point
from wamcore.processes import die_with_parent


@dataclass(frozen=True)
class DecodeTask:
    frame: int
    token: str
    image_paths: tuple[str, ...]  # relative to the sensor root, in camera order


@dataclass
class DecodedFrame:
    frame: int
    crops: np.ndarray | None  # (M, H, W, 3) uint8; zeros for cameras that failed
    camera_status: list[tuple[str, str]]  # per camera: ("ok"|"missing"|"corrupt"|"outside", detail)
    decode_s: float
    preprocess_s: float


_WORKER: dict[str, Any] = {}


def _worker_init(sensor: str, preprocess: PreprocessConfig, owner_pid: int) -> None:
    import cv2

    die_with_parent(owner_pid)  # a killed build leaves no decode worker behind
    cv2.setNumThreads(1)  # one core per worker: the pool provides the parallelism
    # Ctrl-C reaches the whole process group; only the main process handles it (it shuts the pool down and
    # reports what was kept), so a worker does not die mid-task printing its own traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _WORKER["sensor"] = sensor
    _WORKER["preprocess"] = preprocess


def decode_frame(task: DecodeTask, sensor: str | None = None,
                 preprocess: PreprocessConfig | None = None) -> DecodedFrame:
    """Decode and preprocess the M camera images of one frame; failures are reported per camera."""
    fault_point(f"decode:{task.frame}")  # tests: a worker killed mid-build (wamcore.faults)
    sensor = sensor if sensor is not None else _WORKER["sensor"]
    pp = preprocess if preprocess is not None else _WORKER["preprocess"]
    ch, cw = pp.crop_hw
    crops = np.zeros((len(task.image_paths), ch, cw, 3), np.uint8)
    status: list[tuple[str, str]] = []
    t_dec = t_pre = 0.0
    for m, rel in enumerate(task.image_paths):
        path = Path(sensor) / rel
        outside = image_path_problem(rel)
        if outside:  # the plan leaves such frames out; checked here too so that no such path is ever opened
            status.append(("outside", f"{path}: {outside}"))
            continue
        if not path.is_file():
            status.append(("missing", str(path)))
            continue
        t0 = time.perf_counter()
        try:
            img = load_image(sensor, rel, token=task.token, expected_hw=pp.source_hw)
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
        if k == "outside":
            return FrameStatus(False, schema.REASON_IMAGE_OUTSIDE_SENSOR_ROOT, detail)
    for k, detail in decoded.camera_status:
        if k == "corrupt":
            return FrameStatus(False, schema.REASON_CORRUPT_IMAGE, detail)
    missing = [d for k, d in decoded.camera_status if k == "missing"]
    return FrameStatus(False, schema.REASON_MISSING_IMAGE, f"image not found: {missing[0]}")


def _how_it_ended(exitcode: int) -> str:
    if exitcode < 0:
        try:
            return f"was killed by signal {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"was killed by signal {-exitcode}"
    return f"exited with code {exitcode}"


class Decoder:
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
                                            initargs=(self.sensor, preprocess, os.getpid()))
        self._fill()

    def _fill(self) -> None:
        if self.pool is None:
            return
        while self.tasks and len(self.pending) < self.window:
            self.pending.append(self.pool.submit(decode_frame, self.tasks.popleft()))

    def next(self) -> DecodedFrame:
        if self.pool is None:
            return decode_frame(self.tasks.popleft(), self.sensor, self.preprocess)
        try:
            fut = self.pending.popleft()
            self._fill()
            return fut.result()
        except BrokenProcessPool:  # a worker died: the pool is gone, with every frame in flight
            raise self._worker_died() from None

    def _worker_died(self) -> DecodeWorkerError:
        """The error of a broken pool, naming the dead worker(s) by pid and how they ended."""
        # (pid, exit code) of the workers that ended; the pool then SIGTERMs the others, so the one that broke
        # it is the one that did not end by SIGTERM (unless that is how it was killed).
        procs = getattr(self.pool, "_processes", None) or {}
        ended = [(int(pid), int(p.exitcode)) for pid, p in list(procs.items()) if p.exitcode not in (None, 0)]
        dead = [w for w in ended if w[1] != -signal.SIGTERM] or ended
        if not dead:
            return DecodeWorkerError("a decode worker process died")
        return DecodeWorkerError(", ".join(f"decode worker pid {pid} {_how_it_ended(code)}" for pid, code in dead),
                                 workers=tuple(dead))

    def close(self) -> None:
        if self.pool is not None:
            for f in self.pending:
                f.cancel()
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None
