"""Per-log work spread over worker processes, its results handed back in the order of the logs.

The split's scan and the build's planning read every log of the split; each log's work depends on that log
alone, so it runs in worker processes and the caller merges the results in log order, exactly as one process
would (the cache's bytes do not depend on the worker count). One ``LogPool`` serves a command's scan and its
planning: its processes start on the first work that needs them and are kept for the next. An error raised
for a log reaches the caller when the merge gets to that log, as it would in one process; a caller that stops
early (a scene filter's ``max_scenes``) never sees errors of logs it did not need, and the work queued for
them is cancelled.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import TypeVar

from .errors import PlanWorkerError

Job = TypeVar("Job")
Result = TypeVar("Result")

# Logs per task handed to a worker at once: enough to make the queue's overhead small against a log's ~30 ms
# of scanning (~100 ms of planning at navtrain's 120 frames per log), few enough that the last tasks keep
# every worker busy.
_LOGS_PER_TASK = 4
# A worker process takes 0.5 s to a few seconds to start on a loaded 2-core machine (forkserver, then the
# pipeline's imports) and the pool's start-up was measured to pay off from ~40 logs there
# (docs/benchmarks.md "Planning at navtrain's size"); with fewer logs than this per worker, one process is
# as fast.
MIN_LOGS_PER_WORKER = 16


class LogPool:
    """Up to ``workers`` processes for per-log work (in this process when that leaves one)."""

    def __init__(self, workers: int = 1, mp_context: str = "forkserver"):
        self.workers = workers
        self.mp_context = mp_context
        self._pool: ProcessPoolExecutor | None = None

    def map(self, fn: Callable[[Job], Result], jobs: Sequence[Job], what: str = "planning") -> Iterator[Result]:
        """``fn(job)`` for every job, in order; in the pool's processes when they run already or when each of
        at least two gets ``MIN_LOGS_PER_WORKER`` jobs. ``fn`` must be a module-level function and its jobs and
        results picklable."""
        processes = min(self.workers, len(jobs) // MIN_LOGS_PER_WORKER)
        if self._pool is None and processes <= 1:
            for job in jobs:
                yield fn(job)
            return
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=processes, mp_context=mp.get_context(self.mp_context))
        try:
            # Closing this generator early cancels the jobs not started yet (Executor.map's iterator does).
            yield from self._pool.map(fn, jobs, chunksize=_LOGS_PER_TASK)
        except BrokenProcessPool:
            raise PlanWorkerError(f"a {what} worker process died (killed, e.g. by the out-of-memory killer, or "
                                  f"crashed); nothing was written, re-run the same command (fewer --workers if "
                                  f"memory is short)") from None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> LogPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
