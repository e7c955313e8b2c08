"""``wam-cache build --executor ray [--address auto]``: the cache build as Ray tasks over a cluster.

NAVSIM builds its cache with Ray too, and users find it fragile (navsim issues #72 and #150): the token
list is cut into equal static chunks (stragglers dominate), one task error shuts Ray down and aborts the run,
and the workers ask for ``num_gpus=0``. Here, on the same engine:

* **Unit of work**: a task builds ``shards_per_task`` of the store's shards (the same ``process_shards`` as
  the local executor: decode pool, teacher, whole-shard writes). All tasks are queued at once and Ray hands
  them to whichever worker frees up, so a slow log never holds up the rest.
* **Resources**: each task asks for ``num_cpus`` (decode workers + the teacher's thread) and, with
  ``--device cuda``, ``num_gpus`` (default 1: Ray places it on a free GPU and sets ``CUDA_VISIBLE_DEVICES``).
  A request the cluster cannot meet at all is refused at once instead of waiting forever.
* **Idempotent retries**: shards are written whole with a done marker last (cache.shard_writer), so running a
  shard twice is harmless (Ray's at-least-once semantics); a task skips shards an earlier attempt finished.
* **Failures**: a task that raises, whose worker process dies (OOM kill) or whose node is lost is
  resubmitted by this driver, shard by shard, up to ``max_retries`` more times. A shard that keeps failing
  gets a ``_failed/`` record and is listed in ``build_report.json`` and the build summary; every other shard
  still completes. ``--strict`` input errors stop the build (retrying bad input cannot help).
* **Progress**: the driver shows frames done, rate and ETA over the whole cluster (wamcore.progress).
* **Threads**: the teacher of a task runs on ``num_cpus - workers`` CPU threads (at least 1).
* **Teacher**: built in the worker process, once per process (CPU workers are reused across tasks). GPU
  tasks run one per worker process (``max_calls=1``: a reused process would keep its CUDA context on a GPU
  Ray may since have given to another task), so a GPU task amortises the teacher load over its shards.

The cache's bytes do not depend on the executor: teacher batches never span shards, so a shard's bytes are
the same whichever process builds it (bit-identical to the local executor for the same device and torch
thread count).

Input data (logs, images, teacher weights) must be readable at the same paths on every node (a shared file
system); the output may be a shared directory or an object-store URL. Workers see their own node's
environment (AWS_*, FSSPEC_*); ``storage_options`` travel with each task.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import logging
import os
import socket
from collections import Counter
from typing import Any, Callable, NoReturn

from cache.location import as_location
from cache.shard_writer import CacheWriter
from wamcore.progress import Progress

from .build_config import BuildConfig, RayConfig
from .errors import BuildInputError, PipelineError
from .frame_pipeline import StageTimes, build_teacher_for, process_shards

logger = logging.getLogger(__name__)


class RayExecutorError(PipelineError):
    """Ray is missing, the cluster cannot be reached, or it cannot give a task what it asks for."""


# ---------------------------------------------------------------------------------------------------
# Worker side (runs inside Ray worker processes)

_TEACHERS: dict[str, Any] = {}


def _teacher(cfg: BuildConfig):
    """The build's teacher, built once per worker process."""
    key = json.dumps([cfg.teacher, cfg.teacher_weights, cfg.device, sorted(cfg.teacher_options.items())],
                     default=str)
    if key not in _TEACHERS:
        _TEACHERS.clear()  # one teacher per process
        _TEACHERS[key] = build_teacher_for(cfg)
    return _TEACHERS[key]


def teacher_info_task(cfg: BuildConfig) -> dict[str, Any]:
    return _teacher(cfg).info.to_dict()


def build_shards_task(cfg: BuildConfig, inputs, shards: list[int], threads: int) -> dict[str, Any]:
    """One Ray task: build ``shards`` of the store at ``cfg.out`` (skipping any an earlier attempt finished),
    the teacher on ``threads`` CPU threads (the task's CPUs less its decode workers)."""
    import torch

    torch.set_num_threads(threads)
    writer = CacheWriter(as_location(cfg.out, cfg.storage_options))
    todo = [k for k in shards if not writer.is_done(k)]
    frames, times, counts = process_shards(cfg, inputs, writer, todo, _teacher(cfg)) if todo else (0, None, Counter())
    return {"written": todo, "frames": frames, "times": dataclasses.asdict(times) if times else {},
            "counts": dict(counts), "host": socket.gethostname(), "pid": os.getpid()}


# ---------------------------------------------------------------------------------------------------
# Driver side


