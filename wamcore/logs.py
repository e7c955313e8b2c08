"""Logging of the project's library modules, set up by the CLIs.

Library modules log through ``logging.getLogger(__name__)`` and never print. Without set-up (the library used
from Python) their records propagate to the root logger: warnings reach stderr through Python's last-resort
handler and an application's own logging configuration applies. ``setup_logging`` (called by the CLIs) gives
the project's loggers one stderr handler in the CLI's voice:

    wam-train: 412 training samples get L_traj 100.0%, ...        (INFO)
    wam-train: warning: cache x.zarr is unchecked ...             (WARNING and above)

Under torchrun every rank runs the CLI: warnings come from every rank (a rank's own trouble), info only from
rank 0 (RANK in the environment), so a line the ranks share is printed once. ``--quiet`` shows warnings only,
``--verbose`` adds debug records. Progress bars (wamcore.progress) write to stderr directly and are not
affected.
"""

from __future__ import annotations

import logging
import os
import sys

# The top-level packages whose loggers the CLIs configure (one name per package of the project).
PROJECT_LOGGERS = ("cache", "wamcore", "pipeline", "latentwam", "navsim_agent", "demoworld", "navsim_io")

VERBOSITY_LEVELS = {"quiet": logging.WARNING, "normal": logging.INFO, "verbose": logging.DEBUG}


class RankZeroInfoFilter(logging.Filter):
    """Passes warnings and errors of every rank, info and debug records only on rank 0."""

    def __init__(self, rank: int) -> None:
        super().__init__()
        self.rank = rank

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.WARNING or self.rank == 0


class CliFormatter(logging.Formatter):
    """``<prog>: <message>`` for info and debug, ``<prog>: <level>: <message>`` for warnings and errors."""

    def __init__(self, prog: str) -> None:
        super().__init__()
        self.prog = prog

    def format(self, record: logging.LogRecord) -> str:
        message = super().format(record)
        if record.levelno >= logging.WARNING:
            return f"{self.prog}: {record.levelname.lower()}: {message}"
        return f"{self.prog}: {message}"


_handler: logging.Handler | None = None


def setup_logging(prog: str, verbosity: str | None = None) -> None:
    """Give the project's loggers one stderr handler for ``prog`` (idempotent: a second call keeps the
    handler, takes the new ``prog`` and changes the level only when ``verbosity`` is given).
    ``verbosity``: quiet | normal | verbose
    (None: normal on the first call)."""
    global _handler
    if verbosity is not None and verbosity not in VERBOSITY_LEVELS:
        raise ValueError(f"verbosity {verbosity!r}: expected one of {sorted(VERBOSITY_LEVELS)}")
    if _handler is None:
        # The stream is looked up at each record: a test's or a caller's replaced sys.stderr is honoured.
        _handler = _StderrHandler()
        _handler.addFilter(RankZeroInfoFilter(_rank_from_environment()))
        for name in PROJECT_LOGGERS:
            logger = logging.getLogger(name)
            logger.addHandler(_handler)
            logger.propagate = False
        verbosity = verbosity or "normal"
    _handler.setFormatter(CliFormatter(prog))
    if verbosity is not None:
        for name in PROJECT_LOGGERS:
            logging.getLogger(name).setLevel(VERBOSITY_LEVELS[verbosity])


def reset_logging() -> None:
    """Undo ``setup_logging`` (for tests that set it up in-process)."""
    global _handler
    if _handler is None:
        return
    for name in PROJECT_LOGGERS:
        logger = logging.getLogger(name)
        logger.removeHandler(_handler)
        logger.propagate = True
        logger.setLevel(logging.NOTSET)
    _handler = None


class _StderrHandler(logging.StreamHandler):
    """A stream handler writing to whatever ``sys.stderr`` is at the time of the record."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    def emit(self, record: logging.LogRecord) -> None:
        self.stream = sys.stderr
        super().emit(record)


def _rank_from_environment() -> int:
    try:
        return int(os.environ.get("RANK", "0"))
    except ValueError:
        return 0
