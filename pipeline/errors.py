"""Typed errors of the cache pipeline's own checks (split files, samples, a strict build).

Every error is a ``ValueError`` (so the CLI turns it into one line and a non-zero exit) and carries the
file and, where there is one, the frame token, so a build can report exactly which input is bad and a
caller can tell the cases apart by type. The errors of the NAVSIM input itself (data root, log pickles,
frames, images) are ``navsim_io.errors``'s.

* ``SplitError``     an unknown split, a missing devkit checkout, a bad split / scene-filter YAML
* ``SampleError``    a sample whose trajectory frames are not in the log
* ``BuildInputError`` ``--strict``: a bad input frame stops the build
* ``DecodeWorkerError`` a decode worker process died mid-build (names it; a re-run resumes)
* ``PlanWorkerError`` a worker of the split's scan or the planning died (a re-run plans again)
"""

from __future__ import annotations

from pathlib import Path

from wamcore.errors import LocatedInputError


class PipelineError(LocatedInputError):
    """Base of the pipeline's errors. ``path`` and ``token`` say where; the message says what."""


class SplitError(PipelineError):
    """A split cannot be resolved: unknown name, no devkit checkout, bad YAML, unknown filter keys."""


class SampleError(PipelineError):
    """A Latent-WAM sample cannot be built from its log (its trajectory frames are past the log's end)."""


class BuildInputError(PipelineError):
    """``--strict``: a frame of the input is bad (names the file and token)."""


class DecodeWorkerError(PipelineError):
    """A decode worker process died (killed, e.g. by the OOM killer, or crashed), which breaks the pool; the
    message names the worker (``workers``: (pid, exit code) of the dead ones, negative codes are signals)
    and, raised by the build, the shard and that re-running the same command resumes from the done shards."""

    def __init__(self, message: str, *, path: str | Path | None = None,
                 workers: tuple[tuple[int, int], ...] = ()):
        super().__init__(message, path=path)
        self.workers = workers


class PlanWorkerError(PipelineError):
    """A worker process of the split's scan or of the planning died (killed, e.g. by the OOM killer, or crashed):
    nothing was written yet, so re-running the same command plans again."""
