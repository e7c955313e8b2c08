"""The demo world's error: a ``ValueError`` (so the CLI turns it into one line and a non-zero exit) naming the
file or folder where there is one."""

from __future__ import annotations

from pathlib import Path


class DemoDataError(ValueError):
    """The demo dataset cannot be written (bad arguments or a non-empty foreign output folder). ``path`` says
    where; ``detail`` is the message without it."""

    def __init__(self, message: str, *, path: str | Path | None = None):
        super().__init__(f"{path}: {message}" if path is not None else message)
        self.path = str(path) if path is not None else None
        self.detail = message