def _import_ray():
    try:
        import ray
    except ImportError:
        raise RayExecutorError("--executor ray needs Ray: pip install 'latent-wam[ray]'") from None
    return ray


def _error_text(exc: BaseException) -> tuple[str, str]:
    """(one line, traceback tail) of a task failure; the original exception for a task that raised."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException):
        line = f"{type(cause).__name__}: {cause}".splitlines()[0]
    else:
        line = f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1] if str(exc).strip() else ''}"
    tail = "\n".join(str(exc).strip().splitlines()[-25:])
    return line[:500], tail


class RayShardExecutor:
    """Connects to Ray, builds the teacher info on a worker, runs shard tasks with retries (see module doc)."""

    def __init__(self, cfg: BuildConfig):
        ray = _import_ray()
        self.ray = ray
        self.cfg = dataclasses.replace(cfg, progress=False)  # what each task gets: no progress bars in workers
        self.driver_cfg = cfg
        self.rcfg: RayConfig = cfg.ray
        if cfg.device not in ("auto", "cpu", "cuda"):
            raise RayExecutorError(f"--executor ray places each task on a GPU itself: use --device cuda (or auto), "
                                   f"not {cfg.device!r}")
        self.started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"address": self.rcfg.address, "logging_level": "WARNING"}
            if self.rcfg.address is None and not os.environ.get("RAY_ADDRESS"):
                kwargs["include_dashboard"] = False
            try:
                ray.init(**kwargs)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise RayExecutorError(f"cannot start or join the Ray cluster at address {self.rcfg.address!r}: "
                                       f"{exc}") from None
            self.started = True
        try:
            self._configure(cfg)
        except BaseException:
            self.close()  # a Ray instance started here must not outlive a refused build
            raise

    def _configure(self, cfg) -> None:
        ray = self.ray
        res = ray.cluster_resources()
        # auto: the cluster's GPUs decide, not this driver's (which may have none); --ray-num-gpus 0 means cpu.
        cuda = cfg.device == "cuda" or (cfg.device == "auto" and res.get("GPU", 0.0) > 0
                                        and self.rcfg.num_gpus != 0)
        self.cfg = dataclasses.replace(self.cfg, device="cuda" if cuda else "cpu")  # what the tasks build on
        self.num_gpus = self.rcfg.num_gpus if self.rcfg.num_gpus is not None else (1.0 if cuda else 0.0)
        self.num_cpus = self.rcfg.num_cpus if self.rcfg.num_cpus is not None else float(max(1, cfg.workers + 1))
        if cuda and self.num_gpus == 0:
            raise RayExecutorError("--device cuda with --ray-num-gpus 0: a task would use a GPU Ray did not give it")
        if res.get("GPU", 0.0) < self.num_gpus:
            raise RayExecutorError(
                f"each task asks for {self.num_gpus:g} GPU but the Ray cluster has {res.get('GPU', 0.0):g} "
                f"(CPU {res.get('CPU', 0.0):g}); add GPU nodes (ray start --address ... on them) or use --device cpu")
        if res.get("CPU", 0.0) < self.num_cpus:
            raise RayExecutorError(
                f"each task asks for {self.num_cpus:g} CPUs but the Ray cluster has {res.get('CPU', 0.0):g}; "
                "lower --workers or --ray-num-cpus")
        self.resources = {"num_cpus": self.num_cpus, "num_gpus": self.num_gpus}
        self.threads = max(1, int(self.num_cpus) - cfg.workers)
        # max_retries=0: this driver retries (any failure, shard by shard, with a record of each attempt).
        # GPU tasks: one task per worker process (max_calls=1; Ray sets it only for resources given in the
        # decorator, not through .options()), so no process keeps a CUDA context on a GPU Ray gave to another.
        once = {"max_calls": 1} if self.num_gpus > 0 else {}
        self._build = ray.remote(**self.resources, max_retries=0, **once)(build_shards_task)
        self._info = ray.remote(**self.resources, max_retries=1, **once)(teacher_info_task)
        self.cluster = res

    def describe(self) -> str:
        r = self.cluster
        return (f"cluster of {r.get('CPU', 0):g} CPUs, {r.get('GPU', 0):g} GPUs; each task {self.num_cpus:g} CPUs, "
                f"{self.num_gpus:g} GPUs, {self.rcfg.shards_per_task} shards; up to {self.rcfg.max_retries} retries")

    def close(self) -> None:
        if self.started and self.ray.is_initialized():
            self.ray.shutdown()
        self.started = False

    def _raise_cause(self, exc: BaseException) -> NoReturn:
        cause = getattr(exc, "cause", None)
        if isinstance(cause, BaseException):
            raise cause from None
        raise RayExecutorError(_error_text(exc)[0]) from None

    def teacher_info(self) -> dict[str, Any]:
        """The teacher's provenance, from a task that builds it where the shards will run (fails fast on a
        missing checkpoint or a teacher that does not fit the GPU)."""
        try:
            return self.ray.get(self._info.remote(self.cfg))
        except self.ray.exceptions.RayError as exc:
            self._raise_cause(exc)

    def run(self, plan, writer: CacheWriter, todo: list[int]):
        """Build ``todo`` on the cluster. Returns (frames written, StageTimes, statuses Counter, failed shards:
        shard -> record)."""
        ray, cfg = self.ray, self.driver_cfg
        L = writer.layout
        st = _RunState({k: L.shard_range(k)[1] - L.shard_range(k)[0] for k in todo},
                       StageTimes(workers=max(1, cfg.workers)))

        def submit(group: list[int]) -> None:
            st.pending[self._build.remote(self.cfg, plan.shard_inputs(group), group, self.threads)] = group

        for i in range(0, len(todo), self.rcfg.shards_per_task):
            submit(todo[i : i + self.rcfg.shards_per_task])
        bar = Progress(sum(st.size.values()), "build", unit="frames", enabled=cfg.progress)
        try:
            with bar:
                while st.pending:
                    ready, _ = ray.wait(list(st.pending), num_returns=1)
                    for ref in ready:
                        group = st.pending.pop(ref)
                        try:
                            res = ray.get(ref)
                        except ray.exceptions.RayError as exc:
                            self._task_failed(exc, group, writer, st, bar, submit)
                        else:
                            st.task_done(res, group, bar)
                        bar.postfix = (f"{len(st.pending)} tasks in flight"
                                       + (f", {len(st.failed)} shards failed" if st.failed else ""))
        except BaseException:
            for ref in st.pending:
                ray.cancel(ref)
            raise
        if st.hosts:
            logger.info("shards written per node: " + ", ".join(f"{h} {n}" for h, n in sorted(st.hosts.items())))
        return st.frames_done, st.times, st.counts, st.failed

    def _task_failed(self, exc: BaseException, group: list[int], writer: CacheWriter, st: "_RunState", bar,
                     submit: Callable[[list[int]], None]) -> None:
        """A task of ``group`` failed: its shards that finished count as done, the others are retried one by
        one or, past ``max_retries``, recorded failed. ``--strict`` input errors stop the build."""
        cause = getattr(exc, "cause", None)
        if self.driver_cfg.strict and isinstance(cause, BuildInputError):
            raise cause from None
        line, tail = _error_text(exc)
        max_retries = self.rcfg.max_retries
        for k in group:
            marker = writer.read_marker(k)
            if marker is not None:  # finished before the task failed
                st.frames_done += st.size[k]
                st.counts.update(marker["reason"])
                bar.update(st.size[k])
                continue
            st.attempts[k] += 1
            st.history.setdefault(k, []).append(line)
            if st.attempts[k] > max_retries:
                record = {"attempts": st.attempts[k], "error": line, "errors": st.history[k], "traceback": tail,
                          "failed_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
                writer.record_failure(k, record)
                a, b = writer.layout.shard_range(k)
                st.failed[k] = {"start": a, "stop": b, **record}
                logger.warning(f"shard {k} failed {st.attempts[k]} times, giving up on it: {line}")
            else:
                logger.warning(f"shard {k} failed (attempt {st.attempts[k]} of {max_retries + 1}), retrying: {line}")
                submit([k])


@dataclasses.dataclass
class _RunState:
    """The driver's book-keeping over one :meth:`RayShardExecutor.run`."""

    size: dict[int, int]  # shard -> frames
    times: StageTimes
    counts: Counter = dataclasses.field(default_factory=Counter)
    attempts: Counter = dataclasses.field(default_factory=Counter)
    history: dict[int, list[str]] = dataclasses.field(default_factory=dict)
    failed: dict[int, dict[str, Any]] = dataclasses.field(default_factory=dict)
    pending: dict[Any, list[int]] = dataclasses.field(default_factory=dict)  # task ref -> its shards
    frames_done: int = 0
    hosts: Counter = dataclasses.field(default_factory=Counter)

    def task_done(self, res: dict[str, Any], group: list[int], bar) -> None:
        self.frames_done += res["frames"]
        self.counts.update(res["counts"])
        self.hosts[res["host"]] += len(res["written"])
        for name, v in res["times"].items():
            if name != "workers":
                setattr(self.times, name, getattr(self.times, name) + v)
        bar.update(sum(self.size[k] for k in group))
