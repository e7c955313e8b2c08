"""Per-log work spread over worker processes, its results handed back in the order of the logs.

The split's scan and the build's planning read every log of the split once; each log's work depends on that
log alone, so it runs in ``workers`` processes and the caller merges the results in log order, exactly as
one process would (the cache's bytes do not depend on the worker count). An error raised for a log reaches the
caller when the merge gets to that log, as it would in one process; a caller that stops early (a scene filter's
``max_scenes``) never sees errors of logs it did not need, and the work queued for them is cancelled.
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
# of scanning (~175 ms of planning at navtrain's 120 frames per log), few enough that the last tasks keep
# every worker busy.
_LOGS_PER_TASK = 4
# A worker process takes ~0.5 s to start (forkserver, importing the pipeline); with fewer logs than this each,
# one process is as fast, so small splits are read here.
MIN_LOGS_PER_WORKER = 8


def map_logs(fn: Callable[[Job], Result], jobs: Sequence[Job], *, workers: int, mp_context: str = "forkserver",
             what: str = "planning") -> Iterator[Result]:
    """``fn(job)`` for every job, in order; in up to ``workers`` processes, each with at least
    ``MIN_LOGS_PER_WORKER`` jobs (in this process when that leaves one). ``fn`` must be a module-level function
    and its jobs and results picklable."""
    processes = min(workers, len(jobs) // MIN_LOGS_PER_WORKER)
    if processes <= 1:
        for job in jobs:
            yield fn(job)
        return
    pool = ProcessPoolExecutor(max_workers=processes, mp_context=mp.get_context(mp_context))
    try:
        yield from pool.map(fn, jobs, chunksize=_LOGS_PER_TASK)
    except BrokenProcessPool:
        raise PlanWorkerError(f"a {what} worker process died (killed, e.g. by the out-of-memory killer, or "
                              f"crashed); nothing was written, re-run the same command (fewer --workers if "
                              f"memory is short)") from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
